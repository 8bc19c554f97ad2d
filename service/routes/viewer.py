"""The viewer page at / and its static files (also behind the API key: it may come as
?api_key= and is then kept in a cookie)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse

from ..deps import key_ok

STATIC = Path(__file__).resolve().parents[1] / "static"
STATIC_FILES = {"index.html": "text/html", "viewer.js": "text/javascript", "viewer.css": "text/css",
                "favicon.svg": "image/svg+xml", "pacs.js": "text/javascript"}
COOKIE = "voxlight_api_key"

router = APIRouter(include_in_schema=False)

_KEY_FORM = """<!doctype html><meta charset="utf-8"><title>voxlight: API key</title>
<body style="font:16px system-ui;background:#111;color:#ddd;padding:3em">
<h1>voxlight</h1><p>This service needs an API key.</p>
<form method="get" action="./"><input name="api_key" type="password" placeholder="API key" autofocus>
<button>Open the viewer</button></form></body>"""


def _allowed(request: Request) -> bool:
    settings = request.app.state.voxlight.settings
    return not settings.api_key or key_ok(request, settings) or request.cookies.get(COOKIE) == settings.api_key


@router.get("/")
async def index(request: Request):
    if not _allowed(request):
        return HTMLResponse(_KEY_FORM, status_code=401)
    resp = FileResponse(STATIC / "index.html", media_type="text/html", headers={"Cache-Control": "no-cache"})
    given = request.query_params.get("api_key")
    if request.app.state.voxlight.settings.api_key and given:
        resp.set_cookie(COOKIE, given, httponly=True, samesite="strict")
    return resp


@router.get("/static/{name}")
async def static(name: str, request: Request):
    if not _allowed(request):
        raise HTTPException(401, "missing or wrong API key")
    if name not in STATIC_FILES or not (STATIC / name).is_file():
        raise HTTPException(404, f"no static file {name!r}")
    return FileResponse(STATIC / name, media_type=STATIC_FILES[name], headers={"Cache-Control": "no-cache"})
