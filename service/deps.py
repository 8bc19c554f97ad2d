"""Dependencies shared by the routes (`Annotated` aliases)."""

from __future__ import annotations

import hmac

import anyio
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, HTTPException, Path
from starlette.requests import HTTPConnection

from .dicomweb import Dicomweb, caller_credential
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
    loaded: bool = False


async def get_state(conn: HTTPConnection) -> AppState:
    return conn.app.state.voxlight


StateDep = Annotated[AppState, Depends(get_state)]


async def get_app_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.voxlight.settings


SettingsDep = Annotated[Settings, Depends(get_app_settings)]


def key_ok(conn: HTTPConnection, settings: Settings) -> bool:
    """Bearer token in Authorization, or ?api_key= (for <img> and WebSocket URLs)."""
    if not settings.api_key:
        return True
    given = None
    auth = conn.headers.get("authorization", "")
    if auth[:7].lower() == "bearer ":
        given = auth[7:].strip()
    if given is None:
        given = conn.query_params.get("api_key")
    return given is not None and hmac.compare_digest(given.encode(), settings.api_key.encode())


async def require_api_key(conn: HTTPConnection, settings: SettingsDep) -> None:
    if conn.scope["type"] == "websocket":
        return  # the socket handler checks ?api_key= and closes with 1008 itself
    if not key_ok(conn, settings):
        raise HTTPException(401, "missing or wrong API key: send 'Authorization: Bearer <key>'",
                            headers={"WWW-Authenticate": "Bearer"})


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
