"""Illumination passes (LAO, shadow volume by a slice sweep and by local piecewise
integration, first-order scattering), the block atlas and the illumination cache, each
against a numpy reference of the same integral (tests/illum_reference.py)."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import moderngl
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import illum_reference as ref  # noqa: E402
from illum_reference import Field, grid_points, tf_sigma  # noqa: E402

from voxlight.gpu.illumination import passes  # noqa: E402
from voxlight.gpu.illumination.cache import IlluminationCache  # noqa: E402
from voxlight.gpu.illumination.terms import StateEvicted  # noqa: E402
from voxlight.cache_keys import default_segment_mm, shadow_grid_dims  # noqa: E402
from voxlight.gpu.illumination.layout import atlas_layout, dense_layout  # noqa: E402
from voxlight.gpu.illumination.sphere import direction_set, fibonacci_set  # noqa: E402
from voxlight.gpu.volume_gpu import VolumeGPU  # noqa: E402
from voxlight.request import IlluminationParams, RefinementState  # noqa: E402
from voxlight.volume import Volume  # noqa: E402

# value -> (rgb, sigma/mm): air 0, tissue ramps to 0.3/mm at 100, "metal" above 150 red and dense
TF = tf_sigma([(0, 1, 1, 1, 0.0), (30, 1, 1, 1, 0.0), (100, 0.9, 0.8, 0.7, 0.3), (150, 1, 0.2, 0.1, 0.6),
                (200, 1, 0.2, 0.1, 0.6)])
TF2 = tf_sigma([(0, 1, 1, 1, 0.0), (60, 1, 1, 1, 0.0), (100, 1, 1, 1, 0.5), (200, 1, 1, 1, 0.5)])


@pytest.fixture(scope="module")
def gl(renderer):
    """The session's one GL context (tests/conftest.py): a second context created
    and released on this thread would leave the session's renderer without a
    current context."""
    yield renderer.ctx, renderer.programs


@pytest.fixture
def env(gl):
    """(ctx, programs, make_volume); everything made is released and GL errors fail the test."""
    ctx, programs = gl
    made = []

    def make(data, spacing=(1.0, 1.0, 1.0), block=8):
        vg = VolumeGPU(ctx, Volume(np.ascontiguousarray(data, np.float32), tuple(spacing)), block=block)
        made.append(vg)
        return vg

    ctx.error  # reset
    yield ctx, programs, make
    for obj in made:
        obj.release()
    ctx.gc()
    assert ctx.error == "GL_NO_ERROR"


def blob_volume(n=24, seed=1):
    rng = np.random.default_rng(seed)
    z, y, x = np.mgrid[:n, :n, :n]
    data = np.zeros((n, n, n), np.float32)
    data[((x - 0.4 * n) ** 2 + (y - 0.5 * n) ** 2 + (z - 0.55 * n) ** 2) < (0.25 * n) ** 2] = 100
    data[((x - 0.6 * n) ** 2 + (y - 0.45 * n) ** 2 + (z - 0.4 * n) ** 2) < (0.08 * n) ** 2] = 180
    data[2:-2, 2:-2, 2:-2] += rng.random((n - 4,) * 3).astype(np.float32) * 40
    return data


def dense_lao(ctx, programs, vg, tf, directions, radius, count=None, emission=False, **kw):
    lay = dense_layout(ctx, vg.shape)
    comps, dtype, _ = passes.lao_format(emission)
    tex = lay.texture(ctx, comps, dtype)
    buf = passes.direction_table(direction_set(directions))
    passes.lao(programs, vg, tf, lay, tex, buf, 0, count or directions, radius, float(np.min(vg.spacing)),
               emission=emission, **kw)
    out = passes.read_field(tex)
    for o in (tex, lay):
        o.release()
    return out


def dense_shadow(ctx, programs, vg, tf, light, dims, seg_mm=None, brute=False, step=None, sweep=False):
    step = step or float(np.min(vg.spacing))
    grid = dense_layout(ctx, dims)
    shadow = grid.texture(ctx, 1, "f2")
    seg = grid.texture(ctx, 1, "f4")
    seg_mm = seg_mm or default_segment_mm(vg.extent_mm, step)
    if brute:
        passes.shadow_brute(programs, vg, tf, grid, shadow, light, step)
        segs = None
    elif sweep:
        passes.shadow_sweep(programs, vg, tf, grid, shadow, light, step)
        segs = None
    else:
        passes.shadow_segments(programs, vg, tf, grid, seg, light, seg_mm, step)
        passes.shadow_composite(programs, vg, grid, seg, shadow, light, seg_mm)
        segs = passes.read_field(seg)
    out = passes.read_field(shadow)
    for o in (shadow, seg, grid):
        o.release()
    return out, segs


def unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


# ---------------------------------------------------------------- directions
def test_fibonacci_set_is_deterministic_and_progressive():
    d = fibonacci_set(32)
    assert np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.array_equal(d, fibonacci_set(32))
    # every power-of-two prefix is balanced: its mean is small
    for n in (4, 8, 16, 32):
        assert np.linalg.norm(d[:n].mean(axis=0)) < 0.3
    assert len({tuple(np.round(v, 6)) for v in fibonacci_set(128)}) == 128


def test_directions_are_balanced_tetrahedra_that_spread():
    d = direction_set(32)
    assert np.array_equal(d, direction_set(32)) and np.allclose(np.linalg.norm(d, axis=1), 1)
    assert np.array_equal(direction_set(128)[:32], d)  # nested: more directions extend the set
    for k in range(4, 33, 4):  # every step of 4: zero mean, isotropic second moment
        g = d[k - 4:k]
        assert np.linalg.norm(g.mean(axis=0)) < 1e-9
        assert np.allclose(g.T @ g / 4, np.eye(3) / 3)
    # spread: no two of the 32 closer than 20 degrees (the spherical Fibonacci set: 12)
    c = d @ d.T
    np.fill_diagonal(c, -1)
    assert np.degrees(np.arccos(c.max())) > 20
    # a half-space's LAO-like integral (a cosine lobe, exactly 1/4) falls with every step
    rng = np.random.default_rng(1)
    normals = rng.standard_normal((500, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    errs = [np.abs(np.maximum(normals @ d[:k].T, 0).mean(axis=1) - 0.25).mean() for k in range(4, 33, 4)]
    assert all(b < a + 1e-3 for a, b in zip(errs, errs[1:])) and errs[-1] < 0.01
    assert len(direction_set(6)) == 6
    assert len({tuple(np.round(v, 6)) for v in direction_set(128)}) == 128
    light = unit([0.3, -0.4, 0.8])
    turned = direction_set(16, pole=light)  # scattering: the first direction on the light
    assert np.allclose(turned[0], light) and np.allclose(turned @ turned.T, direction_set(16) @ direction_set(16).T)


# ---------------------------------------------------------------- LAO
@pytest.mark.parametrize("variant", ["boundary", "uniform", "emission", "offset"])
def test_lao_matches_numpy(env, variant):
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 0.8, 1.5))
    radius, k = 6.0, 16
    offset = 0.8 if variant == "offset" else 0.0
    kw = dict(uniform_contribution=variant == "uniform", offset_mm=offset)
    if variant == "emission":
        kw.update(emission=True, emission_strength=2.0, emission_threshold=0.75)
    gpu = dense_lao(ctx, programs, vg, TF, k, radius, **kw)
    field = Field(vg, TF)
    want = ref.lao(field, grid_points(vg.shape), k, radius, uniform_contribution=kw["uniform_contribution"],
                   emission=variant == "emission", strength=2.0, threshold=0.75, offset=offset)
    if variant == "emission":
        assert gpu.shape[-1] == 4
        got = gpu[..., :3]
        assert not np.allclose(got[..., 0], got[..., 2], atol=1e-2)  # red metal glows red
    else:
        got = gpu[..., None]
    assert np.abs(got - want).max() < 3e-3
    assert want.min() < 0.5  # the blob occludes


def test_direction_batches_beyond_one_dispatch(env):
    # More directions than the shader's uniform array (passes.DIR_BATCH) in one call: the
    # pass splits them into several dispatches of the same running average.
    ctx, programs, make = env
    vg = make(blob_volume(16))
    k = 2 * passes.DIR_BATCH + 9
    got = dense_lao(ctx, programs, vg, TF, k, 4.0)
    want = ref.lao(Field(vg, TF), grid_points(vg.shape), k, 4.0)
    assert np.abs(got[..., None] - want).max() < 3e-3
    # scattering: one call of k weighted directions = k calls of one
    field = Field(vg, TF)
    light = unit([0.2, 0.4, 0.9])
    grid = dense_layout(ctx, (8, 8, 8))
    shadow = grid.texture(ctx, 1, "f2")
    passes.shadow_brute(programs, vg, TF, grid, shadow, light, field.step)
    dirs = fibonacci_set(k, pole=light)
    table = passes.direction_table(dirs, ref.henyey_greenstein(dirs @ light, 0.5))
    cum = np.concatenate([[0], np.cumsum(table[:, 3].astype(np.float64))])
    lay = dense_layout(ctx, vg.shape)
    one, steps = lay.texture(ctx, 1, "f2"), lay.texture(ctx, 1, "f2")
    passes.scatter(programs, vg, TF, lay, one, shadow, table, 0, k, 0.0, cum[k], 4.0, field.step)
    for j in range(0, k, 40):
        n = min(40, k - j)
        passes.scatter(programs, vg, TF, lay, steps, shadow, table, j, n, cum[j], cum[j + n], 4.0, field.step)
    a, b = passes.read_field(one), passes.read_field(steps)
    for o in (grid, shadow, lay, one, steps):
        o.release()
    assert np.abs(a - b).max() < 2e-3 and a.min() < 0.9


def test_lao_is_one_in_empty_space(env):
    ctx, programs, make = env
    vg = make(np.zeros((16, 16, 16), np.float32))
    got = dense_lao(ctx, programs, vg, TF, 8, 4.0)
    assert np.all(got == 1.0)


@pytest.mark.parametrize("uniform_contribution", [False, True])
def test_lao_uniform_medium_centre_is_analytic(env, uniform_contribution):
    ctx, programs, make = env
    sigma, radius = 0.3, 6.0
    tf = tf_sigma([(0, 1, 1, 1, sigma), (1000, 1, 1, 1, sigma)])
    vg = make(np.full((32, 32, 32), 100, np.float32), spacing=(0.5, 0.5, 0.5))
    got = dense_lao(ctx, programs, vg, tf, 32, radius, uniform_contribution=uniform_contribution)
    centre = got[15:17, 15:17, 15:17]
    if uniform_contribution:  # (1/n) sum_k exp(-sigma (k+1) dt)
        n = ref.samples(radius, 0.5)
        dt = radius / n
        want = np.mean(np.exp(-sigma * dt * np.arange(1, n + 1)))
    else:
        want = math.exp(-sigma * radius)
    assert np.allclose(centre, want, rtol=2e-3)
    # near the boundary more light gets in
    assert got[0, 0, 0] > want + 0.05


# ---------------------------------------------------------------- shadow volume
LIGHTS = [unit([0.3, -0.5, 0.8]), unit([-1.0, 0.2, -0.1]), np.array([0.0, 0.0, 1.0])]


@pytest.mark.parametrize("light", LIGHTS, ids=["oblique", "side", "axis"])
def test_shadow_passes_match_numpy(env, light):
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 1.0, 1.5))
    field = Field(vg, TF)
    dims = (16, 16, 20)
    seg_mm = 5.0
    got, segs = dense_shadow(ctx, programs, vg, TF, light, dims, seg_mm)
    p = grid_points(dims)
    want_segs = ref.segments(field, p, light, seg_mm, field.step)
    assert np.abs(segs - want_segs).max() < 1e-3 * max(1.0, want_segs.max())
    # pass 2 given the GPU's segment grid: only trilinear interpolation differs
    want = ref.shadow_composite(field, p, segs, light, seg_mm)
    assert np.abs(got - want).max() < 3e-3
    brute, _ = dense_shadow(ctx, programs, vg, TF, light, dims, brute=True)
    want_brute = ref.shadow_brute(field, p, light, field.step)
    assert np.abs(brute - want_brute).max() < 3e-3
    assert want_brute.min() < 0.2  # there is a shadow
    # piecewise approximates brute force: the segment grid is coarser than the volume, so
    # penumbrae of the sharp-edged blob blur (large local error), the rest is close
    assert np.abs(got - brute).mean() < 0.015


@pytest.mark.parametrize("light", LIGHTS + [unit([0.1, 0.9, 0.3])], ids=["oblique", "side", "axis", "y"])
def test_shadow_sweep_matches_numpy(env, light):
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 1.0, 1.5))
    field = Field(vg, TF)
    for dims in ((16, 16, 20), tuple(vg.shape)):
        got, _ = dense_shadow(ctx, programs, vg, TF, light, dims, sweep=True)
        want = ref.shadow_sweep(field, dims, light, field.step)
        assert np.abs(got - want).max() < 3e-3, dims
    # at the volume's resolution the sweep is close to brute force: the bilinear resampling
    # from slice to slice blurs the blob's penumbrae, more the farther they are from the blob
    brute, _ = dense_shadow(ctx, programs, vg, TF, light, dims, brute=True)
    assert brute.min() < 0.2
    assert np.abs(got - brute).mean() < 0.02


def uniform_medium(make, sigma=0.05):
    """A box of constant extinction `sigma` (1/mm) at anisotropic spacing: (sigma, tf, volume, field)."""
    tf = tf_sigma([(0, 1, 1, 1, sigma), (1000, 1, 1, 1, sigma)])
    vg = make(np.full((20, 24, 16), 100, np.float32), spacing=(1.0, 1.2, 2.0))
    return sigma, tf, vg, Field(vg, tf)


def test_shadow_sweep_of_a_uniform_medium(env):
    ctx, programs, make = env
    sigma, tf, vg, field = uniform_medium(make)
    for light in (unit([0.4, -0.3, 0.85]), unit([-0.9, 0.2, 0.1])):
        for dims in ((12, 12, 12), (16, 24, 20)):
            got, _ = dense_shadow(ctx, programs, vg, tf, light, dims, sweep=True)
            want = np.exp(-sigma * ref.exit_distance(field, grid_points(dims), light))
            err = np.abs(got - want)
            # The half cell between a side face the light leaves through and the first cell
            # centres is interpolated from the face (1) to the edge cells: right for a steep exit,
            # too bright for a grazing one (the second light leaves the top face at 6 degrees).
            assert want.min() < 0.5 and err.max() < 0.25 and err.mean() < 0.015, (light, dims)


def test_uniform_medium_transmittance_is_exp_sigma_d(env):
    ctx, programs, make = env
    sigma, tf, vg, field = uniform_medium(make)
    light = unit([0.4, -0.3, 0.85])
    dims = (12, 12, 12)
    d = ref.exit_distance(field, grid_points(dims), light)
    want = np.exp(-sigma * d)
    brute, _ = dense_shadow(ctx, programs, vg, tf, light, dims, brute=True)
    assert np.abs(brute - want).max() < 2e-3  # equal steps over d: exact for a uniform medium
    assert want.min() < 0.4
    # piecewise: exact where the segments are whole; the clipped last segment is interpolated
    # from grid points with other exit distances, so cells near the exit faces are approximate
    for dims, seg in (((12, 12, 12), 20.0), ((20, 24, 16), 20.0), ((20, 24, 16), 7.0)):
        d = ref.exit_distance(field, grid_points(dims), light)
        piece, _ = dense_shadow(ctx, programs, vg, tf, light, dims, seg_mm=seg)
        err = np.abs(piece - np.exp(-sigma * d))
        assert err.max() < 0.05 and err.mean() < 0.006, (dims, seg)


def plate_volume():
    """An opaque square plate (sigma 5/mm) at z = 20..22, x, y = 8..23 in a 32^3 air volume."""
    data = np.zeros((32, 32, 32), np.float32)
    data[20:23, 8:24, 8:24] = 200
    return data


def in_plate_shadow(p_vox, light, lo=8.0, hi=24.0, m=1.5):
    """Geometry: does the ray from voxel-centre coordinate p (x, y, z) towards the light cross the plate
    (x, y in [lo, hi], z in [20, 23], 1 voxel = 1 mm)?  +1: surely shadowed (the ray's hit of the
    plate's mid plane is m voxels inside the square), -1: surely lit (at every height within the plate,
    the ray is m voxels outside the square), 0: near an edge."""
    below = p_vox[..., 2] < 18.5

    def hit(z):
        s = (z - p_vox[..., 2]) / light[2]
        return p_vox[..., :2] + s[..., None] * light[:2]

    inside = np.all((hit(21.5) > lo + m) & (hit(21.5) < hi - m), axis=-1)
    outside = np.ones(p_vox.shape[:-1], bool)
    for z in np.linspace(19.75, 23.25, 15):
        h = hit(z)
        outside &= np.any((h < lo - m) | (h > hi + m), axis=-1)
    return np.where(below & inside, 1, np.where(below & outside, -1, 0))


@pytest.mark.parametrize("light", [np.array([0.0, 0.0, 1.0]), unit([0.5, 0.2, 1.0]), unit([-0.7, 0.4, 0.6])],
                         ids=["above", "oblique", "oblique2"])
def test_opaque_plate_casts_geometric_shadow(env, light):
    ctx, programs, make = env
    tf = tf_sigma([(0, 1, 1, 1, 0.0), (50, 1, 1, 1, 0.0), (200, 1, 1, 1, 5.0)])
    vg = make(plate_volume())
    dims = (32, 32, 32)
    piece, _ = dense_shadow(ctx, programs, vg, tf, light, dims)
    brute, _ = dense_shadow(ctx, programs, vg, tf, light, dims, brute=True)
    swept, _ = dense_shadow(ctx, programs, vg, tf, light, dims, sweep=True)
    cls = in_plate_shadow(grid_points(dims) * 32, light)
    assert (cls == 1).sum() > 200 and (cls == -1).sum() > 200
    for t in (piece, brute):
        assert t[cls == 1].max() < 0.02
        assert t[cls == -1].min() > 0.98
    # The sweep's slice-to-slice resampling widens the penumbra with the distance below the
    # plate (about 2 voxels at 18 slices for an oblique light): the same holds 3.5 voxels from
    # the geometric edge.
    cls = in_plate_shadow(grid_points(dims) * 32, light, m=3.5)
    assert (cls == 1).sum() > 200 and (cls == -1).sum() > 200
    assert swept[cls == 1].max() < 0.03
    assert swept[cls == -1].min() > 0.95


def test_shadow_moves_with_the_light(env):
    ctx, programs, make = env
    tf = tf_sigma([(0, 1, 1, 1, 0.0), (50, 1, 1, 1, 0.0), (200, 1, 1, 1, 5.0)])
    data = np.zeros((32, 32, 32), np.float32)
    data[20:23, 8:24, 12:20] = 200  # plate x = 12..20
    vg = make(data)
    xs = np.arange(32) + 0.5
    for tilt in (0.25, -0.25, 0.5):
        t, _ = dense_shadow(ctx, programs, vg, tf, unit([tilt, 0.0, 1.0]), (32, 32, 32))
        row = 1 - t[5, 16]  # z = 5.5: 16 mm below the plate's mid plane
        centre = (xs * row).sum() / row.sum()
        assert centre == pytest.approx(16 - 16 * tilt, abs=0.3)  # shifted by 16 mm * tan(tilt angle)


def test_shadow_grid_dims():
    assert shadow_grid_dims((256, 256, 113), (256, 256, 226), 64) == (64, 64, 56)
    assert shadow_grid_dims((256, 256, 113), (256, 256, 226), 0.5) == (128, 128, 56)


def test_piecewise_error_and_speedup_against_brute_force(env, capsys):
    ctx, programs, make = env
    vg = make(blob_volume(48), spacing=(1.0, 1.0, 1.0))
    light = unit([0.3, -0.4, 0.85])
    dims = (48, 48, 48)

    def timed(**kw):
        dense_shadow(ctx, programs, vg, TF, light, dims, **kw)  # warm-up (compile)
        t0 = time.perf_counter()
        out, _ = dense_shadow(ctx, programs, vg, TF, light, dims, **kw)
        ctx.finish()
        return out, time.perf_counter() - t0

    brute, t_brute = timed(brute=True)
    rows = []
    for seg in (2.0, 4.0, 8.0, 16.0):
        piece, t = timed(seg_mm=seg)
        rows.append((seg, float(np.abs(piece - brute).max()), float(np.abs(piece - brute).mean()), t_brute / t))
    with capsys.disabled():
        print("\n  l mm   max|err|  mean|err|  speed-up (48^3, shadow 48^3)")
        for r in rows:
            print(f"  {r[0]:5.1f}  {r[1]:.4f}    {r[2]:.5f}    {r[3]:.2f}x")
    assert all(r[2] < 0.01 for r in rows)


# ---------------------------------------------------------------- scattering
@pytest.mark.parametrize("g", [0.0, 0.6])
def test_scatter_matches_numpy(env, g):
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 1.0, 1.5))
    field = Field(vg, TF)
    light = unit([0.3, -0.5, 0.8])
    shadow_dims = (16, 16, 20)
    grid = dense_layout(ctx, shadow_dims)
    shadow = grid.texture(ctx, 1, "f2")
    passes.shadow_brute(programs, vg, TF, grid, shadow, light, field.step)
    sh = passes.read_field(shadow)
    m, radius = 8, 5.0
    dirs = fibonacci_set(m, pole=light)
    w = ref.henyey_greenstein(dirs @ light, g)
    lay = dense_layout(ctx, vg.shape)
    out = lay.texture(ctx, 1, "f2")
    buf = passes.direction_table(dirs, w)
    cum = np.concatenate([[0], np.cumsum(w)])
    for j in range(m):  # one direction per step, running average
        passes.scatter(programs, vg, TF, lay, out, shadow, buf, j, 1, cum[j], cum[j + 1], radius, field.step)
    got = passes.read_field(out)
    want = ref.scatter(field, grid_points(vg.shape), sh, light, m, g, radius)
    for o in (grid, shadow, lay, out):
        o.release()
    assert np.abs(got - want).max() < 3e-3
    assert want.min() < 0.5 < want.max()


def test_the_surface_resampling_of_a_swept_shadow_is_spread_over_steps(env):
    """With a time budget, after the sweep the full grid is resampled at the surface points a
    budget's worth of cells a step (the quick grid standing in): the result is the one-go one."""
    ctx, programs, make = env
    vg = make(blob_volume(32).repeat(4, axis=1).repeat(4, axis=2).repeat(2, axis=0))
    light = unit([0.3, -0.5, 0.8])
    params = IlluminationParams(shadow_size=1.0)
    stepped = IlluminationCache(ctx, programs, 1 << 30)
    st = stepped.state(vg, TF, params, light, frozenset({"shadow"}))
    steps = 0
    while not st.converged:
        st.refine(budget_ms=1.0)
        steps += 1
        assert steps < 400
    assert stepped.config.surface_offset_voxels > 0 and st._shadow.build_ms.get("shadow_surface", 0) > 0
    whole = IlluminationCache(ctx, programs, 1 << 30)
    one = whole.state(vg, TF, params, light, frozenset({"shadow"}))
    one.refine()
    assert one.converged
    assert np.array_equal(passes.read_field(st.shadow_texture), passes.read_field(one.shadow_texture))
    stepped.clear()
    whole.clear()


def test_shadow_refines_from_a_quick_grid_to_the_full_one(env):
    """With a time budget the first step sweeps a coarse grid (frames right after a light change
    stay quick) and later steps sweep the full grid a few slices at a time; the result is the
    one-go sweep.  Without a budget the full grid is swept in one step."""
    from voxlight.cache_keys import capped_shadow_dims
    from voxlight.gpu.illumination.terms import QUICK_SHADOW_EDGE

    ctx, programs, make = env
    vg = make(blob_volume(32).repeat(4, axis=1).repeat(4, axis=2).repeat(2, axis=0))
    assert tuple(vg.shape) == (128, 128, 64)
    cache = IlluminationCache(ctx, programs, 1 << 30, surface_offset_voxels=0.0)  # the sweep alone
    light = unit([0.3, -0.5, 0.8])
    full = capped_shadow_dims(vg.shape, vg.extent_mm, 1.0, cache.config.shadow_max_cells)
    assert full == (128, 128, 64)
    quick = cache.quick_shadow_dims(vg, full)
    assert quick is not None and max(quick) == QUICK_SHADOW_EDGE
    st = cache.state(vg, TF, IlluminationParams(shadow_size=1.0), light, frozenset({"shadow"}))
    st.refine(budget_ms=1.0)
    assert not st.converged
    assert st.shadow_texture.size == quick
    steps = 1
    while not st.converged:
        st.refine(budget_ms=1.0)
        steps += 1
        assert steps < 200
    assert steps > 2 and st.shadow_texture.size == full
    got = passes.read_field(st.shadow_texture)
    want, _ = dense_shadow(ctx, programs, vg, TF, light, full, sweep=True)
    assert np.array_equal(got, want)
    other = cache.state(vg, TF, IlluminationParams(shadow_size=1.0), unit([-0.3, 0.5, 0.8]), frozenset({"shadow"}))
    other.refine()
    assert other.converged and other.shadow_texture.size == full
    cache.clear()


def test_a_frame_before_the_first_shadow_step_sees_the_light_unshadowed(renderer):
    """`steps=0` asks a frame for no refinement: a `global` or `scattering` frame of a state
    whose shadow has no step yet read no shadow texture (found by the cluster soak's warm-up:
    500 "cannot unpack non-iterable NoneType object"). It reads the full grid filled with 1,
    the light unshadowed, as the LAO is 1 before its first direction; the next step sweeps it."""
    from dataclasses import replace

    from voxlight.camera import Camera, Light
    from voxlight.demo import demo_volume
    from voxlight.request import RenderRequest
    from voxlight.transfer import preset

    key = "shadow-before-its-first-step"
    renderer.add_volume(key, demo_volume(24))
    try:
        for i, mode in enumerate(("global", "scattering")):
            req = RenderRequest(tf=preset("CT-Bone"), mode=mode, width=32, height=32, refine_steps=0,
                                light=Light(40.0 + 70 * i), camera=Camera(azimuth=30, elevation=10),
                                illumination=IlluminationParams(shadow_size=16, scatter_directions=2))
            frame = renderer.render(key, req)
            assert frame.refinement.step == 0 and np.isfinite(frame.rgba).all() and frame.rgba.any(), mode
            shadow = passes.read_field(renderer.illumination_state(key, req).shadow_texture)
            assert np.all(shadow == 1.0), f"{mode}: the shadow before its first step is not 1 everywhere"
            assert renderer.render(key, replace(req, refine_steps=1)).refinement.step > 0, mode
    finally:
        renderer.remove_volume(key)


def test_scatter_in_transparent_neighbourhood_equals_shadow(env):
    ctx, programs, make = env
    tf = tf_sigma([(0, 1, 1, 1, 0.0), (50, 1, 1, 1, 0.0), (200, 1, 1, 1, 5.0)])
    vg = make(plate_volume())
    cache = IlluminationCache(ctx, programs, 1 << 30)
    light = np.array([0.0, 0.0, 1.0])
    st = cache.state(vg, tf, IlluminationParams(shadow_size=32, scatter_directions=16, lao_radius_mm=3.0),
                     light, frozenset({"scatter"}))
    st.converge()
    probe = Probe(ctx, programs, st)
    pts = (np.array([[16, 16, 8], [16, 16, 12], [3, 3, 8], [28, 16, 26]], np.float64) + 0.5) / 32
    vals = probe(pts)
    probe.release()
    cache.clear()
    assert np.allclose(vals[:, 4], vals[:, 3], atol=0.02)  # scatter == shadow at x
    assert vals[0, 4] < 0.02 and vals[3, 4] > 0.98


# ---------------------------------------------------------------- atlas
class Probe:
    """Runs shaders/illum_probe.comp: illumination.glsl's lookups at points, via IlluminationState.bind."""

    def __init__(self, ctx, programs, state):
        self.ctx = ctx
        self.state = state
        self.prog = programs.compute("illum_probe.comp", state.defines())

    def __call__(self, pts):
        pts4 = np.zeros((len(pts), 4), np.float32)
        pts4[:, :3] = pts
        pbuf = self.ctx.buffer(pts4.tobytes())
        vbuf = self.ctx.buffer(reserve=len(pts) * 32)
        pbuf.bind_to_storage_buffer(2)
        vbuf.bind_to_storage_buffer(3)
        nxt = self.state.bind(self.prog, 0)
        assert nxt > 0
        self.prog["u_count"].value = len(pts)
        self.prog.run(-(-len(pts) // 64))
        self.ctx.memory_barrier()
        out = np.frombuffer(vbuf.read(), np.float32).reshape(len(pts), 8).copy()
        pbuf.release()
        vbuf.release()
        return out  # lao rgb, shadow, scatter, 0, 0, 0

    def release(self):
        pass


def test_exact_shadow_of_the_reference_renderer_matches_numpy(env):
    """Renderer(exact_shadows=True) (bench/quality.py's reference) marches the direct light from
    each point to the box with the TF post-classified per sample: numpy does the same."""
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 1.0, 1.5))
    field = Field(vg, TF)
    light = unit([0.3, -0.5, 0.8])
    cache = IlluminationCache(ctx, programs, 1 << 30)
    st = cache.state(vg, TF, IlluminationParams(shadow_size=16), light, frozenset({"shadow"}))
    st.converge()
    prog = programs.compute("illum_probe.comp", {**st.defines(), "SHADOW_EXACT": 1})
    rng = np.random.default_rng(3)
    pts = rng.uniform(0.05, 0.95, (300, 3))
    pts4 = np.zeros((len(pts), 4), np.float32)
    pts4[:, :3] = pts
    pbuf, vbuf = ctx.buffer(pts4.tobytes()), ctx.buffer(reserve=len(pts) * 32)
    pbuf.bind_to_storage_buffer(2)
    vbuf.bind_to_storage_buffer(3)
    unit_ = st.bind(prog, 2)
    vg.texture.use(0)
    vg.tf_textures(TF).lookup.use(1)
    for name, value in (("u_volume", 0), ("u_tf", 1), ("u_count", len(pts)), ("u_shadow_step_mm", 0.5),
                        ("u_shadow_light_mm", tuple(light)), ("u_extent_mm", tuple(vg.extent_mm))):
        passes.set_uniform(prog, name, value)
    assert unit_ > 2
    prog.run(-(-len(pts) // 64))
    ctx.memory_barrier()
    got = np.frombuffer(vbuf.read(), np.float32).reshape(len(pts), 8)[:, 3]
    pbuf.release()
    vbuf.release()
    cache.clear()
    length = ref.exit_distance(field, pts, light)
    n = np.ceil(length / 0.5 - 1e-9).astype(np.int64)
    dt = length / np.maximum(n, 1)
    tau = np.zeros(len(pts))
    for k in range(int(n.max())):
        q = pts + ((k + 0.5) * dt)[:, None] * light / field.extent
        tau += np.where(k < n, field.tf(field.value(q))[..., 3], 0.0) * dt
    want = np.exp(-tau)
    assert want.min() < 0.3 and want.max() > 0.9
    assert np.abs(got - want).max() < 2e-3


def corner_volume(n=40):
    """Tissue in one corner only, so most 8^3 blocks are empty."""
    data = np.zeros((n, n, n), np.float32)
    z, y, x = np.mgrid[:n, :n, :n]
    data[((x - 10) ** 2 + (y - 11) ** 2 + (z - 9) ** 2) < 49] = 100
    data[((x - 12) ** 2 + (y - 8) ** 2 + (z - 12) ** 2) < 4] = 180
    return data


def test_atlas_equals_dense(env):
    ctx, programs, make = env
    vg = make(corner_volume(), spacing=(1.0, 1.0, 1.0), block=8)
    params = IlluminationParams(lao_directions=16, lao_radius_mm=5.0, shadow_size=20, scatter_directions=4)
    light = unit([0.2, 0.3, 0.9])
    cache = IlluminationCache(ctx, programs, 1 << 30, lao_directions_per_step=16, scatter_directions_per_step=4)
    st = cache.state(vg, TF, params, light, frozenset({"lao", "scatter"}))
    st.converge()
    lay = st.layout
    occ = vg.blocks.occupancy(TF)
    assert 0 < occ.sum() < occ.size // 2
    assert lay.cells < np.prod(vg.shape)  # smaller than dense
    surface_mm = cache.config.surface_offset_voxels * float(np.min(vg.spacing))
    dense = dense_lao(ctx, programs, vg, TF, 16, 5.0, offset_mm=cache.lao_offset_voxels * float(np.min(vg.spacing)),
                      surface_offset_mm=surface_mm)
    # dense scattering with the cache's own shadow volume
    dl = dense_layout(ctx, vg.shape)
    sc = dl.texture(ctx, 1, "f2")
    sdirs = fibonacci_set(4, pole=light)
    w = ref.henyey_greenstein(sdirs @ light, 0.0)
    buf = passes.direction_table(sdirs, w / w.mean())
    passes.scatter(programs, vg, TF, dl, sc, st.shadow_texture, buf, 0, 4, 0.0, 4.0, 5.0, 1.0,
                   surface_offset_mm=surface_mm)
    dense_sc = passes.read_field(sc)
    for o in (dl, sc):
        o.release()

    rng = np.random.default_rng(3)
    pts = rng.random((4000, 3))
    vals = Probe(ctx, programs, st)(pts)
    b = np.floor(pts * 40 / 8).astype(int)
    full = occ[b[:, 2], b[:, 1], b[:, 0]]
    assert full.sum() > 300
    # The atlas holds the dense field at its interior cells (all blocks at stride 1 here: the
    # same positions) and apron cells copied by the apron rule (layout.py): next to empty
    # blocks the apron extrapolates the block's own face cell instead of holding the integral
    # there, so the reference is the numpy atlas of the dense field, looked up as the GPU does.
    assert set(np.unique(lay.lod)) == {0, 1}

    def atlas_of(field):
        interior = [ref.trilinear(field, q) for q in ref.atlas_interior_points(lay)]
        return ref.fill_aprons(ref.atlas_from_interior(lay, interior), lay)

    want_lao, stored = ref.atlas_lookup(atlas_of(dense), lay, pts[full])
    want_sc, _ = ref.atlas_lookup(atlas_of(dense_sc), lay, pts[full])
    assert stored.all()
    assert np.abs(vals[full, 0] - want_lao).max() < 3e-3
    # away from the faces, edges and corners shared with empty blocks it is the dense field itself
    near_empty = np.zeros(len(want_lao), bool)
    v, kb = pts[full] * 40, b[full]
    lo, hi = v - kb * 8 < 0.5, (kb + 1) * 8 - v < 0.5  # within half a cell of a face
    for dn in np.ndindex(3, 3, 3):
        dn = np.array(dn) - 1
        if not dn.any():
            continue
        touched = np.all(np.where(dn < 0, lo, True) & np.where(dn > 0, hi, True), axis=1)
        nb = kb + dn
        inb = np.all((nb >= 0) & (nb < 5), axis=1)
        nbc = np.clip(nb, 0, 4)
        near_empty |= touched & (~inb | ~occ[nbc[:, 2], nbc[:, 1], nbc[:, 0]])
    assert (~near_empty).sum() > 300
    assert np.abs(vals[full, 0][~near_empty] - ref.trilinear(dense, pts[full][~near_empty])).max() < 3e-3
    assert np.allclose(vals[full, 0], vals[full, 2])  # grey
    assert np.abs(vals[full, 4] - want_sc).max() < 3e-3
    assert np.all(vals[~full, 0] == 1.0)  # empty blocks: no occlusion
    assert np.allclose(vals[~full, 4], vals[~full, 3])  # empty blocks: scatter = shadow
    cache.clear()


def test_axis_strides_keep_cells_about_isotropic():
    from voxlight.gpu.blocks import axis_strides

    assert [axis_strides(lv) for lv in (1, 2, 4, 8)] == [(1, 1, 1), (2, 2, 2), (4, 4, 4), (8, 8, 8)]
    ct_head = (1.0, 1.0, 2.0)  # the CT head: level 2 is 2 mm cells on every axis, not 2 x 2 x 4 mm
    assert [axis_strides(lv, ct_head) for lv in (1, 2, 4, 8)] == [(1, 1, 1), (2, 2, 1), (4, 4, 2), (8, 8, 4)]
    assert axis_strides(2, (1.0, 0.898, 0.898)) == (2, 2, 2)  # MR head: nearly isotropic
    assert axis_strides(8, (0.5, 0.5, 5.0)) == (8, 8, 1)


def test_levels_of_detail_fit_the_budget_with_per_axis_strides():
    """The budget counts stored cells at each level's per-axis strides; the least significant
    blocks are coarsened first."""
    from voxlight.gpu.blocks import BlockTable, axis_strides

    data = np.zeros((64, 64, 64), np.float32)
    data[:, :, :32] = 100.0  # tissue (sigma 0.3/mm)
    data[:, :, 32:] = 60.0   # faint tissue
    table = BlockTable.build(data, 16)
    spacing = (1.0, 1.0, 2.0)
    full = table.levels_of_detail(TF, None, spacing=spacing)
    assert np.all(full == 1)
    cells = {lv: int(np.prod([16 // s for s in axis_strides(lv, spacing)])) for lv in (1, 2, 4, 8)}
    budget = 64 * cells[1] // 3
    lod = table.levels_of_detail(TF, budget, spacing=spacing)
    stored = sum(cells[int(lv)] for lv in lod.ravel())
    assert stored <= budget and stored > budget // 4
    # the faint half is coarser than the dense half
    assert lod[:, :, 2:].mean() > lod[:, :, :2].mean()


def test_levels_of_detail_keep_the_outer_blocks_fine_and_neighbours_within_one_level():
    """Interior blocks (no empty neighbour: seen through the outer surface) are coarsened before
    the outer ones, and no block is stored coarser than twice a neighbour's stride while the
    budget allows: before, the least significant blocks went first wherever they were, and the
    MR head's scalp had level-4 blocks beside level-1 ones (bright streaks at their faces)."""
    from voxlight.gpu.blocks import BlockTable, dilated

    data = np.zeros((96, 96, 96), np.float32)
    data[8:88, 8:88, 8:88] = 60.0   # a faint cube...
    data[40:56, 40:56, 40:56] = 100.0  # ...with a dense core: the most significant block is interior
    table = BlockTable.build(data, 16)
    occ = table.levels_of_detail(TF, None) > 0
    outer = occ & dilated(np.pad(~occ, 1, constant_values=True))[1:-1, 1:-1, 1:-1]
    assert outer.sum() and (occ & ~outer).sum()
    budget = int(occ.sum()) * 16 ** 3 // 3
    lod = table.levels_of_detail(TF, budget)
    assert sum(16 ** 3 // int(lv) ** 3 for lv in lod[occ]) <= budget
    assert lod[outer].max() <= lod[occ & ~outer].min()  # the outer blocks are the finest
    for axis in range(3):
        a, b = np.moveaxis(lod, axis, 0)[1:], np.moveaxis(lod, axis, 0)[:-1]
        both = (a > 0) & (b > 0)
        assert np.all(np.maximum(a, b)[both] <= 2 * np.minimum(a, b)[both])


@pytest.mark.parametrize("spacing", [(1.0, 1.0, 1.0), (1.0, 1.0, 2.0)], ids=["isotropic", "z_2mm"])
def test_atlas_coarse_levels_of_detail(env, spacing):
    """Blocks stored at levels 2/4/8 (on 1 x 1 x 2 mm voxels at the per-axis strides (2, 2, 1),
    (4, 4, 2), (8, 8, 4)): the pass evaluates the integral at each block's interior sample
    positions only; the apron pass then copies the apron cells (layout.py's rule)."""
    from voxlight.gpu.blocks import axis_strides

    ctx, programs, make = env
    vg = make(corner_volume(), spacing=spacing, block=8)
    occ = vg.blocks.occupancy(TF)
    lod = np.where(occ, 1, 0)
    levels = np.array([1, 2, 4, 8])
    lod[occ] = levels[np.arange(occ.sum()) % 4]
    lay = atlas_layout(ctx, 8, lod, vg.shape, spacing=vg.spacing)
    assert {g.stride for g in lay.groups} == {axis_strides(lv, spacing) for lv in levels}
    if spacing[2] == 2.0:
        assert (2, 2, 1) in {g.stride for g in lay.groups}
    tex = lay.texture(ctx, 1, "f2")
    passes.fill(programs, lay, tex, -1.0)
    buf = passes.direction_table(direction_set(8))
    passes.lao(programs, vg, TF, lay, tex, buf, 0, 8, 5.0, float(min(spacing)), aprons=False)
    interior_only = passes.read_field(tex)
    passes.fill_aprons(programs, lay, tex)
    atlas = passes.read_field(tex)
    field = Field(vg, TF)
    want_interior = ref.atlas_from_interior(lay, [ref.lao(field, q, 8, 5.0, float(min(spacing)))[..., 0]
                                                  for q in ref.atlas_interior_points(lay)])
    inner, apron = ref.atlas_masks(lay)
    assert inner.sum() == lay.stored_voxels
    # the pass evaluates the interior only and leaves the apron at its fill value ...
    assert np.abs(interior_only[inner] - want_interior[inner]).max() < 3e-3
    assert np.all(interior_only[apron] == -1.0)
    # ... the apron pass fills the apron from interior cells and changes nothing else (half
    # floats: a neighbour at other strides is interpolated, then rounded)
    assert np.array_equal(atlas[inner], interior_only[inner])
    assert np.abs(atlas[apron] - ref.fill_aprons(interior_only, lay)[apron]).max() < 2e-3
    want = ref.fill_aprons(want_interior, lay)
    for g in lay.groups:
        ex, ey, ez = g.cells
        for i in range(g.count):
            off = g.offset[i, :3]
            box = (slice(off[2], off[2] + ez), slice(off[1], off[1] + ey), slice(off[0], off[0] + ex))
            assert np.abs(atlas[box] - want[box]).max() < 3e-3, f"strides {g.stride}"
    for o in (tex, lay):
        o.release()


@pytest.mark.parametrize("spacing", [None, (1.0, 1.0, 2.0)], ids=["isotropic", "z_2mm"])
@pytest.mark.parametrize("components", [1, 4])
def test_apron_pass_copies_the_rule(env, components, spacing):
    """shaders/illum_apron.comp on arbitrary data, a small grid of blocks with mixed strides, empty
    blocks and a partial block layer: a neighbour at the same stride gives an exact copy of its
    interior cell at the apron position, one at another stride its trilinear reading there (so two
    levels of detail meet at their face: a copy of the block's own border cell drew a seam); empty
    or outside neighbours give the block's own clamped cell; the interior is untouched."""
    ctx, programs, _ = env
    block, grid = 8, (32, 24, 20)  # 4 x 3 x 3 blocks, the last z layer partial
    rng = np.random.default_rng(7)
    lod = rng.choice([0, 1, 1, 2, 2, 2, 4, 8], size=(3, 3, 4))
    lod[0, 0, :2] = 2  # face neighbours at stride 2
    lod[1, 1, 1] = lod[2, 2, 2] = 1  # corner neighbours at stride 1
    lod[1, 2, 2] = lod[2, 1, 3] = 4  # edge neighbours at stride 4
    lay = atlas_layout(ctx, block, lod, grid, spacing=spacing)
    inner, apron = ref.atlas_masks(lay)
    w, h, d = lay.dims
    before = rng.random((d, h, w, components)).astype(np.float16)
    tex = lay.texture(ctx, components, "f2")
    tex.write(before.tobytes())
    passes.fill_aprons(programs, lay, tex, "rgba16f" if components == 4 else "r16f")
    got = passes.read_field(tex).reshape(d, h, w, components)
    tex.release()
    before = before.astype(np.float32)
    assert np.array_equal(got[inner], before[inner])
    assert np.array_equal(got[~inner & ~apron], before[~inner & ~apron])  # packing slack
    want = ref.fill_aprons(before, lay)
    copied = ref.fill_aprons(before, lay, interpolate=False)  # the copies alone, exact
    exact = np.all(want == copied, axis=-1)
    assert np.array_equal(got[apron & exact], want[apron & exact])
    interpolated = apron & ~exact
    assert interpolated.sum() > 50
    assert np.abs(got[interpolated] - want[interpolated]).max() < 2e-3  # half floats
    # (what the copy of the own cell gave there instead: the step a seam drew)
    assert np.abs(copied[interpolated] - want[interpolated]).mean() > 0.05
    # the cases are all there: count where an apron cell copies a neighbour's cell
    stride, offset = ref.block_offsets(lay)
    kinds = {"face": 0, "edge": 0, "corner": 0, "outside": 0, "empty": 0, "other stride": 0}
    for g in lay.groups:
        n = np.asarray(g.cells) - 2
        s = np.asarray(g.stride)
        for i in range(g.count):
            k = np.rint((g.origin[i] + 0.5 * s) / block).astype(int)
            for dn in np.ndindex(3, 3, 3):
                dn = np.array(dn) - 1
                nb = k + dn
                if not dn.any():
                    continue
                inb = np.all(nb >= 0) and np.all(nb < [4, 3, 3])
                ns = stride[nb[2], nb[1], nb[0]] if inb else None
                same = ns is not None and np.array_equal(ns, s)
                kinds[("face", "edge", "corner")[int(np.abs(dn).sum()) - 1] if same else
                      "outside" if ns is None else "empty" if not ns.any() else "other stride"] += 1
                if same:  # spot check without the reference: the apron cells on that side
                    l = np.array([0 if c < 0 else (n[j] + 1 if c > 0 else 1) for j, c in enumerate(dn)])
                    a = g.offset[i, :3] + l
                    src = offset[nb[2], nb[1], nb[0]] + l - dn * n
                    assert np.array_equal(got[a[2], a[1], a[0]], before[src[2], src[1], src[0]])
    assert min(kinds.values()) > 0, kinds
    lay.release()


# ---------------------------------------------------------------- refinement
def lao_of(state):
    return passes.read_field(state.lao_texture)


def test_refinement_converges_and_is_reproducible(env):
    ctx, programs, make = env
    vg = make(blob_volume(32), block=8)
    params = IlluminationParams(lao_directions=32, lao_radius_mm=6.0, scatter_directions=8, shadow_size=16)
    light = unit([0.3, 0.2, 0.9])
    cache = IlluminationCache(ctx, programs, 1 << 30, lao_directions_per_step=4)
    st = cache.state(vg, TF, params, light, frozenset({"lao", "scatter"}))
    # work units: one a direction, one for the shadow volume
    assert st.refinement.step == 0 and st.refinement.total == 32 + 1 + 8
    lao_steps, sc_steps = [], []
    while not st.converged:
        r = st.refine()
        lao_steps.append(lao_of(st))
        sc_steps.append(passes.read_field(st.scatter_texture))
    assert r.converged and r.step == r.total == 41 and len(lao_steps) == 8
    # every intermediate state has its aprons filled from its own interior (the ray caster reads them)
    inner, apron = ref.atlas_masks(st.layout)
    assert apron.any()
    for state in lao_steps + sc_steps:
        assert np.array_equal(state[apron], ref.fill_aprons(state, st.layout)[apron])
    for steps in (lao_steps, sc_steps):
        err = [np.abs(s - steps[-1]).mean() for s in steps]
        assert err[-1] == 0
        assert all(b <= a * 1.05 + 1e-5 for a, b in zip(err, err[1:])), err
        assert err[0] > 2.5 * err[len(err) // 2]
    # converged LAO equals the numpy reference in the stored blocks (atlas sample positions)
    # step N is reproducible in a fresh cache
    cache2 = IlluminationCache(ctx, programs, 1 << 30, lao_directions_per_step=4)
    st2 = cache2.state(vg, TF, params, light, frozenset({"lao", "scatter"}))
    for _ in range(3):
        st2.refine()
    assert np.array_equal(lao_of(st2), lao_steps[2])
    assert np.array_equal(passes.read_field(st2.scatter_texture), sc_steps[2])
    cache.clear()
    cache2.clear()


def test_refinement_step_size_follows_the_time_budget(env):
    ctx, programs, make = env
    vg = make(blob_volume(32), block=8)
    params = IlluminationParams(lao_directions=128, lao_radius_mm=6.0)
    # The programs compiled first (by a state of another radius): a first dispatch that compiles
    # would enter the cost estimate, and the budgeted step then fit every direction
    warm = IlluminationCache(ctx, programs, 1 << 30)
    warm.state(vg, TF, IlluminationParams(lao_directions=128, lao_radius_mm=4.0), np.array([0, 0, 1.0]),
               frozenset({"lao"})).refine(budget_ms=1e-3)
    warm.clear()
    cache = IlluminationCache(ctx, programs, 1 << 30)
    st = cache.state(vg, TF, params, np.array([0, 0, 1.0]), frozenset({"lao"}))
    st.refine(budget_ms=1e-3)  # tiny budget: one direction
    assert st.components()["lao"]["directions"] == 1
    st.refine(budget_ms=1e-3)
    assert st.components()["lao"]["directions"] == 2
    ms = st.components()["lao"]["ms_per_direction"]
    budget = ms * 10
    st.refine(budget_ms=budget)
    done = st.components()["lao"]["directions"]
    # The per-direction estimate from single-direction dispatches is pessimistic (batched
    # dispatches amortise their overhead), so the step may fit more than 10 directions; what
    # must hold is that it took several, stopped short of converging, and kept to its budget
    # (generous slack: CI machines are noisy).
    assert 2 + 3 <= done < 128
    _, _, spent = st._lao.history[-1]
    assert spent <= 3 * budget + 50
    # the total is the work of the converged state, whatever size the steps took
    assert st.refinement == RefinementState(done, 128)
    st.converge()
    assert st.components()["lao"]["directions"] == 128
    cache.clear()


# ---------------------------------------------------------------- cache
def test_cache_reuse_light_change_tf_change_and_eviction(env):
    ctx, programs, make = env
    vg = make(blob_volume(24), block=8)
    params = IlluminationParams(lao_directions=8, lao_radius_mm=4.0, scatter_directions=2, shadow_size=16)
    needs = frozenset({"lao", "scatter"})
    cache = IlluminationCache(ctx, programs, 1 << 30, lao_directions_per_step=8)
    la, lb = unit([0, 0, 1]), unit([1, 0, 1])
    s1 = cache.state(vg, TF, params, la, needs)
    s1.converge()
    lao_tex = s1.lao_texture
    assert cache.stats()["misses"] == 3
    # camera change = same request: everything reused
    s1b = cache.state(vg, TF, params, la, needs)
    assert s1b.converged and cache.stats()["hits"] == 3
    # light change: LAO kept (converged), shadow and scatter new
    s2 = cache.state(vg, TF, params, lb, needs)
    assert s2.lao_texture is lao_tex and s2.shadow_texture is not s1.shadow_texture
    comp = s2.components()
    assert comp["lao"]["step"] == comp["lao"]["total"] and comp["shadow"]["step"] == 0
    assert s2.refinement.step == comp["lao"]["total"]
    s2.converge()
    # returning to the first light (within 1e-5) is a hit, already converged
    hits = cache.stats()["hits"]
    s3 = cache.state(vg, TF, params, la + 1e-6, needs)
    assert s3.converged and s3.shadow_texture is s1.shadow_texture
    assert cache.stats()["hits"] == hits + 3
    # TF change restarts
    s4 = cache.state(vg, TF2, params, la, needs)
    assert s4.refinement.step == 0 and s4.lao_texture is not lao_tex
    # exact byte accounting: the sum of the textures and buffers
    total = 0
    for e in cache._entries.values():
        for obj in e._objects:
            if hasattr(obj, "groups"):
                total += obj.nbytes
            elif hasattr(obj, "components"):
                per = {"f2": 2, "f4": 4, "u2": 2}[obj.dtype]
                total += int(np.prod(obj.size)) * obj.components * per
            else:
                total += obj.size
    assert cache.nbytes == total == cache.stats()["bytes"]
    # LRU eviction under a budget: only about one state fits
    one_state = sum(e.nbytes for e in cache._entries.values() if e.key.tf == TF2.key)
    small = IlluminationCache(ctx, programs, int(one_state * 1.5), lao_directions_per_step=8)
    a = small.state(vg, TF, params, la, needs)
    a.converge()
    b = small.state(vg, TF2, params, la, needs)  # does not fit next to a: a's entries go
    assert small.stats()["evictions"] >= 1 and small.nbytes <= small.budget_bytes
    b.converge()  # b's entries were never evicted
    with pytest.raises(StateEvicted):
        a.refine()
    # a state larger than the budget is kept while in use
    tiny = IlluminationCache(ctx, programs, 1, lao_directions_per_step=8)
    c = tiny.state(vg, TF, params, la, needs)
    c.converge()
    assert tiny.nbytes > tiny.budget_bytes and tiny.stats()["evictions"] == 0
    tiny.state(vg, TF, params, lb, needs)  # old light's shadow/scatter may go, LAO is pinned
    assert tiny.stats()["evictions"] == 2
    for c_ in (cache, small, tiny):
        c_.drop_volume(vg)
        assert c_.nbytes == 0


def test_shadow_surface_resamples_at_the_surface_point(env):
    """passes.shadow_surface against numpy: the shadow volume read at each cell's surface_point
    (moved outward along the extinction's normal), so a lit opaque face reads the light in front
    of it, not its own attenuation."""
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 0.8, 1.5))
    dims = tuple(int(d) for d in vg.shape)
    lay = dense_layout(ctx, dims)
    nx, ny, nz = dims
    # a smooth known field: T = x + 2 y + 3 z (texture coordinates) / 6
    pts = ref.grid_points(dims)
    field_t = ((pts[..., 0] + 2 * pts[..., 1] + 3 * pts[..., 2]) / 6.0).astype(np.float16)
    src = ctx.texture3d((nx, ny, nz), 1, np.ascontiguousarray(field_t).tobytes(), dtype="f2")
    src.filter = (moderngl.LINEAR, moderngl.LINEAR)
    src.repeat_x = src.repeat_y = src.repeat_z = False
    out = passes.shadow_surface(programs, vg, TF, lay, src, 2.0)
    got = passes.read_field(out)
    moved = ref.surface_point(ref.Field(vg, TF), pts, 2.0)
    want = np.clip(ref.trilinear(field_t.astype(np.float64), moved), 0, 1)
    err = np.abs(got - want)
    # (the GPU's trilinear weights are coarser than numpy's: a few cells where the weight is
    # steep move a little differently)
    assert np.percentile(err, 99) < 2e-3 and err.max() < 0.02, (np.percentile(err, 99), err.max())
    assert np.abs(moved - pts).max() > 0.5 / max(dims)  # the surface points did move
    for o in (out, src, lay):
        o.release()


def test_in_scattering_waits_for_the_full_shadow(env):
    """Refined with a time budget, the shadow is first a quick coarse grid; in-scattering folds
    no direction in until the full shadow is built, so the converged light is the one-go one
    (before: the directions of the first steps kept the quick grid's shadow for good)."""
    ctx, programs, make = env
    vg = make(blob_volume(32).repeat(4, axis=1).repeat(4, axis=2).repeat(2, axis=0))
    light = unit([0.3, -0.5, 0.8])
    params = IlluminationParams(shadow_size=1.0, scatter_directions=4, lao_directions=4)
    needs = frozenset({"lao", "shadow", "scatter"})
    stepped = IlluminationCache(ctx, programs, 1 << 30, scatter_directions_per_step=1)
    st = stepped.state(vg, TF, params, light, needs)
    steps = 0
    while not st.converged:
        st.refine(budget_ms=1.0)
        steps += 1
        assert steps < 400
    whole = IlluminationCache(ctx, programs, 1 << 30, scatter_directions_per_step=1)
    one = whole.state(vg, TF, params, light, needs)
    one.converge()
    got, want = (passes.read_field(s._scatter.tex) for s in (st, one))
    assert np.abs(got - want).max() < 1e-3
    stepped.clear()
    whole.clear()


def test_shadow_surface_records_the_moves_once_and_reads_them_after(env):
    """A cell's move to its surface point depends on the TF and the grid, not on the light: the
    first resampling stores it with the TF's textures (8 bytes a cell), later ones (a light change)
    read it back, in whole or in spans, and give what computing it again gives."""
    ctx, programs, make = env
    vg = make(blob_volume(24), spacing=(1.0, 0.8, 1.5))
    dims = tuple(int(d) for d in vg.shape)
    cells = int(np.prod(dims))
    lay = dense_layout(ctx, dims)
    pts = ref.grid_points(dims)

    def field(wx, wy, wz):
        f = ((wx * pts[..., 0] + wy * pts[..., 1] + wz * pts[..., 2]) / (wx + wy + wz)).astype(np.float16)
        tex = ctx.texture3d(dims, 1, np.ascontiguousarray(f).tobytes(), dtype="f2")
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        return tex, f

    (first, _), (second, second_t) = field(3, 1, 2), field(1, 2, 3)  # the second: the field above
    passes.sigma_volume(programs, vg, TF)
    before = vg.tf_nbytes(TF.key)
    passes.shadow_surface(programs, vg, TF, lay, first, 2.0).release()  # the first light: recorded
    assert vg.tf_nbytes(TF.key) == before + 8 * cells
    read = passes.read_field(passes.shadow_surface(programs, vg, TF, lay, second, 2.0))  # read back
    vg.drop_tf(TF.key)
    computed = passes.read_field(passes.shadow_surface(programs, vg, TF, lay, second, 2.0))  # recorded again
    assert np.array_equal(read, computed)  # (recorded as the half floats it reads back)
    moved = ref.surface_point(ref.Field(vg, TF), pts, 2.0)
    want = np.clip(ref.trilinear(second_t.astype(np.float64), moved), 0, 1)
    err = np.abs(read - want)
    assert np.percentile(err, 99) < 2e-3 and err.max() < 0.02, (np.percentile(err, 99), err.max())
    # a resampling spread over steps: a third recorded, then a light change reads that third
    # and records the rest
    vg.drop_tf(TF.key)
    out = lay.texture(ctx, 1, "f2")
    passes.shadow_surface(programs, vg, TF, lay, first, 2.0, out=out, span=(0, cells // 3))
    for span in ((0, cells // 2), (cells // 2, cells)):
        passes.shadow_surface(programs, vg, TF, lay, second, 2.0, out=out, span=span)
    assert np.array_equal(passes.read_field(out), computed)
    for o in (out, first, second, lay):
        o.release()
