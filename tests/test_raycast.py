"""The GPU ray caster against numpy references and analytic oracles."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from voxlight.camera import Camera
from voxlight.request import RenderRequest
from voxlight.transfer import TransferFunction, preset
from voxlight.volume import Volume

import raycast_reference as ref

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))  # bench/frame_cost.py's counters


def blobs(n=(40, 36, 32), spacing=(1.0, 1.0, 1.0), seed=1) -> Volume:
    """Smooth random blobs in HU-like units: a varied, band-limited test volume."""
    rng = np.random.default_rng(seed)
    nx, ny, nz = n
    z, y, x = np.mgrid[0:nz, 0:ny, 0:nx].astype(np.float32)
    data = np.full((nz, ny, nx), -1000.0, np.float32)
    for _ in range(6):
        c = rng.uniform(0.2, 0.8, 3) * (nx, ny, nz)
        r = rng.uniform(3, 9)
        amp = rng.uniform(800, 2200)
        data += amp * np.exp(-((x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2) / (2 * r * r))
    return Volume(data, spacing, "CT")


SOFT_TF = TransferFunction([[-1000, 0, 0, 0, 0], [-400, 0.9, 0.5, 0.3, 0.0], [200, 1.0, 0.8, 0.6, 0.08],
                            [1200, 1.0, 1.0, 0.9, 0.3]])


def render(renderer, key, volume, **kw):
    composite = kw.pop("composite", "dvr")
    preint = kw.pop("preintegrate", True)
    if not renderer.has_volume(key):
        renderer.add_volume(key, volume)
    # every ray cast: these tests hold the ray caster to its oracles (tests/test_adaptive.py: the rest);
    # one pass (a drag frame: a still's repeat would be the mean of its passes, tests/test_accumulation.py)
    req = RenderRequest(**{"tf": SOFT_TF, "mode": "emission", "width": 64, "height": 64, "adaptive_tolerance": 0,
                           "interactive": True, **kw})
    return renderer.render(key, req, composite=composite, preintegrate=preint).rgba


def test_emission_absorption_matches_numpy(renderer):
    vol = blobs()
    nx, ny, nz = vol.shape
    for spv in (1.0, 2.0):
        img = render(renderer, "blobs", vol, width=nx, height=nz, camera=ref.fitting_camera(vol),
                     jitter=False, skip_empty=False, preintegrate=False, samples_per_voxel=spv)
        expected = ref.emission_absorption(vol, SOFT_TF, samples_per_voxel=spv)
        got = img.astype(np.float64) / 255
        assert expected[..., :3].max() > 0.3, "test volume should be clearly visible"
        np.testing.assert_allclose(got, expected, atol=2.5 / 255)


def test_mip_and_average_oracles(renderer):
    vol = blobs(seed=2)
    nx, ny, nz = vol.shape
    common = dict(width=nx, height=nz, camera=ref.fitting_camera(vol), jitter=False, skip_empty=False)
    got_mip = render(renderer, "blobs2", vol, composite="mip", **common)[..., 0] / 255
    np.testing.assert_allclose(got_mip, ref.mip(vol), atol=1.0 / 255)
    # The oracle in the classic form: numpy's max over the ray axis of the data.
    t = ref.normalised(vol)
    np.testing.assert_allclose(got_mip, t.max(axis=1)[::-1], atol=1.0 / 255)
    got_avg = render(renderer, "blobs2", vol, composite="average", **common)[..., 0] / 255
    np.testing.assert_allclose(got_avg, ref.average(vol), atol=1.0 / 255)


def test_transparent_tf_gives_exactly_the_background(renderer):
    vol = blobs()
    clear = TransferFunction([[-1000, 1, 1, 1, 0], [3000, 1, 1, 1, 0]])
    bg = (0.2, 0.4, 0.6, 1.0)
    for mode in ("emission", "diffuse"):
        img = render(renderer, "blobs", vol, tf=clear, mode=mode, background=bg,
                     camera=Camera(azimuth=33, elevation=12))
        expected = np.rint(np.array(bg) * 255).astype(np.uint8)
        assert (img == expected).all()


def test_camera_moves_change_the_image_and_seed_is_reproducible(renderer):
    vol = blobs()
    a = render(renderer, "blobs", vol, seed=7, camera=Camera(azimuth=0))
    b = render(renderer, "blobs", vol, seed=7, camera=Camera(azimuth=40))
    c = render(renderer, "blobs", vol, seed=7, camera=Camera(azimuth=0, zoom=1.6))
    again = render(renderer, "blobs", vol, seed=7, camera=Camera(azimuth=0))
    other_seed = render(renderer, "blobs", vol, seed=8, camera=Camera(azimuth=0))
    assert np.abs(a.astype(int) - b).mean() > 2
    assert np.abs(a.astype(int) - c).mean() > 2
    assert (a == again).all(), "same seed must give the identical frame"
    assert (a != other_seed).any(), "jitter depends on the seed"


def test_empty_space_skipping_gives_the_same_image(renderer):
    from voxlight.demo import demo_volume

    vol = demo_volume(96)
    tf = preset("CT-Bone")
    for mode, cam in (("emission", Camera(azimuth=20, elevation=10)),
                      ("diffuse", Camera(azimuth=-70, elevation=30, projection="orthographic"))):
        kw = dict(tf=tf, mode=mode, width=96, height=96, camera=cam, seed=3)
        skip = render(renderer, "demo96", vol, skip_empty=True, **kw)
        full = render(renderer, "demo96", vol, skip_empty=False, **kw)
        assert skip[..., :3].mean() > 5, "the skull must be visible"
        diff = np.abs(skip.astype(int) - full)
        assert diff.max() <= 2, f"skipping changed the image by up to {diff.max()}"
    occ = renderer.gpu("demo96").tf_textures(tf)[3]
    assert 0.05 < occ.mean() < 0.9, "the demo has both empty and occupied blocks under CT-Bone"


def test_empty_radius_is_the_chebyshev_distance_to_occupied_blocks():
    from voxlight.gpu.blocks import MAX_EMPTY_RADIUS, empty_radius

    rng = np.random.default_rng(4)
    for _ in range(20):
        shape = tuple(int(v) for v in rng.integers(1, 9, 3))
        occ = rng.random(shape) < rng.choice([0.02, 0.1, 0.5])
        radius = empty_radius(occ)
        idx = np.argwhere(occ)
        cells = np.argwhere(np.ones(shape, bool))
        if len(idx):
            want = np.abs(cells[:, None, :] - idx[None, :, :]).max(axis=2).min(axis=1).reshape(shape)
        else:
            want = np.full(shape, MAX_EMPTY_RADIUS)
        assert np.array_equal(radius, want)


def test_thick_slice_frames_leap_no_surface_away(renderer):
    """A cubic thick-slice filter reads two voxels along the slice axis and Catmull-Rom overshoots
    its taps: tissue just under the TF's ramp (100 HU, ramp from 150) next to air reads above it,
    in 2^3 blocks whose values and apron are all under the ramp.  Those frames leap in the 8^3 skip
    blocks (as before the finer leaping): the leapt frame is the unleapt one (in the 2^3 blocks it
    lost up to 18 grey levels over a fifth of the pixels)."""
    n, nz = 32, 16
    data = np.full((nz, n, n), -1000.0, np.float32)
    data[0:2] = 1000.0
    data[2:5] = 100.0
    vol = Volume(data, (1.0, 1.0, 3.0), "CT")
    tf = TransferFunction([[-1000, 0, 0, 0, 0], [150, 0, 0, 0, 0], [200, 1.0, 0.3, 0.2, 0.3],
                           [3000, 1.0, 1.0, 1.0, 0.3]])
    kw = dict(tf=tf, camera=Camera(azimuth=20, elevation=60), slice_filter="cubic", seed=1)
    leapt = render(renderer, "thick_layers", vol, skip_empty=True, **kw)
    full = render(renderer, "thick_layers", vol, skip_empty=False, **kw)
    assert renderer.gpu("thick_layers").leap_blocks.block == 2
    assert full[..., :3].mean() > 20, "the layers must be visible"
    diff = np.abs(leapt.astype(int) - full)
    assert diff.max() <= 1, f"leaping changed the thick-slice frame by up to {diff.max()}"
    renderer.remove_volume("thick_layers")


def test_leap_radius_is_exact_near_occupied_blocks_and_never_more_than_the_distance():
    """The fine leap table (gpu/blocks.py leap_radius): the Chebyshev distance where it is at most
    k fine blocks, a lower bound from the coarse table beyond: a leap may be shorter, never past
    an occupied block."""
    from voxlight.gpu.blocks import empty_radius, leap_radius

    rng = np.random.default_rng(7)
    for _ in range(12):
        k = int(rng.choice([2, 4]))
        shape = tuple(int(v) for v in rng.integers(3, 30, 3))
        fine = rng.random(shape) < rng.choice([0.0, 0.002, 0.02, 0.3])
        padded = np.pad(fine, [(0, -n % k) for n in shape])
        z, y, x = (n // k for n in padded.shape)
        coarse = padded.reshape(z, k, y, k, x, k).any(axis=(1, 3, 5))
        exact = empty_radius(fine).astype(int)
        got = leap_radius(fine, empty_radius(coarse), k).astype(int)
        assert (got <= exact).all()
        near = exact <= k
        assert np.array_equal(got[near], exact[near])
        assert (got[~near] > k).all()


def test_leap_blocks_are_fine_for_volumes_whose_tables_are_cheap_and_the_skip_blocks_beyond():
    from voxlight.gpu.blocks import LEAP_MAX_BLOCKS, leap_block

    assert leap_block((256, 256, 113)) == 2  # the CT head: 0.9 M leap blocks
    assert leap_block((512, 512, 120)) == 4  # 2^3 blocks would be 3.9 M
    assert 512 * 512 * 120 // 4 ** 3 <= LEAP_MAX_BLOCKS
    assert leap_block((512, 512, 400)) == 8  # a large CT: the 8^3 skip blocks, its open as before


def test_the_leap_table_s_visibility_test_never_calls_a_block_empty_that_the_tf_shows():
    """gpu/blocks.py touches_visible (the fine leap table's fast test) against the exact maximum
    of the TF's opacity over a block's range: True wherever that is > 0, random TFs and ranges."""
    from voxlight.gpu.blocks import touches_visible

    rng = np.random.default_rng(11)
    extra = 0
    for _ in range(300):
        n = int(rng.integers(2, 7))
        xs = np.sort(rng.choice(np.arange(-50, 50), n, replace=False)).astype(float)
        alpha = np.where(rng.random(n) < 0.5, 0.0, rng.random(n))
        tf = TransferFunction([[x, 1, 1, 1, a] for x, a in zip(xs, alpha)])
        lo = rng.integers(-70, 70, 200).astype(float)
        hi = lo + rng.integers(0, 20, 200)
        pad = float(rng.choice([0.0, 0.5, 3.0]))
        exact = tf.max_alpha_in(lo, hi, pad=pad) > 0
        fast = touches_visible(tf, lo, hi, pad)
        assert not (exact & ~fast).any()
        extra += int((fast & ~exact).sum())
    assert extra < 0.02 * 300 * 200, "only ranges that touch a transparent end of a visible span"


def test_leaping_through_wide_empty_space_gives_the_same_image(renderer):
    # One small blob in a corner of a large empty box: empty blocks far from it
    # leap over cubes of many blocks at once; the image must not change.
    n = 96
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    data = -1000 + 2000 * np.exp(-((x - 70) ** 2 + (y - 24) ** 2 + (z - 60) ** 2) / (2 * 6.0**2))
    vol = Volume(data.astype(np.float32), (1.0, 1.0, 1.0), "CT")
    renderer.add_volume("corner_blob", vol)
    radius = renderer.gpu("corner_blob").tf_textures(SOFT_TF).occupancy_texture.read()
    assert max(radius) >= 5, "the test needs wide empty space"
    for cam in (Camera(azimuth=35, elevation=20), Camera(azimuth=200, elevation=-40, zoom=1.6),
                Camera(azimuth=90, elevation=0, projection="orthographic")):
        kw = dict(width=80, height=80, camera=cam, seed=5)
        skip = render(renderer, "corner_blob", vol, skip_empty=True, **kw)
        full = render(renderer, "corner_blob", vol, skip_empty=False, **kw)
        assert skip[..., :3].astype(int).sum() > 80 * 80, "the blob must be visible"
        diff = np.abs(skip.astype(int) - full)
        assert diff.max() <= 2, f"leaping changed the image by up to {diff.max()}"
    renderer.remove_volume("corner_blob")


PLATE_TF = TransferFunction([[-1000, 0, 0, 0, 0], [700, 0, 0, 0, 0], [900, 1.0, 0.9, 0.8, 0.6],
                             [3000, 1.0, 0.9, 0.8, 0.6]])


def plate_volume(n=48, at=29) -> Volume:
    """Tissue the TF hides (40 HU) with a bone plate one voxel thick across it at y = at: the plate
    sits inside one 8^3 skip block, [24, 32), whose other voxels are all transparent."""
    data = np.full((n, n, n), 40.0, np.float32)
    data[:, at, :] = 1500.0
    return Volume(data, (1.0, 1.0, 1.0), "CT")


def test_rays_leap_the_transparent_part_of_an_occupied_skip_block_and_a_thin_plate_still_renders(renderer):
    """The ray caster leaps in blocks finer than the skip blocks (gpu/blocks.py leap_block): rays
    looking at the plate from the front fetch no sample before the 2^3 block in front of it (with
    8^3 blocks they fetched every sample from the skip block's face, five before the plate); the
    plate renders, the frame is the frame without leaping, from the front and obliquely."""
    from frame_cost import Instrumented, counted_frame
    from voxlight.gpu.renderer import Renderer

    vol = plate_volume()
    counting = Renderer(memory_budget_bytes=256 << 20, ctx=renderer.ctx)
    try:
        counting.add_volume("plate", vol)
        vgpu = counting.gpu("plate")
        assert (vgpu.leap_blocks.block, vgpu.skip_blocks.block) == (2, 8)
        req = RenderRequest(tf=PLATE_TF, mode="emission", width=48, height=48, adaptive_tolerance=0, seed=2,
                            camera=Camera(azimuth=0, elevation=0, projection="orthographic", zoom=1.5))
        counters = counted_frame(Instrumented(counting), "plate", req)
        assert counters["debug_frame_equals_production"]
        assert counters["rays_in_occupied_box"] > 1000
        # the plate's 2^3 block and the one behind it (its apron reaches the plate): about 4 samples
        assert counters["samples_fetched_per_ray"]["max"] <= 5, counters["samples_fetched_per_ray"]
        assert counters["shaded_fraction_of_fetched"] > 0.3, counters
    finally:
        counting.close()
    for cam in (Camera(azimuth=0, elevation=0, projection="orthographic", zoom=1.5),
                Camera(azimuth=35, elevation=25)):
        kw = dict(tf=PLATE_TF, width=64, height=64, camera=cam, seed=4)
        leapt = render(renderer, "plate", vol, skip_empty=True, **kw)
        full = render(renderer, "plate", vol, skip_empty=False, **kw)
        assert leapt[..., :3].mean() > 40, "the plate must be visible"
        diff = np.abs(leapt.astype(int) - full)
        assert diff.max() <= 1, f"leaping changed the image by up to {diff.max()}"
    renderer.remove_volume("plate")


def test_preintegration_makes_coarse_steps_match_fine_ones(renderer):
    # A thin, high-opacity TF band: point sampling at coarse steps misses it.
    vol = blobs(seed=3)
    band = TransferFunction([[-1000, 1, 1, 1, 0], [300, 1, 1, 1, 0], [350, 1, 0.7, 0.4, 0.9],
                             [400, 1, 1, 1, 0], [3000, 1, 1, 1, 0]])
    kw = dict(tf=band, camera=Camera(azimuth=15, elevation=5), jitter=False, width=48, height=48)
    fine = render(renderer, "blobs3", vol, samples_per_voxel=8, **kw).astype(float)
    coarse_pre = render(renderer, "blobs3", vol, samples_per_voxel=0.5, preintegrate=True, **kw)
    coarse_point = render(renderer, "blobs3", vol, samples_per_voxel=0.5, preintegrate=False, **kw)
    err_pre = np.abs(coarse_pre - fine).mean()
    err_point = np.abs(coarse_point - fine).mean()
    assert fine[..., :3].mean() > 5
    assert err_pre < 0.5 * err_point, (err_pre, err_point)


def test_opacity_is_per_millimetre(renderer):
    """The same object sampled with a different voxel size looks the same."""
    z, y, x = np.mgrid[0:32, 0:32, 0:32]
    ball = np.where((x - 15.5) ** 2 + (y - 15.5) ** 2 + (z - 15.5) ** 2 < 10 ** 2, 500.0, -1000.0)
    coarse = Volume(ball.astype(np.float32), (2.0, 2.0, 2.0), "CT")
    z, y, x = np.mgrid[0:64, 0:64, 0:64]
    ball2 = np.where((x - 31.5) ** 2 + (y - 31.5) ** 2 + (z - 31.5) ** 2 < 20 ** 2, 500.0, -1000.0)
    fine = Volume(ball2.astype(np.float32), (1.0, 1.0, 1.0), "CT")
    tf = TransferFunction([[-1000, 1, 1, 1, 0], [0, 1, 1, 1, 0], [400, 1, 1, 1, 0.02], [500, 1, 1, 1, 0.02]])
    kw = dict(tf=tf, camera=Camera(projection="orthographic"), jitter=False, width=64, height=64)
    a = render(renderer, "ball-coarse", coarse, **kw)[..., 0].astype(float)
    b = render(renderer, "ball-fine", fine, **kw)[..., 0].astype(float)
    centre = slice(24, 40)
    assert a[centre, centre].mean() > 80
    assert abs(a[centre, centre].mean() - b[centre, centre].mean()) < 4


def test_anisotropic_spacing_keeps_the_physical_aspect_ratio(renderer):
    data = np.full((20, 20, 20), 1000.0, np.float32)
    vol = Volume(data, (1.0, 1.0, 3.0), "CT")  # 20 x 20 x 60 mm: three times taller than wide
    tf = TransferFunction([[0, 1, 1, 1, 0.5], [2000, 1, 1, 1, 0.5]])
    img = render(renderer, "tall", vol, tf=tf, width=128, height=128,
                 camera=Camera(projection="orthographic"), jitter=False)
    mask = img[..., 0] > 128
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    height, width = np.ptp(rows) + 1, np.ptp(cols) + 1
    assert abs(height / width - 3.0) < 0.15, (height, width)


def test_anterior_view_orientation(renderer):
    """azimuth 0: the face towards the viewer, head up, patient's left on the viewer's right."""
    n = 32
    data = np.full((n, n, n), -1000.0, np.float32)
    data[:, n - 6:, :] = 200.0          # posterior plate (high y) -> green
    data[22:28, 2:6, 22:28] = 1000.0    # anterior, superior, patient-left marker -> red
    vol = Volume(data, (1.0, 1.0, 1.0), "CT")
    tf = TransferFunction([[-1000, 0, 0, 0, 0], [100, 0, 1, 0, 0], [200, 0, 1, 0, 1], [300, 0, 1, 0, 0],
                           [900, 1, 0, 0, 0], [1000, 1, 0, 0, 1]])
    kw = dict(tf=tf, width=64, height=64, jitter=False, camera=Camera(projection="orthographic", fit="volume"))
    front = render(renderer, "orient", vol, **kw)
    red = (front[..., 0] > 100) & (front[..., 1] < 60)
    assert red.any(), "the anterior marker must be visible from the front"
    rows, cols = np.nonzero(red)
    assert rows.mean() < 32, "superior is up"
    assert cols.mean() > 32, "patient's left is on the viewer's right"
    back = render(renderer, "orient", vol, **{**kw, "camera": Camera(azimuth=180, projection="orthographic",
                                                                       fit="volume")})
    assert not ((back[..., 0] > 100) & (back[..., 1] < 60)).any(), "from behind the plate hides the marker"
    top = render(renderer, "orient", vol, **{**kw, "camera": Camera(elevation=90, projection="orthographic",
                                                                      fit="volume")})
    assert ((top[..., 0] > 100) & (top[..., 1] < 60)).any(), "from above the superior marker is seen"


def test_clip_box_cuts_the_volume(renderer):
    vol = blobs()
    kw = dict(camera=Camera(projection="orthographic"), jitter=False)
    full = render(renderer, "blobs", vol, **kw)
    clipped = render(renderer, "blobs", vol, clip_min=(0.5, 0.0, 0.0), **kw)
    # The left half of the image (patient's right, x < 0.5) is cut away.
    assert clipped[:, :28, :3].max() == 0
    assert np.abs(clipped[:, 36:].astype(int) - full[:, 36:]).mean() < 1.0


def test_deferred_refinement_only_starts_a_state(renderer):
    from voxlight.demo import demo_volume
    from voxlight.request import RefinePolicy

    renderer.add_volume("defer64", demo_volume(64))
    request = RenderRequest(tf=preset("CT-Bone"), mode="lao", width=32, height=32)
    first = renderer.render("defer64", request, RefinePolicy(defer=True)).refinement
    assert first.step >= 1, "a state that has not started gets its first step"
    again = renderer.render("defer64", request, RefinePolicy(defer=True)).refinement
    assert again.step == first.step, "a started state waits"
    later = renderer.render("defer64", request).refinement
    assert later.step > first.step
    renderer.remove_volume("defer64")


def test_per_step_preintegration_tables_are_bounded_and_accounted(renderer):
    from voxlight.gpu.volume_gpu import ALPHA_TABLES_PER_TF, PREINT_SIZE

    renderer.add_volume("alpha", blobs())
    vg = renderer.gpu("alpha")
    vg.tf_textures(SOFT_TF)
    base = vg.nbytes
    tables = [vg.alpha_table(SOFT_TF, s) for s in (0.25, 0.5, 1.0, 1.5, 2.0, 3.0)]
    assert tables[-1] is vg.alpha_table(SOFT_TF, 3.0), "a step's table is cached"
    table_bytes = PREINT_SIZE * PREINT_SIZE * 16
    assert vg.nbytes - base == ALPHA_TABLES_PER_TF * table_bytes, "only the most recent steps are kept"
    # alpha of a segment = 1 - exp(-mean sigma * step): twice the step, (1 - a)^2 transmittance
    a1 = np.frombuffer(vg.alpha_table(SOFT_TF, 1.0).read(), np.float32).reshape(PREINT_SIZE, PREINT_SIZE, 4)
    a2 = np.frombuffer(vg.alpha_table(SOFT_TF, 2.0).read(), np.float32).reshape(PREINT_SIZE, PREINT_SIZE, 4)
    assert np.allclose(1 - a2[..., 3], (1 - a1[..., 3]) ** 2, atol=1e-5)
    assert a1[..., 3].max() > 0.05
    vg.drop_tf(SOFT_TF.key)
    assert vg.nbytes < base
    renderer.remove_volume("alpha")


def _numpy_gradient_texels(vol: Volume) -> np.ndarray:
    """gradient.comp in numpy, (z, y, x, 4): xyz = -grad of the normalised value in mm smoothed by
    [1 2 1] / 4 across each axis (Sobel; clamped at the faces), w = |grad| of the plain central
    differences * GRADIENT_SCALE (clamped to 1)."""
    from scipy import ndimage

    from voxlight.gpu.raycast import GRADIENT_SCALE
    vmin, vmax = vol.value_range
    t = (vol.data.astype(np.float64) - vmin) / (vmax - vmin)
    t = np.rint(t * 65535) / 65535  # the R16 texture's values
    plain, smooth = [], []
    for axis, sp in zip((2, 1, 0), vol.spacing):  # x, y, z
        d = ndimage.correlate1d(t, [-1.0, 0.0, 1.0], axis=axis, mode="nearest") / (2 * sp)
        plain.append(d)
        for other in {0, 1, 2} - {axis}:
            d = ndimage.correlate1d(d, [0.25, 0.5, 0.25], axis=other, mode="nearest")
        smooth.append(d)
    m = np.linalg.norm(np.stack(plain, axis=-1), axis=-1)
    return np.concatenate([-np.stack(smooth, axis=-1), np.clip(m * GRADIENT_SCALE, 0, 1)[..., None]], axis=-1)


def test_gradient_is_computed_in_the_blocks_a_tf_shows_and_matches_numpy(renderer):
    """The gradient texture is filled block by block as TFs need it: the occupied skip blocks
    and one block around them, never the rest; where it is filled it is gradient.comp's
    central differences (numpy reference)."""
    from voxlight.gpu.blocks import dilated
    vol = blobs(n=(48, 40, 36), seed=5)
    renderer.add_volume("grad", vol)
    vgpu = renderer.gpu("grad")
    passes = renderer.gradients
    tex = passes.create(vgpu)
    try:
        dense = TransferFunction([[-1000, 0, 0, 0, 0], [900, 0, 0, 0, 0], [1000, 1, 1, 1, 0.5], [3000, 1, 1, 1, 0.5]])
        occ = vgpu.tf_textures(dense).occupancy
        assert 0 < occ.sum() < occ.size / 3, "the test TF should show a few blocks only"
        passes.cover(tex, vgpu, occ)
        np.testing.assert_array_equal(tex.extra, dilated(occ))
        assert tex.dtype == "f2", "the gradient is stored in RGBA16F"
        got = np.frombuffer(tex.read(), np.float16).reshape(vol.data.shape + (4,)).astype(np.float64)
        expected = _numpy_gradient_texels(vol)
        b = vgpu.skip_blocks.block
        covered = np.repeat(np.repeat(np.repeat(tex.extra, b, 0), b, 1), b, 2)[:vol.data.shape[0], :vol.data.shape[1], :vol.data.shape[2]]
        assert covered.any() and not covered.all()
        np.testing.assert_allclose(got[covered], expected[covered], rtol=2e-3, atol=1e-5)
        # a TF that shows everything covers the rest; what was done stays done
        passes.cover(tex, vgpu, np.ones_like(occ))
        assert tex.extra.all()
        got = np.frombuffer(tex.read(), np.float16).reshape(vol.data.shape + (4,)).astype(np.float64)
        np.testing.assert_allclose(got, expected, rtol=2e-3, atol=1e-5)
    finally:
        tex.release()
        renderer.remove_volume("grad")


def test_gradient_of_noise_matches_numpy_at_faces_block_borders_and_odd_sizes(renderer):
    """gradient.comp's invocations each run along z through a skip block and compute two rows
    along y from the slices they keep: on random values (every one of the 26 neighbours counts),
    odd sizes along every axis (partial blocks, partial runs, a lone last row) and anisotropic
    spacing, the blocks around one occupied block and then all of them give the numpy Sobel
    estimator, faces and block borders included."""
    data = np.random.default_rng(7).integers(-1000, 2000, (27, 35, 37)).astype(np.int16)  # z, y, x
    vol = Volume(data, (0.8, 1.1, 1.7), "CT")
    renderer.add_volume("grad_noise", vol)
    vgpu = renderer.gpu("grad_noise")
    passes = renderer.gradients
    tex = passes.create(vgpu)
    try:
        b = vgpu.skip_blocks.block
        occupied = np.zeros_like(tex.extra)
        occupied[0, 2, -1] = True  # at the z = 0 and x = max faces
        expected = _numpy_gradient_texels(vol)
        for mask in (occupied, np.ones_like(occupied)):
            passes.cover(tex, vgpu, mask)
            got = np.frombuffer(tex.read(), np.float16).reshape(data.shape + (4,)).astype(np.float64)
            covered = np.repeat(np.repeat(np.repeat(tex.extra, b, 0), b, 1), b, 2)[:data.shape[0], :data.shape[1], :data.shape[2]]
            np.testing.assert_allclose(got[covered], expected[covered], rtol=2e-3, atol=1e-5)
        assert covered.all()
    finally:
        tex.release()
        renderer.remove_volume("grad_noise")


def test_shaded_frames_are_the_same_with_the_gradient_computed_only_where_the_tf_shows(renderer):
    """A diffuse frame from the block-wise gradient equals one from a gradient computed over
    the whole volume, also with coarse steps and without empty-space skipping."""
    vol = blobs(n=(48, 40, 36), seed=6)
    tf = TransferFunction([[-1000, 0, 0, 0, 0], [700, 0, 0, 0, 0], [900, 1, 0.9, 0.8, 0.2], [3000, 1, 1, 1, 0.4]])
    for kw in ({}, {"samples_per_voxel": 0.25, "skip_empty": False}):
        renderer.add_volume("grad_frames", vol)
        common = dict(tf=tf, mode="diffuse", width=64, height=64, camera=Camera(azimuth=30, elevation=20), jitter=False, **kw)
        lazy = render(renderer, "grad_frames", vol, **common)
        res = renderer._volumes["grad_frames"]
        assert not res.gradient.extra.all(), "only part of the volume should have been computed"
        renderer.gradients.cover(res.gradient, res.gpu, np.ones_like(res.gradient.extra))
        full = render(renderer, "grad_frames", vol, **common)
        renderer.remove_volume("grad_frames")
        np.testing.assert_array_equal(lazy, full)


def test_value_texture_normalisation_and_coarse_block_tables():
    """normalised_u16's lookup table (integer data) and slabs (float data) give the formula's
    numbers, and the 16^3 block table derived from the 8^3 one equals one built directly."""
    from voxlight.gpu.blocks import BlockTable
    from voxlight.gpu.volume_gpu import normalised_u16
    rng = np.random.default_rng(3)
    for dtype, lo, hi in ((np.int16, -1024, 3071), (np.uint16, 0, 4000), (np.uint8, 0, 255), (np.int8, -100, 100),
                          (np.float32, -5.5, 7.25)):
        data = rng.uniform(lo - 50, hi + 50, (21, 19, 23)).astype(dtype)
        for vmin, vmax in ((float(data.min()), float(data.max())), (lo, hi)):
            expected = np.clip(np.rint((data.astype(np.float32) - vmin) * (65535.0 / (vmax - vmin))), 0, 65535)
            np.testing.assert_array_equal(normalised_u16(data, vmin, vmax), expected.astype(np.uint16))
    for shape in ((37, 41, 43), (64, 64, 64), (17, 9, 8)):
        data = rng.integers(-1000, 1000, shape).astype(np.int16)
        direct, derived = BlockTable.build(data, 16), BlockTable.build(data, 8).coarsened(16)
        np.testing.assert_array_equal(direct.vmin, derived.vmin)
        np.testing.assert_array_equal(direct.vmax, derived.vmax)
