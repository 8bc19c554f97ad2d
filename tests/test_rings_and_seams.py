"""Rings and seams on a smooth opaque sphere (voxlight.phantoms.sphere, CT-AAA), measured against
what is known to be right (bench/sphere_shading.py): on a sphere every illumination term is a
smooth function of the normal, and each pixel's normal is known, so the frame minus the smooth
function of the normal that fits it is artifact; rings are its mean by the normal's angle to the
nearest grid axis, a seam its step across the plane where two levels of detail meet.

The illumination budget is set so that the blocks below z = +8 mm are stored at level 2 and
those above at level 1 (the fixture checks it), as a software renderer's budget stores most of a
large volume.  On failure the frame and its residual (x10, zoomed) go to tests/artifacts/.
Figures before the fix (each cell's surface point moved from the cell, the aprons at a level
boundary copied from the block's own border cell) and after are in the comments and
BENCHMARKS.md, "Rings and seams on opaque surfaces, round 2"."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import artifacts  # noqa: E402
from sphere_shading import Shading  # noqa: E402

from voxlight import phantoms  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

SIZE = 128
ZOOM = 1.6
RADIUS_MM, FIELD_MM = 30.0, 80.0  # 80^3 voxels of 1 mm, 5^3 blocks of 16
SEAM_Z_MM = 8.0  # the face between block layers 2 and 3 (voxel 48's lower face, about the centre)
ARTIFACTS = Path(__file__).resolve().parent / "artifacts"


def level_budget(vgpu, tf) -> int:
    """An illumination budget (stored cells) at which the occupied blocks of block layers 0-2
    are coarsened to level 2 and those above stay at level 1 (interior blocks, coarsened first,
    are not seen)."""
    occ = vgpu.blocks.occupancy(tf)
    bz = np.arange(occ.shape[0])[:, None, None]
    low = occ & (bz <= 2)
    return int(low.sum() * (16 // 2) ** 3 + (occ & ~low).sum() * 16 ** 3)


@pytest.fixture(scope="module")
def sphere_renderer(renderer):
    """The sphere on a renderer of the suite's context with that budget."""
    from voxlight.gpu.renderer import Renderer
    from voxlight.gpu.volume_gpu import VolumeGPU

    vol = phantoms.sphere(radius_mm=RADIUS_MM, field_mm=FIELD_MM)
    probe = VolumeGPU(renderer.ctx, vol)
    budget = level_budget(probe, preset("CT-AAA"))
    lod = probe.blocks.levels_of_detail(preset("CT-AAA"), budget, spacing=probe.spacing)
    probe.release()
    # the front face's blocks (y layer 0, x layers 1-3): level 2 up to layer 2, level 1 above
    assert np.array_equal(lod[1:4, 0, 1:4], [[2] * 3, [2] * 3, [1] * 3]), lod[:, 0]
    r = Renderer(ctx=renderer.ctx, memory_budget_bytes=1 << 30, illumination_voxels=budget)
    r.add_volume("sphere", vol)
    yield r, vol
    r.close()


def shading(sphere_renderer, mode: str, **params) -> Shading:
    r, vol = sphere_renderer
    req = artifacts.request(vol, mode, SIZE, "CT-AAA", zoom=ZOOM, **params)
    rgba = r.render("sphere", dataclasses.replace(req, converge=True)).rgba
    return Shading(rgba, vol, req, RADIUS_MM, preset("CT-AAA").specular_power)


@pytest.fixture(scope="module")
def shaded(sphere_renderer):
    cache = {}

    def get(mode):
        if mode not in cache:
            cache[mode] = shading(sphere_renderer, mode)
        return cache[mode]

    return get


def test_the_geometry_matches_the_frame(sphere_renderer, shaded):
    """The analytic normals are those of the frame: the sphere's disc where the frame is opaque."""
    s = shaded("diffuse")
    opaque = s.rgba[..., 3] > 128
    assert (s.hit & opaque).sum() / (s.hit | opaque).sum() > 0.97
    assert s.mask.sum() > 1500


# Rings (grey levels, RMS of the angle profile) at 128^2, before -> after the fix: lao 1.10 -> 0.46,
# scattering 1.12 -> 0.31, global 0.25 -> 0.12; lao_diffuse 1.67 -> 1.40, with diffuse's own 1.35 (its
# normals, from the gradient texture, not the illumination).
RING_LIMITS = {"lao": 0.65, "scattering": 0.5, "global": 0.2}


@pytest.mark.parametrize("mode", sorted(RING_LIMITS))
def test_no_rings_in_the_light_on_a_smooth_opaque_sphere(shaded, mode):
    s = shaded(mode)
    rings = s.rings()
    assert rings < RING_LIMITS[mode], (mode, rings, s.save(ARTIFACTS, f"rings_{mode}"))


def test_lao_diffuse_adds_no_rings_to_diffuse_s(shaded):
    """lao_diffuse is diffuse's shading times the LAO light: its rings hardly stronger than
    diffuse's own (whose come from the normals, not the illumination)."""
    own = shaded("diffuse").rings()
    s = shaded("lao_diffuse")
    rings = s.rings()
    assert rings < 1.1 * own + 0.05, (rings, own, s.save(ARTIFACTS, "rings_lao_diffuse"))


NEIGHBOUR_PLANES = [SEAM_Z_MM + d for d in (-6.0, -5.0, -4.0, -3.0, 3.0, 4.0, 5.0, 6.0)]


# The step across the seam / the largest beside it (grey levels), before -> after: lao 3.63 / 0.34 ->
# 0.70 / 0.31, lao_diffuse 4.58 / 0.67 -> 0.90 / 0.89, scattering 1.42 / 0.43 -> 0.60 / 0.94.
@pytest.mark.parametrize("mode", ["lao", "lao_diffuse", "scattering"])
def test_no_seam_where_two_levels_of_detail_meet(sphere_renderer, mode):
    """The step across the face between the level-2 and the level-1 blocks hardly larger than the
    steps across the planes beside it.  With 128 LAO directions: the default 32 leave a blotchy
    pattern of the direction set over the sphere (steps of about 1.2 grey levels beside the seam)
    that would hide it."""
    s = shading(sphere_renderer, mode, lao_directions=128)
    seam = float(np.abs(s.steps([SEAM_Z_MM]))[0])
    beside = float(np.abs(s.steps(NEIGHBOUR_PLANES)).max())
    assert seam <= 2.0 * beside + 0.25, (mode, seam, beside, s.save(ARTIFACTS, f"seam_{mode}"))
