"""The gradient-shaded modes' normals on a smooth opaque sphere (voxlight.phantoms.sphere, CT-AAA,
bench/sphere_shading.py): the rings of a frame's residual against the smooth function of the
analytic normal that fits it.  The gradient texture's unit normals in RGBA8 from plain central
differences drew them, and a voxel-scale hatching on the demo head's cranium (the viewer's first
picture); BENCHMARKS.md 'Normals: hatching and rings in diffuse' (bench/normals_hatching.py).
On failure the frame and its residual (x10, zoomed) go to tests/artifacts/."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import artifacts  # noqa: E402
from sphere_shading import Shading  # noqa: E402

from voxlight import phantoms  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

RADIUS_MM, FIELD_MM = 30.0, 80.0
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"
# 128^2, converged: RGBA8 unit normals of central differences 1.35 (diffuse) and 1.68
# (lao_diffuse); RGBA16F gradients of the Sobel-smoothed value 0.99 and 1.34.
RING_LIMITS = {"diffuse": 1.15, "lao_diffuse": 1.5}


@pytest.mark.parametrize("mode", sorted(RING_LIMITS))
def test_the_gradient_shaded_sphere_has_no_normal_rings(renderer, mode):
    from voxlight.gpu.renderer import Renderer

    vol = phantoms.sphere(radius_mm=RADIUS_MM, field_mm=FIELD_MM)
    r = Renderer(ctx=renderer.ctx)
    try:
        r.add_volume("sphere", vol)
        req = artifacts.request(vol, mode, 128, "CT-AAA", zoom=1.6)
        rgba = r.render("sphere", dataclasses.replace(req, converge=True)).rgba
    finally:
        r.close()
    s = Shading(rgba, vol, req, RADIUS_MM, preset("CT-AAA").specular_power)
    rings = s.rings()
    assert rings < RING_LIMITS[mode], (mode, rings, s.save(ARTIFACTS, f"normal_rings_{mode}"))
