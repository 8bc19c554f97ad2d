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
     time and a random session id, signed with a key derived from the API key, so
     every replica accepts it and changing the API key ends all sessions; signing
     out (`DELETE /session`) revokes that id on every replica (a marker in the
     shared data directory).  A malformed value is no session (401).  A request
     authenticated by the cookie that could change something (not
     GET/HEAD/OPTIONS), and every WebSocket, must come from the service's own
     origin, scheme, host and port alike (or a CORS origin): another site, or
     another port of this host, cannot use a signed-in browser;
  3. `?api_key=<key>` in the URL, for scripts that cannot send headers
     (`<img src=".../stream?...">`).  The viewer never puts the key in a URL
     (the access log masks it anyway).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import secrets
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
from .segmentations import SegmentationStore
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
    segmentations: SegmentationStore | None = None  # label maps beside the volumes (service/segmentations.py)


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


# expiry . session id . MAC, all ASCII: anything else (5000 digits, a non-ASCII stamp) is no session
_TOKEN_RE = re.compile(r"^([0-9]{1,12})\.([0-9a-f]{32})\.([0-9a-f]{64})$")
REVOKED_SESSIONS_DIR = ".revoked-sessions"
"""data_dir/.revoked-sessions/<session id>: signed out (DELETE /session) before its expiry; the
replicas share the data directory, so every one refuses the cookie from then on."""


def _session_mac(key: str, expires: int, session_id: str) -> str:
    signing = hmac.new(key.encode(), b"voxlight session", hashlib.sha256).digest()
    return hmac.new(signing, f"{expires}.{session_id}".encode(), hashlib.sha256).hexdigest()


def session_token(settings: Settings, now: float | None = None) -> tuple[str, int]:
    """A new session cookie value and its expiry (Unix seconds)."""
    expires = int((time.time() if now is None else now) + settings.session_lifetime_s)
    session_id = secrets.token_hex(16)
    return f"{expires}.{session_id}.{_session_mac(settings.api_key or '', expires, session_id)}", expires


def _valid_session(token: str | None, settings: Settings) -> tuple[int, str] | None:
    """(expiry, session id) of a well-formed, correctly signed, unexpired cookie value, else None."""
    m = _TOKEN_RE.match(token or "")
    if m is None or not settings.api_key:
        return None
    expires, session_id, mac = int(m.group(1)), m.group(2), m.group(3)
    if expires <= time.time() or not hmac.compare_digest(mac, _session_mac(settings.api_key, expires, session_id)):
        return None
    return expires, session_id


def _revoked_marker(settings: Settings, session_id: str):
    return settings.data_dir / REVOKED_SESSIONS_DIR / session_id


def session_expiry(token: str | None, settings: Settings) -> int | None:
    """The expiry of a valid, unexpired session cookie value that was not signed out, else None."""
    valid = _valid_session(token, settings)
    if valid is None or _revoked_marker(settings, valid[1]).exists():
        return None
    return valid[0]


def revoke_session(token: str | None, settings: Settings) -> None:
    """Sign a session out on every replica (a marker in the shared data directory, kept until the
    cookie would have expired anyway; sign-outs remove the expired ones)."""
    valid = _valid_session(token, settings)
    if valid is None:
        return
    folder = settings.data_dir / REVOKED_SESSIONS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    marker = folder / valid[1]
    marker.write_text(str(valid[0]), encoding="ascii")
    os.utime(marker, (valid[0], valid[0]))  # its mtime is the cookie's expiry
    now = time.time()
    for old in folder.iterdir():
        try:
            if old.stat().st_mtime < now:
                old.unlink()
        except OSError:
            pass  # another replica removed it first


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


_DEFAULT_PORTS = {"http": 80, "https": 443}
_BROWSER_SCHEMES = {"ws": "http", "wss": "https"}


def _origin_of(scheme: str, netloc: str) -> tuple[str, str, int] | None:
    """(scheme, host, port) of a web origin, the port filled in from the scheme; None if malformed."""
    try:
        parts = urlsplit(f"{scheme}://{netloc}")
        port = parts.port
    except ValueError:
        return None
    if parts.scheme not in _DEFAULT_PORTS or not parts.hostname:
        return None
    return parts.scheme, parts.hostname, port if port is not None else _DEFAULT_PORTS[parts.scheme]


def own_origin(conn: HTTPConnection) -> tuple[str, str, int] | None:
    """The origin the browser reached the service at: scheme, host and port of the request, or of
    X-Forwarded-Proto / X-Forwarded-Host where a router sets them (a page of another site cannot
    set either on a WebSocket or a form post, and any other request from it needs CORS)."""
    scheme = conn.headers.get("x-forwarded-proto") or _BROWSER_SCHEMES.get(conn.url.scheme, conn.url.scheme)
    host = conn.headers.get("x-forwarded-host") or conn.headers.get("host") or ""
    return _origin_of(scheme.split(",")[0].strip().lower(), host.split(",")[0].strip())


def same_origin(conn: HTTPConnection, settings: Settings) -> bool:
    """The request comes from the service's own pages (its Origin's scheme, host and port are
    those it was sent to: SameSite does not tell ports apart) or from a CORS origin, or names no
    origin (not a browser)."""
    origin = conn.headers.get("origin")
    if origin is None or origin in settings.cors_origins:
        return True
    scheme, _, netloc = origin.partition("://")
    theirs = _origin_of(scheme.lower(), netloc) if "/" not in netloc else None
    return theirs is not None and theirs == own_origin(conn)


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
    job = state.dicomweb.fetches.job(volume_id) if rec is None else None
    if job is not None and job.state == "ready":  # finished since the lookup: the store has it now
        rec, job = await anyio.to_thread.run_sync(state.store.lookup, job.volume_id), None
    if rec is None and job is None:  # a DICOMweb id whose series was stored already under another id
        rec = await anyio.to_thread.run_sync(state.store.alias, volume_id)
    cred = caller_credential(conn, state.settings.api_key)
    if rec is not None:
        if state.dicomweb.access.restricted(rec.meta):
            await state.dicomweb.access.check_volume(conn, rec.meta, cred)  # async: no thread held
        return rec
    if job is not None:
        await state.dicomweb.access.check(conn, job.source, job.study, job.series, cred)
    return job


async def get_record(volume_id: VolumeId, state: StateDep, conn: HTTPConnection) -> VolumeRecord:
    """A stored volume; one still being fetched answers 503 + Retry-After, a failed fetch its error."""
    return await _record(volume_id, state, conn, preview=False)


async def _record(volume_id: str, state: AppState, conn: HTTPConnection, *, preview: bool) -> VolumeRecord:
    found = await find_volume(conn, state, volume_id)
    if found is None:
        raise HTTPException(404, f"unknown volume {volume_id!r}; GET /volumes lists them")
    if isinstance(found, VolumeRecord):
        return found
    record = found.preview_record() if preview else None
    if record is None:
        raise found.error()
    return record


async def get_frame_record(volume_id: VolumeId, state: StateDep, conn: HTTPConnection) -> VolumeRecord:
    """The record a frame is cast from: a DICOMweb series still being fetched is rendered from the
    instances in so far (service/dicomweb/fetch.py Preview) rather than answered 503."""
    return await _record(volume_id, state, conn, preview=True)


RecordDep = Annotated[VolumeRecord, Depends(get_record)]
FrameRecordDep = Annotated[VolumeRecord, Depends(get_frame_record)]
