"""Dependencies shared by the routes (`Annotated` aliases), and access control.

Access (when `VOXLIGHT_API_KEY` is set; without it every route is open):

- Public by design: `/healthz` and `/readyz` (probes carry no key), the viewer
  page `/` and its `/static/*` files (they hold no data; the page asks for the
  key itself) and `/session` (where a browser exchanges the key for a cookie).
- Every other route, the WebSocket included, needs one of (`authenticate`):
  1. `Authorization: Bearer <key>` (scripts, curl, the CLI);
  2. the session cookie `voxlight_session` that `POST /session` sets after
     checking the key once: HttpOnly (page scripts never see it), SameSite=Strict,
     with a lifetime (`VOXLIGHT_SESSION_LIFETIME_S`).  The value is the expiry
     time signed with a key derived from the API key, so every replica accepts it
     and changing the API key ends all sessions.  A request authenticated by the
     cookie that could change something (not GET/HEAD/OPTIONS), and every
     WebSocket, must come from the service's own origin (or a CORS origin):
     another site cannot use a signed-in browser;
  3. `?api_key=<key>` in the URL, for scripts that cannot send headers
     (`<img src=".../stream?...">`).  The viewer never puts the key in a URL
     (the access log masks it anyway).
"""

from __future__ import annotations

import hashlib
import hmac
import time
from urllib.parse import urlsplit

import anyio
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Path
from starlette.requests import HTTPConnection

from .dicomweb import Dicomweb, caller_credential
from .frames import StreamSlots
from .metrics import Metrics
from .settings import Settings
from .store import ID_PATTERN, DEMO_ID, VolumeRecord, VolumeStore
from .worker import RenderWorker


@dataclass
class AppState:
    settings: Settings
    store: VolumeStore
    worker: RenderWorker
    metrics: Metrics
    dicomweb: Dicomweb
    streams: StreamSlots
    loaded: bool = False


async def get_state(conn: HTTPConnection) -> AppState:
    return conn.app.state.voxlight


StateDep = Annotated[AppState, Depends(get_state)]


async def get_app_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.voxlight.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


SESSION_COOKIE = "voxlight_session"
_SAFE_METHODS = ("GET", "HEAD", "OPTIONS")


def key_matches(given: str | None, settings: Settings) -> bool:
    """`given` is the API key (compared in constant time)."""
    return given is not None and bool(settings.api_key) and hmac.compare_digest(given.encode(),
                                                                                settings.api_key.encode())


def _session_mac(key: str, expires: int) -> str:
    signing = hmac.new(key.encode(), b"voxlight session", hashlib.sha256).digest()
    return hmac.new(signing, str(expires).encode(), hashlib.sha256).hexdigest()


def session_token(settings: Settings, now: float | None = None) -> tuple[str, int]:
    """A new session cookie value and its expiry (Unix seconds)."""
    expires = int((time.time() if now is None else now) + settings.session_lifetime_s)
    return f"{expires}.{_session_mac(settings.api_key or '', expires)}", expires


def session_expiry(token: str | None, settings: Settings) -> int | None:
    """The expiry of a valid, unexpired session cookie value, else None."""
    if not token or not settings.api_key or "." not in token:
        return None
    stamp, mac = token.split(".", 1)
    if not stamp.isdigit() or int(stamp) <= time.time():
        return None
    return int(stamp) if hmac.compare_digest(mac, _session_mac(settings.api_key, int(stamp))) else None


def authenticate(conn: HTTPConnection, settings: Settings) -> str | None:
    """How the caller proved it holds the key: "none needed", "header", "cookie", "query"; None: it did not."""
    if not settings.api_key:
        return "none needed"
    auth = conn.headers.get("authorization", "")
    if auth[:7].lower() == "bearer " and key_matches(auth[7:].strip(), settings):
        return "header"
    if session_expiry(conn.cookies.get(SESSION_COOKIE), settings) is not None:
        return "cookie"
    if key_matches(conn.query_params.get("api_key"), settings):
        return "query"
    return None


def same_origin(conn: HTTPConnection, settings: Settings) -> bool:
    """The request comes from the service's own pages (its Origin's host is the Host it was
    sent to; a proxy may drop the port) or from a CORS origin, or names no origin (not a browser)."""
    origin = conn.headers.get("origin")
    if origin is None or origin in settings.cors_origins:
        return True
    host = (conn.headers.get("host") or "").rsplit(":", 1)[0].strip("[]").lower()
    return (urlsplit(origin).hostname or "") == host


def _cross_site_session(conn: HTTPConnection, settings: Settings, how: str | None) -> bool:
    """A session cookie used, from another site, for a WebSocket or a request that changes something."""
    writes = conn.scope["type"] == "websocket" or conn.scope.get("method") not in _SAFE_METHODS
    return how == "cookie" and writes and not same_origin(conn, settings)


def key_ok(conn: HTTPConnection, settings: Settings) -> bool:
    """The caller may use the API (see the module's docstring)."""
    how = authenticate(conn, settings)
    return how is not None and not _cross_site_session(conn, settings, how)


async def require_api_key(conn: HTTPConnection, settings: SettingsDep) -> None:
    if conn.scope["type"] == "websocket":
        return  # the socket handler checks key_ok and closes with 1008 itself
    how = authenticate(conn, settings)
    if how is None:
        raise HTTPException(401, "missing or wrong API key: send 'Authorization: Bearer <key>' (a browser signs "
                                 "in at /)", headers={"WWW-Authenticate": "Bearer"})
    if _cross_site_session(conn, settings, how):
        raise HTTPException(403, "a page of another site cannot use this browser's voxlight session")


VolumeId = Annotated[str, Path(pattern=ID_PATTERN, description=f"volume id ('{DEMO_ID}' is the demo)")]


async def find_volume(conn: HTTPConnection, state: AppState, volume_id: str):
    """The stored record, or the DICOMweb fetch job of a volume not stored yet, or None.

    A volume from a passthrough DICOMweb source is found only for callers whose
    credentials its PACS accepts for that series (DicomwebError 401/403).
    """
    rec = await anyio.to_thread.run_sync(state.store.lookup, volume_id)
    cred = caller_credential(conn, state.settings.api_key)
    if rec is not None:
        if state.dicomweb.restricted(rec.meta):
            await anyio.to_thread.run_sync(state.dicomweb.authorize_volume, rec.meta, cred)
        return rec
    job = state.dicomweb.job(volume_id)
    if job is not None:
        await anyio.to_thread.run_sync(state.dicomweb.authorize, job.source, job.study, job.series, cred)
    return job


async def get_record(volume_id: VolumeId, state: StateDep, conn: HTTPConnection) -> VolumeRecord:
    """A stored volume; one still being fetched answers 503 + Retry-After, a failed fetch its error."""
    found = await find_volume(conn, state, volume_id)
    if found is None:
        raise HTTPException(404, f"unknown volume {volume_id!r}; GET /volumes lists them")
    if not isinstance(found, VolumeRecord):
        raise found.error()
    return found


RecordDep = Annotated[VolumeRecord, Depends(get_record)]
