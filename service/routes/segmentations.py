"""/volumes/{id}/segmentations: label maps on a volume's grid, drawn with it as lit surfaces.

A frame draws one with `segmentation=<id>` (and `labels=`, `show_volume=`: voxlight/segmentation.py
LabelView); the store is service/segmentations.py.
"""

from __future__ import annotations

import functools
from typing import Annotated

import anyio
from fastapi import APIRouter, HTTPException, Path, Request

from ...io import formats
from ...segmentation import ID_PATTERN, MAX_LABELS
from ..deps import RecordDep, StateDep
from ..segmentations import MAX_TABLE_BYTES, read_table
from ..store import UploadError
from .uploads import multipart_upload, upload_body

router = APIRouter(prefix="/volumes/{volume_id}/segmentations", tags=["segmentations"])

SegmentationId = Annotated[str, Path(pattern=ID_PATTERN, description="segmentation id (from the list)")]

_LABELS_DOC = ("a label table: JSON {\"1\": \"spleen\", \"2\": {\"name\": \"kidney_right\", \"color\": \"#ff0000\"}} "
               "or a colour table as 3D Slicer and ITK-SNAP write it (`value name r g b [a]` a line, 0..255); "
               f"at most {MAX_TABLE_BYTES} bytes")
_UPLOAD_DOC = {
    "requestBody": upload_body("the label map: whole numbers on the volume's grid (0 background, at most "
                               f"{MAX_LABELS} labels), in any volume format: {formats.summary()}",
                               "display name (default: the file header's description; never the file name)",
                               labels={"type": "string", "format": "binary", "description": _LABELS_DOC}),
}
_RECORD = ("`labels`: per label its `value`, `name` (the label table's, else `label <value>`), `voxels` "
           "(count) and default `color`")


@router.get("", summary="List a volume's segmentations with their labels", description=_RECORD)
async def list_segmentations(record: RecordDep, state: StateDep) -> list[dict]:
    return await anyio.to_thread.run_sync(state.segmentations.list, record.id)


@router.get("/{segmentation_id}", summary="Describe one segmentation", description=_RECORD)
async def get_segmentation(record: RecordDep, state: StateDep, segmentation_id: SegmentationId) -> dict:
    meta = await anyio.to_thread.run_sync(state.segmentations.get, record.id, segmentation_id)
    if meta is None:
        raise HTTPException(404, f"volume {record.id!r} has no segmentation {segmentation_id!r}; "
                                 f"GET /volumes/{record.id}/segmentations lists them")
    return meta


@router.delete("/{segmentation_id}", status_code=204, summary="Delete a segmentation")
async def delete_segmentation(record: RecordDep, state: StateDep, segmentation_id: SegmentationId) -> None:
    if not await anyio.to_thread.run_sync(state.segmentations.delete, record.id, segmentation_id):
        raise HTTPException(404, f"volume {record.id!r} has no segmentation {segmentation_id!r}")
    state.worker.forget_labels(record.id, segmentation_id)


@router.post("", status_code=201, summary="Attach a segmentation (a label map on the volume's grid)",
             openapi_extra=_UPLOAD_DOC, description=_RECORD)
async def upload_segmentation(record: RecordDep, request: Request, state: StateDep) -> dict:
    async with multipart_upload(request, state.settings, "the label map", max_files=2) as (form, upload):
        name = form.get("name")
        name = " ".join(name.split())[:64] if isinstance(name, str) and name.strip() else None
        try:
            table = form.get("labels")
            table = await anyio.to_thread.run_sync(read_table, table) if table is not None else None
            ws = await anyio.to_thread.run_sync(state.store.workspace)
            try:
                target, _ = await anyio.to_thread.run_sync(state.store.receive, upload.file, ws)
                return await anyio.to_thread.run_sync(functools.partial(
                    state.segmentations.add, record, target, upload.filename or "", name=name, table=table))
            finally:
                state.store.release_workspace(ws)
        except UploadError as exc:
            raise HTTPException(exc.status, exc.detail) from None
