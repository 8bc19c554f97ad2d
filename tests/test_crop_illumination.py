"""The crop box cuts the illumination too (IlluminationParams.crop_illumination, issue 23 item 6):
the cut-away matter neither occludes nor scatters, so a cut face is lit; with the option off, or
no crop, the keys are the ones they were (frames: tests/test_images.py)."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import artifacts  # noqa: E402
from illum_reference import tf_sigma  # noqa: E402

from voxlight import phantoms  # noqa: E402
from voxlight.cache_keys import IlluminationConfig, plan_state  # noqa: E402
from voxlight.gpu.illumination import passes  # noqa: E402
from voxlight.gpu.illumination.layout import dense_layout  # noqa: E402
from voxlight.gpu.illumination.sphere import direction_set  # noqa: E402
from voxlight.gpu.illumination.terms import CroppedLAOKey, CroppedShadowKey, LAOKey  # noqa: E402
from voxlight.gpu.volume_gpu import VolumeGPU  # noqa: E402
from voxlight.phantoms import luminance  # noqa: E402
from voxlight.request import IlluminationParams, RenderRequest  # noqa: E402
from voxlight.transfer import TransferFunction  # noqa: E402
from voxlight.volume import Volume  # noqa: E402

SIGMA, RADIUS, N, SPACING = 0.3, 6.0, 32, 0.5  # a uniform block 16 mm across
CUT = 0.53  # the crop box keeps z <= CUT (texture coordinates): between two cell centres
BOX = ((0.0, 0.0, 0.0), (1.0, 1.0, CUT))


@pytest.fixture
def block(renderer):
    ctx = renderer.ctx
    vg = VolumeGPU(ctx, Volume(np.full((N, N, N), 100, np.float32), (SPACING,) * 3), block=8)
    yield ctx, renderer.programs, vg, tf_sigma([(0, 1, 1, 1, SIGMA), (1000, 1, 1, 1, SIGMA)])
    vg.release()
    ctx.gc()


def dense_field(ctx, run, shape, components=1):
    lay = dense_layout(ctx, shape)
    tex = lay.texture(ctx, components, "f2")
    try:
        run(lay, tex)
        return passes.read_field(tex)
    finally:
        tex.release()
        lay.release()


def test_lao_at_the_cut_face_sees_the_cut_away_side_open(block):
    """Cells just below the cut of a uniform block: LAO = the mean over directions of exp(-sigma
    dt * (samples still below the cut)), far above the uncut block's exp(-sigma R) = 0.165."""
    ctx, programs, vg, tf = block
    dirs = direction_set(32)

    def lao(box, emission=False):
        return dense_field(ctx, lambda lay, tex: passes.lao(
            programs, vg, tf, lay, tex, passes.direction_table(dirs), 0, 32, RADIUS, SPACING,
            medium_box=box, emission=emission), vg.shape, 4 if emission else 1)

    cut, whole = lao(BOX), lao(None)
    # the emission variant (post-classified) cuts the same medium; nothing glows in this block
    assert np.allclose(lao(BOX, emission=True)[..., 0], cut, atol=2e-3)
    n = passes.ray_samples(RADIUS, SPACING)
    dt = RADIUS / n
    t = (np.arange(n) + 0.5) * dt
    inner = slice(12, 20)  # x, y: over R from the side faces
    for z in (15, 16):  # the two slices below the cut (z = 7.75 and 8.25 mm; the cut at 8.48 mm)
        z_mm, cut_mm = (z + 0.5) * SPACING, CUT * N * SPACING
        inside = z_mm + t[None, :] * dirs[:, 2:3] <= cut_mm  # (directions, samples)
        want = float(np.mean(np.exp(-SIGMA * dt * inside.sum(axis=1))))
        got = cut[z, inner, inner]
        assert np.allclose(got, want, atol=2e-3), (z, float(got.mean()), want)
    assert want > 0.45
    assert np.allclose(whole[15, inner, inner], np.exp(-SIGMA * RADIUS), atol=3e-3)  # the option off: as before


def test_shadow_below_the_cut_is_the_path_to_the_cut_only(block):
    """Light from above (+z) through the cut block: T(z) = exp(-sigma dt * (path samples below the
    cut)) (one sample a slice on the sweep's axis), where the uncut block's light crosses it all."""
    ctx, programs, vg, tf = block
    light = np.array([0.0, 0.0, 1.0])

    def shadow(box, method=passes.shadow_sweep):
        return dense_field(ctx, lambda lay, tex: method(
            programs, vg, tf, lay, tex, light, SPACING, medium_box=box), vg.shape)

    cut, whole = shadow(BOX), shadow(None)
    # the brute-force reference: n = ceil(d / step) equal steps h = d / n up to the volume's top
    z_mm = (np.arange(N) + 0.5) * SPACING
    d = N * SPACING - z_mm
    n = np.ceil(d / SPACING - 1e-9).astype(int)
    brute = np.array([np.exp(-SIGMA * h * np.sum(z + (np.arange(k) + 0.5) * h <= CUT * N * SPACING))
                      for z, k, h in zip(z_mm, n, d / n)])
    assert np.allclose(shadow(BOX, passes.shadow_brute)[:, N // 2, N // 2], brute, rtol=3e-3)
    z_mm = (np.arange(N) + 0.5) * SPACING
    mids = z_mm[:, None] + (np.arange(N) + 0.5)[None, :] * SPACING  # midpoints on the way to the top
    inside = (mids <= CUT * N * SPACING) & (mids <= N * SPACING)
    want = np.exp(-SIGMA * SPACING * inside.sum(axis=1))
    got = cut[:, N // 2, N // 2]
    assert np.allclose(got[: int(CUT * N)], want[: int(CUT * N)], rtol=3e-3), (got, want)
    assert got[15] > 0.8 and whole[15, N // 2, N // 2] < 0.1


def test_the_crop_box_enters_the_keys_only_with_the_option():
    vol = Volume(np.zeros((8, 8, 8), np.float32), (1.0, 1.0, 1.0))
    tf = TransferFunction(np.array([[0, 1, 1, 1, 0.0], [1, 1, 1, 1, 1.0]]))
    cropped = dict(clip_max=(0.5, 1.0, 1.0))

    def keys(illumination, **clip):
        req = RenderRequest(tf, mode="global", illumination=illumination, **clip)
        return plan_state("v", vol, "tf", req.illumination, (0, 0, 1), frozenset({"lao", "shadow"}),
                          IlluminationConfig(), req.illumination_box)

    off, on = IlluminationParams(), IlluminationParams(crop_illumination=True)
    plain = keys(off)
    assert type(plain.lao) is LAOKey
    assert keys(off, **cropped).parts == plain.parts  # the option off: the crop box changes nothing
    assert keys(on).parts == plain.parts  # no crop: nothing to cut
    assert repr(keys(on).lao) == repr(plain.lao)
    cut = keys(on, **cropped)
    assert isinstance(cut.lao, CroppedLAOKey) and isinstance(cut.shadow, CroppedShadowKey)
    assert cut.lao != plain.lao and cut.lao.medium_box == ((0.0, 0.0, 0.0), (0.5, 1.0, 1.0))
    assert keys(on, clip_max=(0.5 + 1e-8, 1.0, 1.0)).parts == cut.parts  # rounded like every key
    assert keys(on, clip_max=(0.6, 1.0, 1.0)).lao != cut.lao


@pytest.fixture(scope="module")
def single_pass(renderer):
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=renderer.ctx, memory_budget_bytes=1 << 30, averaged_frames=1)
    vol = phantoms.sphere(radius_mm=30.0, field_mm=80.0)
    r.add_volume("sphere", vol)
    yield r, vol
    r.close()


@pytest.mark.parametrize("mode", ["lao_diffuse", "global"])
def test_a_sphere_cut_through_the_middle_shows_its_cut_face_lit(single_pass, mode):
    """The sphere cropped at x = 0.5 and seen from the cut side (azimuth 90), lit from the front:
    with the option the cut disc is lit; without it the cut-away half shades it (LAO: black)."""
    r, vol = single_pass

    def face(on):
        req = artifacts.request(vol, mode, 96, "CT-AAA", zoom=1.8, azimuth=90.0, clip_max=(0.5, 1.0, 1.0),
                                crop_illumination=on)
        rgba = r.render("sphere", dataclasses.replace(req, converge=True)).rgba
        assert (rgba[32:64, 32:64, 3] >= 250).all()  # the middle of the frame is the cut disc
        return float(luminance(rgba)[32:64, 32:64].mean())

    lit, dark = face(True), face(False)
    # measured (96^2, llvmpipe): lao_diffuse 229 against 0, global 180 against 23
    assert lit > 100 and lit > dark + 60, (lit, dark)


def test_a_cut_face_is_shaded_from_its_plane_not_from_the_noise_inside(single_pass):
    """A cut through noisy bone is a flat face: the gradient modes shade it from the crop plane's
    normal over the first two voxels, where the matter's own gradient is the data's noise (the
    cut face was salt and pepper in diffuse and lao_diffuse; shaders/include/shading.glsl cut_face)."""
    r, vol = single_pass
    rng = np.random.default_rng(7)
    noisy = Volume(vol.data + rng.normal(0.0, 60.0, vol.data.shape).astype(np.float32), vol.spacing)
    r.add_volume("noisy-sphere", noisy)

    def face(**kw):
        req = artifacts.request(noisy, "diffuse", 96, "CT-AAA", zoom=1.8, azimuth=90.0, **kw)
        rgba = r.render("noisy-sphere", dataclasses.replace(req, converge=True)).rgba
        assert (rgba[32:64, 32:64, 3] >= 250).all()  # the middle of the frame is the cut disc
        return luminance(rgba)[32:64, 32:64]

    cut = face(clip_max=(0.5, 1.0, 1.0))
    # measured (96^2, llvmpipe, one pass): grey-level spread 1.9 with the plane's normal, 54 from
    # the noise's gradient (2 from the plane on the sphere without noise: the face is the same)
    assert cut.std() < 5.0, cut.std()
    assert 100 < cut.mean() < 160, cut.mean()  # the plane lit at its angle to the light
