"""GET and POST /volumes/{id}/turntable: the view turned once about the superior axis, an animated
GIF or WebP or an MP4 of converged frames (the viewer's Save turntable; the CLI's --turntable writes
PNGs).  GET takes a preset's TF in its query; POST a JSON body, which may carry an inline (edited)
TF as POST .../render does."""

from __future__ import annotations

import re
import time
from typing import Annotated, Literal

import anyio
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import Response
from pydantic import Field, create_model

from ...encode import ANIMATION_TYPES, decode_image, encode_animation
from ..deps import RecordDep, StateDep
from ..frames import render_frame
from ..schemas import RenderBody, RenderParams

router = APIRouter(prefix="/volumes/{volume_id}", tags=["render"])

# A turntable is many converged frames: its work is bounded by its pixels in all (the setting
# VOXLIGHT_MAX_TURNTABLE_PIXELS) and its frames are smaller than a still's limit.
MAX_TURNTABLE_EDGE = 384
_TURN_FIELDS = {
    "width": (int, Field(256, ge=16, le=MAX_TURNTABLE_EDGE, description="frame width in pixels")),
    "height": (int, Field(256, ge=16, le=MAX_TURNTABLE_EDGE, description="frame height in pixels")),
    "frames": (int, Field(24, ge=4, le=72, description="frames in one turn: the azimuth steps by 360/frames from "
                                                       "the view's")),
    "fps": (int, Field(12, ge=1, le=50, description="frames a second of the animation")),
    "format": (Literal["gif", "webp", "mp4"],
               Field("gif", description="gif (looping, 256 colours), webp (looping animated WebP, lossy at "
                                        "`quality`) or mp4 (H.264, yuv420p; `quality` sets its rate factor)")),
}
_TURN_ONLY = {"frames", "fps", "format", "quality", "session"}  # not a frame's
# A frame's parameters (the view the turn starts from) and the turn's: in the query, or in a JSON body
TurntableParams = create_model("TurntableParams", __base__=RenderParams, **_TURN_FIELDS)
TurntableBody = create_model("TurntableBody", __base__=RenderBody, **_TURN_FIELDS)


def file_name(volume_name: str, mode: str, ext: str) -> str:
    """A readable file name: the volume's name, the mode and the time ("demo_mip_2026-12-20_0130.gif"),
    nothing in it that a shell or a file system minds (every run of other characters, spaces too, one
    "_"; the viewer's Save PNG names its files by the same rule, viewer.js saveName)."""
    safe = re.sub(r"[^A-Za-z0-9.-]+", "_", volume_name).strip("._-")[:60].rstrip("._-") or "volume"
    return f"{safe}_{mode}_{time.strftime('%Y-%m-%d_%H%M')}.{ext}"


_RESPONSES = {200: {"content": {t: {} for t in ANIMATION_TYPES.values()}, "description": "the animation"},
              503: {"description": "render queue full (Retry-After) or renderer unavailable"}}


@router.get("/turntable", summary="One turn about the superior axis as an animated GIF or WebP or an MP4 of "
                                  "converged frames", response_class=Response, responses=_RESPONSES)
async def turntable(record: RecordDep, state: StateDep, request: Request,
                    params: Annotated[TurntableParams, Query()]) -> Response:
    return await _turn(record, state, request, params, RenderParams)


@router.post("/turntable", summary="A turntable of a JSON body's view, an inline (edited) TF too",
             response_class=Response, responses=_RESPONSES)
async def turntable_of_body(record: RecordDep, state: StateDep, request: Request, params: TurntableBody) -> Response:
    return await _turn(record, state, request, params, RenderBody)


async def _turn(record, state, request: Request, params, frame_model) -> Response:
    limit = state.settings.max_turntable_pixels
    if params.frames * params.width * params.height > limit:
        raise HTTPException(422, f"a turntable is at most {limit} pixels in all (frames x width x height), "
                                 f"got {params.frames} of {params.width}x{params.height}")
    base = params.model_dump(exclude=_TURN_ONLY)
    images = []
    for k in range(params.frames):
        # each frame converged (its illumination is the first frame's: only the camera moves)
        one = frame_model.model_validate({**base, "azimuth": params.azimuth + 360.0 * k / params.frames,
                                          "converge": True, "interactive": False, "format": "png"})
        frame = await render_frame(state, record, one, connection=request)
        images.append(await anyio.to_thread.run_sync(decode_image, frame.body))
    body = await anyio.to_thread.run_sync(encode_animation, images, params.fps, params.format, params.quality)
    state.metrics.requests.labels("turntable", "200").inc()
    name = file_name(record.meta.get("name") or record.id, params.mode, params.format)
    return Response(body, media_type=ANIMATION_TYPES[params.format],
                    headers={"Content-Disposition": f'attachment; filename="{name}"', "Cache-Control": "no-store"})
