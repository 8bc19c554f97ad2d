"""The work one frame request may cause (plain Python, no GL).

A request's ray casting costs about one sample per ray and step: rays =
width x height, steps along a ray at most the volume's diagonal over the
sample step (the finest spacing / samples_per_voxel; empty-space skipping
only lowers it).  `fit()` brings a request within a budget of such samples
by lowering `samples_per_voxel` (a coarser step; the picture barely changes
since opacity is per millimetre), down to its minimum; a request still over
budget there is refused naming the parameters to lower.  The refinement a
request asks for (`converge`, `steps`) is bounded in time instead
(`RefinePolicy.limit_ms`, passed beside the request and checked by the renderer
between steps).
"""

from __future__ import annotations

import math
from dataclasses import replace

from .request import RenderRequest
from .volume import Volume

MIN_SAMPLES_PER_VOXEL = 0.25  # the request field's lower bound (voxlight/request.py)


class OverBudget(ValueError):
    """Even at the coarsest sampling the frame is over the work budget."""


def ray_samples(volume: Volume, request: RenderRequest) -> float:
    """Upper bound of the ray caster's samples for this frame."""
    diag_mm = math.sqrt(sum(float(e) ** 2 for e in volume.extent_mm))
    step_mm = min(float(s) for s in volume.spacing) / max(request.samples_per_voxel, 1e-3)
    return float(request.width) * float(request.height) * max(1.0, diag_mm / step_mm)


def fit(volume: Volume, request: RenderRequest, max_samples: float) -> tuple[RenderRequest, str | None]:
    """The request within `max_samples`, and what was lowered to get there (None: nothing)."""
    need = ray_samples(volume, request)
    if need <= max_samples:
        return request, None
    spv = request.samples_per_voxel * max_samples / need
    if spv < MIN_SAMPLES_PER_VOXEL:
        at_min = ray_samples(volume, replace(request, samples_per_voxel=MIN_SAMPLES_PER_VOXEL))
        raise OverBudget(f"a {request.width}x{request.height} frame of this volume needs about {at_min:.3g} ray "
                         f"samples even at samples_per_voxel {MIN_SAMPLES_PER_VOXEL}; this service allows "
                         f"{max_samples:.3g} a frame: lower width and height")
    spv = math.floor(spv * 1000) / 1000
    note = (f"samples_per_voxel {request.samples_per_voxel:g} -> {spv:g}: the frame would need {need:.3g} ray "
            f"samples, over the limit of {max_samples:.3g}")
    return replace(request, samples_per_voxel=spv), note
