"""Thick slices (issue 18, item 4): `smooth_slices` reads the value and the shading gradient as a
cubic B-spline along the coarse axes (shaders/include/volume.glsl texture_filtered), where the
linear filter is C0 across each slice and draws terraces on a surface at a slant to the slices.

The fetch is checked against a numpy B-spline of its four taps (the GLSL builds it from two
linear fetches an axis), and the terraces on a sphere of 1x1x2 mm voxels by the high-pass
energy of its diffuse picture, as tests/test_artifacts.py measures grain and rings."""

from __future__ import annotations

import dataclasses

import moderngl
import numpy as np
import pytest

from voxlight import phantoms
from voxlight.gpu.raycast import smooth_axes
from voxlight.phantoms import high_pass, lit_face, luminance
from voxlight.service.schemas import RenderParams, to_request

SIZE = 128


@pytest.mark.parametrize("spacing, axes", [((1, 1, 2), 0b100), ((1, 1, 1), 0), ((1, 1, 1.1), 0),
                                           ((0.5, 0.5, 3), 0b100), ((2, 1, 1), 0b001), ((3, 3, 1), 0b011)])
def test_the_coarse_axes_are_those_over_1_2_times_the_finest_spacing(spacing, axes):
    assert smooth_axes(spacing, True) == axes
    assert smooth_axes(spacing, False) == 0


def bspline_reference(data: np.ndarray, points_tex: np.ndarray, axes: int) -> np.ndarray:
    """The value at each point (x, y, z texture coordinates) of `data` (z, y, x): a cubic B-spline
    of four taps along the axes in `axes` (bit 0 x), linear along the others, edges clamped."""
    out = np.zeros(len(points_tex))
    for k, p in enumerate(points_tex):
        taps = []
        for axis in range(3):
            n = data.shape[2 - axis]
            x = p[axis] * n - 0.5
            i = int(np.floor(x))
            if axes >> axis & 1:
                idx = np.arange(i - 1, i + 3)
                d = np.abs(x - idx)
                w = np.where(d < 1, 2 / 3 - d * d + d ** 3 / 2, np.where(d < 2, (2 - d) ** 3 / 6, 0.0))
            else:
                idx = np.array([i, i + 1])
                w = np.array([1 - (x - i), x - i])
            taps.append((np.clip(idx, 0, n - 1), w))
        (ix, wx), (iy, wy), (iz, wz) = taps
        block = data[np.ix_(iz, iy, ix)]
        out[k] = np.einsum("zyx,z,y,x->", block, wz, wy, wx)
    return out


@pytest.mark.parametrize("axes", [0, 0b100, 0b111])
def test_the_filtered_fetch_is_the_cubic_b_spline_along_the_smoothed_axes(renderer, axes):
    rng = np.random.default_rng(3)
    data = rng.random((7, 5, 6)).astype(np.float32)  # (z, y, x)
    points = rng.uniform(-0.05, 1.05, (200, 3))
    # and the voxel centres along z, where the B-spline reads (v[i-1] + 4 v[i] + v[i+1]) / 6
    points[:7] = [(0.5 / 6, 2.5 / 5, (k + 0.5) / 7) for k in range(7)]
    ctx = renderer.ctx
    tex = ctx.texture3d(data.shape[::-1], 1, data.tobytes(), dtype="f4")
    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
    tex.repeat_x = tex.repeat_y = tex.repeat_z = False
    prog = renderer.programs.compute("filter_probe.comp", {"SMOOTH_AXES": axes})
    src = ctx.buffer(np.hstack([points, np.zeros((len(points), 1))]).astype(np.float32).tobytes())
    dst = ctx.buffer(reserve=4 * len(points))
    tex.use(0)
    prog["u_volume"].value = 0
    src.bind_to_storage_buffer(0)
    dst.bind_to_storage_buffer(1)
    prog.run(len(points))
    ctx.finish()
    got = np.frombuffer(dst.read(), np.float32)
    for obj in (src, dst, tex):
        obj.release()
    want = bspline_reference(data, points, axes)
    # llvmpipe: within 2e-7; a GPU's linear filter weighs with 8-bit fractions (about 2e-3 here)
    np.testing.assert_allclose(got, want, atol=4e-3)


def sphere_frame(renderer, key, volume, smooth: bool) -> np.ndarray:
    """The diffuse picture of the sphere's upper half (camera and light 45 degrees above it: the
    slices cross its surface at a slant there)."""
    query = dict(mode="diffuse", preset="CT-Bones", width=SIZE, height=SIZE, azimuth=0.0, elevation=45.0,
                 light_azimuth=0.0, light_elevation=45.0, background="#00000000", fit="volume", zoom=1.8,
                 seed=1, smooth_slices=smooth)
    req = to_request(RenderParams(**query), volume, frame_budget_ms=None, max_image_size=4096)
    return renderer.render(key, dataclasses.replace(req, converge=True)).rgba


@pytest.fixture(scope="module")
def single_pass(renderer):
    """A renderer on the suite's context whose converged frame is one pass (no averaging of
    jittered passes, which would soften terraces too)."""
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=renderer.ctx, memory_budget_bytes=1 << 30, averaged_frames=1)
    yield r
    r.close()


def test_smooth_slices_remove_the_terraces_on_a_sphere_of_2_mm_slices(single_pass):
    # a 1.5 mm partial-volume edge: sharper than the slices, as a skull's is
    thick = phantoms.sphere(radius_mm=30.0, field_mm=80.0, spacing=(1, 1, 2), edge_mm=1.5)
    single_pass.add_volume("thick", thick)
    try:
        energy = {}
        for smooth in (False, True):
            image = sphere_frame(single_pass, "thick", thick, smooth)
            mask = lit_face(image)
            assert mask.sum() > 3000
            energy[smooth] = float(high_pass(luminance(image))[mask].mean())
    finally:
        single_pass.remove_volume("thick")
    # measured: linear 2.05 grey levels, B-spline 1.40 (the value alone 1.54: the gradient read as
    # the value is counts); the same sphere at 1 mm isotropic, linear: 1.77
    assert energy[False] > 1.8, energy
    assert energy[True] < 1.6, energy


def test_smooth_slices_leave_an_isotropic_volume_as_it_was(single_pass):
    iso = phantoms.sphere(radius_mm=30.0, field_mm=80.0, edge_mm=1.5)
    single_pass.add_volume("iso", iso)
    try:
        frames = [sphere_frame(single_pass, "iso", iso, smooth) for smooth in (False, True)]
    finally:
        single_pass.remove_volume("iso")
    np.testing.assert_array_equal(frames[0], frames[1])
