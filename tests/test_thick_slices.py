"""Thick slices (issue 18, item 4): `slice_filter` reads the value and the shading gradient with a
cubic filter along the coarse axes (shaders/include/volume.glsl texture_filtered), where the
linear filter has a kink at each slice and draws terraces on a surface at a slant to the slices.

The fetch is checked against numpy's four-tap kernels (the GLSL builds them from two or three
linear fetches an axis), and the terraces on a sphere of 1x1x2 mm voxels by the high-pass
energy of its diffuse picture, as tests/test_artifacts.py measures grain and rings."""

from __future__ import annotations

import dataclasses

import moderngl
import numpy as np
import pytest

from voxlight import phantoms
from voxlight.gpu.raycast import slice_defines
from voxlight.phantoms import high_pass, lit_face, luminance
from voxlight.request import SLICE_FILTERS
from voxlight.service.schemas import RenderParams, to_request

SIZE = 128


@pytest.mark.parametrize("spacing, axes", [((1, 1, 2), 0b100), ((1, 1, 1), 0), ((1, 1, 1.1), 0),
                                           ((0.5, 0.5, 3), 0b100), ((2, 1, 1), 0b001), ((3, 3, 1), 0b011)])
def test_the_coarse_axes_are_those_over_1_2_times_the_finest_spacing(spacing, axes):
    assert slice_defines(spacing, "bspline") == ({"SLICE_FILTER": 2, "SLICE_AXES": axes} if axes else {})
    assert slice_defines(spacing, "cubic") == ({"SLICE_FILTER": 1, "SLICE_AXES": axes} if axes else {})
    assert slice_defines(spacing, "linear") == {}


def cubic_kernel(name: str, d: np.ndarray) -> np.ndarray:
    """The weight of a tap at distance d (voxels): Catmull-Rom ("cubic") or the cubic B-spline."""
    if name == "cubic":
        return np.where(d < 1, 1.5 * d ** 3 - 2.5 * d * d + 1,
                        np.where(d < 2, -0.5 * d ** 3 + 2.5 * d * d - 4 * d + 2, 0.0))
    return np.where(d < 1, 2 / 3 - d * d + d ** 3 / 2, np.where(d < 2, (2 - d) ** 3 / 6, 0.0))


def filtered_reference(data: np.ndarray, points_tex: np.ndarray, kernel: str, axes: int) -> np.ndarray:
    """The value at each point (x, y, z texture coordinates) of `data` (z, y, x): four taps of
    `kernel` along the axes in `axes` (bit 0 x), linear along the others, edges clamped."""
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
                w = cubic_kernel(kernel, d)
            else:
                idx = np.array([i, i + 1])
                w = np.array([1 - (x - i), x - i])
            taps.append((np.clip(idx, 0, n - 1), w))
        (ix, wx), (iy, wy), (iz, wz) = taps
        block = data[np.ix_(iz, iy, ix)]
        out[k] = np.einsum("zyx,z,y,x->", block, wz, wy, wx)
    return out


@pytest.mark.parametrize("kernel, axes", [("bspline", 0b100), ("bspline", 0b111), ("cubic", 0b100),
                                         ("cubic", 0b011)])
def test_the_filtered_fetch_is_the_cubic_kernel_along_the_thick_axes(renderer, kernel, axes):
    rng = np.random.default_rng(3)
    data = rng.random((7, 5, 6)).astype(np.float32)  # (z, y, x)
    points = rng.uniform(-0.05, 1.05, (200, 3))
    # and voxel centres along z (the B-spline reads (v[i-1] + 4 v[i] + v[i+1]) / 6, Catmull-Rom v[i])
    points[:7] = [(0.5 / 6, 2.5 / 5, (k + 0.5) / 7) for k in range(7)]
    ctx = renderer.ctx
    tex = ctx.texture3d(data.shape[::-1], 1, data.tobytes(), dtype="f4")
    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
    tex.repeat_x = tex.repeat_y = tex.repeat_z = False
    prog = renderer.programs.compute("filter_probe.comp", {"SLICE_FILTER": SLICE_FILTERS.index(kernel),
                                                           "SLICE_AXES": axes})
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
    want = filtered_reference(data, points, kernel, axes)
    # llvmpipe: within 2e-7; a GPU's linear filter weighs with 8-bit fractions (about 2e-3 here)
    np.testing.assert_allclose(got, want, atol=4e-3)


def sphere_frame(renderer, key, volume, slice_filter: str) -> np.ndarray:
    """The diffuse picture of the sphere's upper half (camera and light 45 degrees above it: the
    slices cross its surface at a slant there), CT-Bones."""
    query = dict(mode="diffuse", preset="CT-Bones", width=SIZE, height=SIZE, azimuth=0.0, elevation=45.0,
                 light_azimuth=0.0, light_elevation=45.0, background="#00000000", fit="volume", zoom=1.8,
                 seed=1, slice_filter=slice_filter)
    req = to_request(RenderParams(**query), volume, max_image_size=4096)
    return renderer.render(key, dataclasses.replace(req, converge=True)).rgba


@pytest.fixture(scope="module")
def single_pass(renderer):
    """A renderer on the suite's context whose converged frame is one pass (no averaging of
    jittered passes, which would soften terraces too)."""
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=renderer.ctx, memory_budget_bytes=1 << 30, averaged_frames=1)
    yield r
    r.close()


def lit_face_energy(renderer, key, volume, slice_filter: str, mask=None) -> tuple[float, np.ndarray]:
    """High-pass energy (grey levels) of the sphere's lit face, and the face's mask."""
    renderer.add_volume(key, volume)
    try:
        image = sphere_frame(renderer, key, volume, slice_filter)
    finally:
        renderer.remove_volume(key)
    mask = lit_face(image) if mask is None else mask
    assert mask.sum() > 3000
    return float(high_pass(luminance(image))[mask].mean()), mask


# a 2 mm partial-volume edge: about the slices' own profile
SPHERE = dict(radius_mm=30.0, field_mm=80.0, edge_mm=2.0)


def test_a_cubic_slice_filter_removes_the_terraces_on_a_sphere_of_2_mm_slices(single_pass):
    isotropic, mask = lit_face_energy(single_pass, "iso", phantoms.sphere(**SPHERE), "linear")
    thick = phantoms.sphere(spacing=(1, 1, 2), **SPHERE)
    excess = {f: lit_face_energy(single_pass, "thick", thick, f, mask)[0] - isotropic for f in SLICE_FILTERS}
    # measured (grey levels over the 1 mm isotropic sphere's): linear +0.19, cubic +0.05,
    # bspline -0.14 with the Sobel gradients of 264e546 (+0.37, +0.10, -0.25 with the RGBA8
    # unit normals before: the smoothed gradient softens the terraces too).  The gradient filtered
    # as the value counts: with a 1.5 mm edge the B-spline gave 1.40, and 1.54 with the value
    # alone filtered (linear 2.05)
    assert excess["linear"] > 0.12, excess
    assert excess["cubic"] < 0.5 * excess["linear"], excess
    assert excess["bspline"] < 0.0, excess


def test_a_slice_filter_leaves_an_isotropic_volume_as_it_was(single_pass):
    iso = phantoms.sphere(**SPHERE)
    single_pass.add_volume("iso", iso)
    try:
        frames = [sphere_frame(single_pass, "iso", iso, f) for f in SLICE_FILTERS]
    finally:
        single_pass.remove_volume("iso")
    np.testing.assert_array_equal(frames[0], frames[1])
    np.testing.assert_array_equal(frames[0], frames[2])
