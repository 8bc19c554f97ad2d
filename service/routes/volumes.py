"""/volumes: upload, list, describe, delete."""

from __future__ import annotations

import functools
import re
from typing import Annotated

import anyio
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import JSONResponse

from ...io import formats
from ...io._common import voxel_limit
from ..deps import DEMO_ID, RecordDep, StateDep, VolumeId, find_volume
from ..store import AlreadyStored, UploadError, VolumeRecord
from .uploads import multipart_upload, upload_body

router = APIRouter(prefix="/volumes", tags=["volumes"])

IDEMPOTENCY_HEADER = "Idempotency-Key"
_KEY_RE = re.compile(r"^[\x21-\x7e]{1,255}$")

_UPLOAD_DOC = {
    "parameters": [{"name": IDEMPOTENCY_HEADER, "in": "header", "required": False,
                    "schema": {"type": "string", "pattern": r"^[!-~]{1,255}$"},
                    "description": "any unique string per upload (a UUID): a retry with the same key and "
                                   "file answers with the first upload's record instead of storing it again "
                                   "(for 24 h; the same key with another file: 422)"}],
    "requestBody": upload_body(formats.summary() + " (GET /formats lists them)",
                               "display name (default: the header's description, else modality and size; never "
                               "the file name)"),
}


@router.get("", summary="List volumes (not those of passthrough DICOMweb sources: GET each by id)")
async def list_volumes(state: StateDep) -> list[dict]:
    await anyio.to_thread.run_sync(state.store.refresh)
    return [r.describe() for r in state.store.list() if not state.dicomweb.access.restricted(r.meta)]


@router.get("/{volume_id}", summary="Describe a volume (the `voxlight info` fields and its `state`)",
            description="`state` is `ready`, or for a series opened from a DICOMweb source `fetching` "
                        "(with `progress`: instances done/total, bytes) or `failed` (with `reason`, `status`).")
async def get_volume(volume_id: VolumeId, state: StateDep, request: Request) -> dict:
    found = await find_volume(request, state, volume_id)
    if found is None:
        raise HTTPException(404, f"unknown volume {volume_id!r}; GET /volumes lists them")
    return found.describe()


@router.get("/{volume_id}/histogram", summary="Voxel counts over the volume's value range (for a TF editor)")
async def histogram(record: RecordDep, bins: Annotated[int, Query(ge=16, le=1024)] = 256) -> dict:
    """`counts[i]` voxels have values in bin i of `bins` equal bins over `range` (computed once
    per volume and bin count)."""
    return await anyio.to_thread.run_sync(record.volume.histogram, bins)


@router.delete("/{volume_id}", status_code=204, summary="Delete a volume from disk and GPU")
async def delete_volume(volume_id: VolumeId, state: StateDep, request: Request) -> None:
    if volume_id == DEMO_ID:
        raise HTTPException(409, "the demo volume is built in and cannot be deleted")
    found = await find_volume(request, state, volume_id)
    if found is not None and not isinstance(found, VolumeRecord):
        raise HTTPException(409, f"volume {volume_id!r} is being fetched from a DICOMweb source; delete it "
                                 f"once it is ready" if found.state == "fetching" else
                                 f"the fetch of volume {volume_id!r} failed; there is nothing to delete")
    if not await anyio.to_thread.run_sync(state.store.delete, volume_id):  # releases its GPU state too
        raise HTTPException(404, f"unknown volume {volume_id!r}")


@router.post("", status_code=201, summary="Upload a volume", openapi_extra=_UPLOAD_DOC,
             responses={200: {"description": "a DICOM series stored already (the same Series Instance UID and "
                                             "instances, uploaded or fetched over DICOMweb): that volume's record"}})
async def upload_volume(request: Request, state: StateDep) -> dict:
    key = request.headers.get(IDEMPOTENCY_HEADER)
    if key is not None and not _KEY_RE.match(key):
        raise HTTPException(400, f"{IDEMPOTENCY_HEADER} must be 1 to 255 visible ASCII characters")
    async with multipart_upload(request, state.settings, "the volume") as (form, upload):
        name = form.get("name")
        name = name if isinstance(name, str) and name.strip() else None
        filename = upload.filename or ""
        try:
            ws = await anyio.to_thread.run_sync(state.store.workspace)
            try:
                target, sha = await anyio.to_thread.run_sync(state.store.receive, upload.file, ws)
            except BaseException:
                state.store.release_workspace(ws)
                raise
            # every reader refuses a header over the voxel limit before it reads or allocates the
            # data (the worker thread runs in a copy of this context)
            with voxel_limit(state.settings.max_voxels):
                record = await anyio.to_thread.run_sync(functools.partial(
                    state.store.ingest, target, filename, name, idempotency_key=key, content_sha256=sha))
        except UploadError as exc:
            raise HTTPException(exc.status, exc.detail) from None
        except AlreadyStored as same:
            return JSONResponse(same.record.describe(), status_code=200,
                                headers={"Location": f"/volumes/{same.record.id}"})
    return record.describe()
