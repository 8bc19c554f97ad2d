"""A frame-time target for drag frames under load (VTK's desired update rate, ParaView's
interactive LOD, trame's interactive ratio).

While other frames wait for the render thread, every millisecond a frame takes is added to
the wait of each frame behind it.  A drag frame (`RenderRequest.interactive`: the camera is
moving, the picture is on screen for a fraction of a second) that starts while others wait is
therefore rendered with fewer rays so that its ray casting keeps within `target_ms`: at a
resolution scale s (s^2 of the rays), down to `min_scale`, and upsampled (bilinear) to the size
the client asked for, so the client's request pattern and what it receives stay the same.
Stills and the frames of an idle service are always rendered in full, so the picture a user
stops on is the full-quality one.

The cost model is the one measured fact that matters here: a frame's ray casting scales with
its rays (bench/frame_cost.py: 8 % of a frame is fixed per ray, the rest is the march along it),
so the render thread keeps, per volume, mode and sample step, the milliseconds per ray of the
latest drag frames (an exponential average, so it follows the view and the machine's load) and
picks s = sqrt(target / predicted) for the next one.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..request import Frame, RenderRequest

MIN_EDGE = 16  # the request model's smallest width / height
SMOOTHING = 0.3  # weight of the newest frame in the per-ray cost


class InteractiveTarget:
    """Chooses the resolution of drag frames under load; used only on the render thread."""

    def __init__(self, target_ms: float, min_scale: float = 0.5) -> None:
        self.target_ms = float(target_ms)
        self.min_scale = float(min_scale)
        self._ms_per_ray: dict[tuple, float] = {}

    @staticmethod
    def _key(volume_id: str, request: RenderRequest) -> tuple:
        return (volume_id, request.mode, request.samples_per_voxel)

    def plan(self, volume_id: str, request: RenderRequest, waiting: int) -> tuple[RenderRequest, str | None]:
        """The request to render (a drag frame under load: fewer rays), and what was lowered (None:
        nothing).  `waiting`: frames queued behind this one."""
        if not request.interactive or waiting <= 0 or self.target_ms <= 0:
            return request, None
        per_ray = self._ms_per_ray.get(self._key(volume_id, request))
        if per_ray is None:  # not measured yet: this frame measures it
            return request, None
        predicted = per_ray * request.width * request.height
        if predicted <= self.target_ms:
            return request, None
        scale = max(self.min_scale, math.sqrt(self.target_ms / predicted))
        width = max(MIN_EDGE, round(request.width * scale))
        height = max(MIN_EDGE, round(request.height * scale))
        if (width, height) == (request.width, request.height):
            return request, None
        note = (f"drag frame under load: rendered at {width}x{height} and upsampled to {request.width}x"
                f"{request.height} (frame-time target {self.target_ms:g} ms, {waiting} frames waiting)")
        return replace(request, width=width, height=height), note

    def observe(self, volume_id: str, rendered: RenderRequest, frame: Frame) -> None:
        """Learn the per-ray cost from a drag frame just rendered (at whatever resolution)."""
        if not rendered.interactive:
            return
        ms = frame.timings_ms.get("raycast", 0.0) + frame.timings_ms.get("readback", 0.0)
        if ms <= 0.0:
            return
        key = self._key(volume_id, rendered)
        per_ray = ms / (rendered.width * rendered.height)
        old = self._ms_per_ray.get(key)
        self._ms_per_ray[key] = per_ray if old is None else old + SMOOTHING * (per_ray - old)


def upsample(rgba: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize of an (h, w, 4) uint8 frame to (height, width, 4), pixel centres aligned."""
    h, w = rgba.shape[:2]
    if (h, w) == (height, width):
        return rgba

    def axis(n_out: int, n_in: int):
        x = np.clip((np.arange(n_out, dtype=np.float32) + 0.5) * (n_in / n_out) - 0.5, 0.0, n_in - 1)
        i0 = np.floor(x).astype(np.intp)
        i1 = np.minimum(i0 + 1, n_in - 1)
        return i0, i1, (x - i0).astype(np.float32)

    y0, y1, fy = axis(height, h)
    x0, x1, fx = axis(width, w)
    src = rgba.astype(np.float32)
    rows = src[y0] + (src[y1] - src[y0]) * fy[:, None, None]
    out = rows[:, x0] + (rows[:, x1] - rows[:, x0]) * fx[None, :, None]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)
