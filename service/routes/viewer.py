"""The viewer page at /, its static files, and /session: where a browser gives the API key
once for a session cookie (service/deps.py says who may use what).

The page and its files hold no data, so they need no key; the page asks `GET /session`
whether it must sign in and shows its own small form if so.
"""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from urllib.parse import urlencode

import anyio
from fastapi import APIRouter, HTTPException, Request, Response
from fastapi.responses import FileResponse, JSONResponse, RedirectResponse

from ..deps import (SESSION_COOKIE, SettingsDep, authenticate, key_matches, revoke_session, session_expiry,
                    session_token)

STATIC = Path(__file__).resolve().parents[1] / "static"
STATIC_FILES = {"index.html": "text/html", "viewer.js": "text/javascript", "viewer.css": "text/css",
                "tf-editor.js": "text/javascript", "pacs.js": "text/javascript",
                "segmentations.js": "text/javascript", "favicon.svg": "image/svg+xml"}
WRONG_KEY_DELAY_S = 0.5  # slows down guessing

router = APIRouter(include_in_schema=False)
session_router = APIRouter(prefix="/session", tags=["service"])


def _set_session(response: Response, request: Request, settings, token: str) -> None:
    response.set_cookie(SESSION_COOKIE, token, max_age=int(settings.session_lifetime_s), path="/",
                        httponly=True, samesite="strict", secure=request.url.scheme == "https")


@router.get("/")
async def index(request: Request, settings: SettingsDep):
    given = request.query_params.get("api_key")
    if settings.api_key and given is not None:
        # An old link with the key in it: exchange it for the cookie and take it out of the address bar.
        rest = [(k, v) for k, v in request.query_params.multi_items() if k != "api_key"]
        resp = RedirectResponse("./" + ("?" + urlencode(rest) if rest else ""), status_code=303)
        if key_matches(given, settings):
            _set_session(resp, request, settings, session_token(settings)[0])
        return resp
    return FileResponse(STATIC / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})


@router.get("/static/{name}")
async def static(name: str):
    if name not in STATIC_FILES or not (STATIC / name).is_file():
        raise HTTPException(404, f"no static file {name!r}")
    return FileResponse(STATIC / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"})


@session_router.get("", summary="Whether this service needs a key and whether this browser is signed in")
async def session_state(request: Request, settings: SettingsDep) -> dict:
    how = authenticate(request, settings)
    return {"key_required": bool(settings.api_key), "signed_in": how is not None,
            "expires": session_expiry(request.cookies.get(SESSION_COOKIE), settings)}


@session_router.post("", summary="Sign in: give the API key once for an HttpOnly session cookie",
                     responses={401: {"description": "wrong API key"}})
async def sign_in(request: Request, settings: SettingsDep) -> JSONResponse:
    """Body: `{"api_key": "..."}` (JSON) or the form field `api_key`.  Answers the session's
    expiry and sets the cookie `voxlight_session` (HttpOnly, SameSite=Strict, Max-Age)."""
    ctype = request.headers.get("content-type", "")
    try:
        if ctype.startswith("application/json"):
            given = (json.loads(await request.body()) or {}).get("api_key")
        else:
            given = (await request.form()).get("api_key")
    except (ValueError, AttributeError):
        raise HTTPException(400, 'send {"api_key": "..."} as JSON or the form field api_key') from None
    if not settings.api_key:
        return JSONResponse({"key_required": False, "signed_in": True, "expires": None})
    if not isinstance(given, str) or not key_matches(given, settings):
        await asyncio.sleep(WRONG_KEY_DELAY_S)
        raise HTTPException(401, "wrong API key")
    token, expires = session_token(settings)
    resp = JSONResponse({"key_required": True, "signed_in": True, "expires": expires})
    _set_session(resp, request, settings, token)
    return resp


@session_router.delete("", status_code=204, summary="Sign out (the session cookie is revoked on every "
                                                     "replica and removed)")
async def sign_out(request: Request, settings: SettingsDep) -> Response:
    await anyio.to_thread.run_sync(revoke_session, request.cookies.get(SESSION_COOKIE), settings)
    resp = Response(status_code=204)
    resp.delete_cookie(SESSION_COOKIE, path="/", httponly=True, samesite="strict",
                       secure=request.url.scheme == "https")
    return resp
