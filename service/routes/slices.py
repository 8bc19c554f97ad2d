"""GET /volumes/{id}/slice: a planar slice or thick slab of the stored voxels (voxlight/slices.py),
windowed in the volume's units, as PNG or JPEG.  Made with numpy on a worker thread of the
service process: it never waits for the render queue."""

from __future__ import annotations

import json
import time
from typing import Annotated, Literal

import anyio
from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import Response

from ... import segmentation as seg
from ... import slices
from ...segmentation import ID_PATTERN, STYLES_PATTERN
from ...encode import encode_image
from ..deps import RecordDep, StateDep

router = APIRouter(prefix="/volumes/{volume_id}", tags=["slices"])

_NUMBER = r"[-+]?([0-9]+(\.[0-9]*)?|\.[0-9]+)([eE][-+]?[0-9]+)?"

SLICE_HEADER = "X-Voxlight-Slice"
_SLICE_DOC = ("JSON: where the picture lies (`origin_mm`: pixel (0, 0)'s centre, `column_mm` and `row_mm`: "
              "one pixel along the image's x and y, `normal`, in mm of the centred LPS frame the render "
              "endpoint's camera uses), `width`, `height`, `thickness_mm` and `planes` of the slab, and the "
              "`window` it was windowed with: [level, width], and `slab`: how a slab's planes were combined "
              "(null: one plane)")
_RESPONSES = {200: {"content": {"image/png": {}, "image/jpeg": {}}, "description": "the slice (8-bit grey)",
                    "headers": {SLICE_HEADER: {"description": _SLICE_DOC, "schema": {"type": "string"}}}},
              400: {"description": "the plane misses the volume"}}


@router.get("/slice", summary="A slice or thick slab (MIP, MinIP, average) of the volume, windowed",
            response_class=Response, responses=_RESPONSES)
async def slice_image(
    record: RecordDep, state: StateDep,
    plane: Annotated[Literal["axial", "coronal", "sagittal", "oblique"], Query(
        description="axial (seen from the feet), coronal (from the front), sagittal (from the patient's "
                    "left), or oblique (through `position` with `normal`)")] = "axial",
    position: Annotated[str | None, Query(
        max_length=100, pattern=rf"^{_NUMBER}(,{_NUMBER},{_NUMBER})?$",
        description="x,y,z in mm (LPS: x towards the patient's left, y posterior, z "
                    "superior; 0,0,0 the volume box's centre) of a point the plane passes "
                    "through, or one number: mm along the normal from the centre; default "
                    "the centre. An axis plane shows the nearest voxel slice")] = None,
    normal: Annotated[str | None, Query(max_length=100, pattern=rf"^{_NUMBER},{_NUMBER},{_NUMBER}$",
                                        description="x,y,z: the oblique plane's normal (only with "
                                                    "plane=oblique)")] = None,
    thickness: Annotated[float, Query(ge=0, le=slices.MAX_SLAB_MM, description="slab thickness in mm "
                                                                                 "(0: a thin slice)")] = 0.0,
    slab: Annotated[Literal["mip", "minip", "average"], Query(
        description="how a slab's planes combine: maximum, minimum or mean intensity")] = "mip",
    level: Annotated[float | None, Query(ge=-1e5, le=1e5, description="window centre in the volume's units "
                                                                     "(HU for CT); default: CT 40, else "
                                                                     "from the volume's values")] = None,
    width: Annotated[float | None, Query(gt=0, le=1e6, description="window width in the volume's units; "
                                                                  "default: CT 400, else the 1st to "
                                                                  "99.5th percentile")] = None,
    format: Annotated[Literal["png", "jpeg"], Query(description="image format")] = "png",
    quality: Annotated[int, Query(ge=1, le=100, description="JPEG quality")] = 90,
    segmentation: Annotated[str | None, Query(pattern=ID_PATTERN, description=(
        "a segmentation of the volume (GET /volumes/{id}/segmentations) drawn over the slice: each "
        "visible label filled and outlined in its colour (a slab: its middle plane's labels)"))] = None,
    labels: Annotated[str, Query(pattern=STYLES_PATTERN, max_length=8000, description=(
        "with segmentation: the labels' colours, opacities and visibility, as the render endpoint's "
        "labels"))] = "",
) -> Response:
    volume = record.volume
    try:
        point = slices.parse_vector(position, "position")
        direction = slices.parse_vector(normal, "normal")
        if direction is not None and direction.size != 3:
            raise ValueError("normal must be three numbers x,y,z")
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    label_map = None
    if segmentation is not None:
        label_map = await anyio.to_thread.run_sync(state.segmentations.label_map, record, segmentation)
        if label_map is None:
            raise HTTPException(404, f"volume {record.id!r} has no segmentation {segmentation!r}; GET /volumes/"
                                     f"{record.id}/segmentations lists them")
    started = time.perf_counter()

    def make():
        values, geometry = slices.make_slice(volume, plane, point, direction, thickness, slab,
                                             max_size=state.settings.max_image_size)
        lv, wd = slices.default_window(volume)
        lv, wd = (lv if level is None else level), (wd if width is None else width)
        grey = slices.windowed(values, lv, wd)
        image = grey[..., None]
        if label_map is not None:  # the labels over the grey (voxlight/segmentation.py overlay)
            drawn = seg.slice_labels(label_map, geometry.origin_mm, geometry.column_mm, geometry.row_mm,
                                     geometry.width, geometry.height)
            colours = seg.label_colours(label_map.header)  # every label's (the store's record lists them all)
            values_of = sorted(colours)
            table = seg.style_table(values_of, seg.parse_label_styles(labels), {v: {"color": c} for v, c in colours.items()})
            image = seg.overlay(grey, drawn, table, seg.label_index(values_of))
        made = time.perf_counter()
        body = encode_image(image, format, quality)
        return body, geometry, lv, wd, made

    try:
        body, geometry, lv, wd, made = await anyio.to_thread.run_sync(make)
    except slices.SliceError as exc:
        raise HTTPException(400, str(exc)) from None
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    done = time.perf_counter()
    info = {**geometry.describe(), "window": [lv, wd], "slab": slab if geometry.planes > 1 else None}
    state.metrics.requests.labels("slice", "200").inc()
    return Response(body, media_type=f"image/{format}", headers={
        SLICE_HEADER: json.dumps(info, separators=(",", ":")),
        "Server-Timing": f"slice;dur={(made - started) * 1000:.1f}, encode;dur={(done - made) * 1000:.1f}",
        "Cache-Control": "no-store"})
