"""The baked light atlas (gpu/illumination/combine.py) gives the same frames
as combining the cached terms per sample, and follows refinement and
intensity changes."""

from __future__ import annotations

import numpy as np
import pytest

from voxlight.camera import Camera, Light
from voxlight.demo import demo_volume
from voxlight.request import IlluminationParams, RenderRequest, Shading
from voxlight.transfer import preset


@pytest.fixture(scope="module")
def demo_key(renderer):
    renderer.add_volume("baked-demo", demo_volume(64))
    return "baked-demo"


def frame(renderer, key, mode, bake, **kw):
    renderer.bake_illumination = bake
    try:
        req = RenderRequest(tf=preset("CT-Bone"), mode=mode, width=96, height=96, seed=2,
                            camera=Camera(azimuth=30, elevation=15, fit="volume"), light=Light(-40, 30),
                            illumination=IlluminationParams(lao_directions=8, scatter_directions=4, shadow_size=32),
                            **kw)
        return renderer.render(key, req)
    finally:
        renderer.bake_illumination = True


@pytest.mark.parametrize("mode", ["lao", "lao_diffuse", "global", "scattering"])
def test_baked_light_matches_per_sample_light(renderer, demo_key, mode):
    baked = frame(renderer, demo_key, mode, True, converge=True).rgba.astype(int)
    direct = frame(renderer, demo_key, mode, False, converge=True).rgba.astype(int)  # the same averaged passes
    assert baked[..., :3].mean() > 5, "the skull must be visible"
    diff = np.abs(baked - direct)
    # The shadow is baked at the voxels, then interpolated, and a pre-lit frame takes a segment's
    # light as the mix of its ends where the per-sample one looks it up inside the segment: a few
    # pixels on sharp shadow edges differ a little, the rest within rounding.
    assert diff.mean() < 0.5 and np.percentile(diff, 99) <= 10 and diff.max() <= 40, (diff.mean(), diff.max())


def test_baked_light_follows_refinement_and_intensity(renderer, demo_key):
    key = "baked-demo-2"
    renderer.add_volume(key, demo_volume(48))
    first = frame(renderer, key, "lao", True, refine_steps=1)
    assert not first.refinement.converged
    later = frame(renderer, key, "lao", True, converge=True)
    assert np.abs(first.rgba.astype(int) - later.rgba).mean() > 0.2, "refinement must show in baked frames"
    brighter = frame(renderer, key, "lao", True, refine_steps=0, shading=Shading(light_intensity=1.5))
    assert brighter.rgba[..., :3].mean() > later.rgba[..., :3].mean() + 2
    direct = frame(renderer, key, "lao", False, refine_steps=0, shading=Shading(light_intensity=1.5))
    assert np.abs(brighter.rgba.astype(int) - direct.rgba).mean() < 0.5


def test_prelit_volume_only_for_converged_grey_light(renderer, demo_key):
    key = "prelit-demo"
    renderer.add_volume(key, demo_volume(40))
    frame(renderer, key, "scattering", True, refine_steps=1)
    baked = renderer._baked
    vid = id(renderer.gpu(key))
    assert not [k for k in baked._prelit if k.volume == vid], "a state still refining is baked on its atlas, not pre-lit"
    converged = frame(renderer, key, "scattering", True, converge=True)
    mine = [k for k in baked._prelit if k.volume == vid]
    assert converged.refinement.converged and len(mine) == 1
    tex, scale = baked._prelit[mine[0]]
    assert tex.size == renderer.gpu(key).shape and tex.components == 2 and scale > 0
    assert baked.nbytes >= 40**3 * 4 and renderer.gpu_bytes() >= baked.nbytes, "the pre-lit volume is accounted"
    # LAO with emission has coloured light: it keeps the (RGBA) atlas bake.
    keys = set(baked._prelit)
    req = RenderRequest(tf=preset("CT-Bone"), mode="lao", width=32, height=32, converge=True,
                        illumination=IlluminationParams(lao_directions=4, emission=True))
    assert renderer.render(key, req).refinement.converged
    assert set(baked._prelit) == keys
    # Pre-lit volumes have no share of their own: prelit_max_bytes bounds one volume's, and those
    # baked stay side by side until the renderer's one memory budget needs their room
    # (tests/test_gpu_memory.py).
    saved = baked.prelit_max_bytes
    try:
        baked.prelit_max_bytes = 40**3 * 4  # one volume's: it was the bound of all of them together
        frame(renderer, key, "lao", True, converge=True)
        assert {k.mode for k in baked._prelit if k.volume == vid} == {"scattering", "lao"}
        baked.prelit_max_bytes = 40**3 * 4 - 1
        frame(renderer, key, "lao_diffuse", True, converge=True)
        assert "lao_diffuse" not in {k.mode for k in baked._prelit if k.volume == vid}, "too large to pre-light"
    finally:
        baked.prelit_max_bytes = saved
    renderer.remove_volume(key)
    assert not [k for k in list(baked._prelit) + list(baked._baked) if k.volume == vid], "unloading releases the bakes"


def test_idle_time_bakes_the_prelit_volume_in_slices(renderer, monkeypatch):
    from voxlight.gpu.illumination import combine

    key = "prelit-idle"
    renderer.add_volume(key, demo_volume(64))
    monkeypatch.setattr(combine, "PRELIT_SLICE_ITEMS", 64**3 // 5)
    renderer.bake_illumination = False  # converge without baking in the frame
    f = frame(renderer, key, "lao", False, converge=True)
    renderer.bake_illumination = True
    assert f.refinement.converged and renderer.idle_pending(), "a converged state still waits for its bake"
    slices = 0
    while renderer.refine_idle(budget_ms=0.01):
        slices += 1
        assert slices < 20
    assert slices >= 4, "the bake is spread over several idle slices"
    assert not renderer.idle_pending()
    baked = renderer._baked
    vid = id(renderer.gpu(key))
    (k, (tex, _)), = [(k, v) for k, v in baked._prelit.items() if k.volume == vid]
    sliced = np.frombuffer(tex.read(), np.uint16).copy()
    baked._prelit.pop(k)[0].release()
    one_go = frame(renderer, key, "lao", True, refine_steps=0)  # bakes in the frame, all at once
    (tex2, _), = [v for k2, v in baked._prelit.items() if k2.volume == vid]
    assert np.array_equal(np.frombuffer(tex2.read(), np.uint16), sliced)
    assert one_go.rgba[..., :3].mean() > 5
    renderer.remove_volume(key)


def test_a_crop_change_reuses_the_cached_illumination(renderer, demo_key):
    """The illumination is view-independent and the crop box only hides what it cuts away, so
    a crop change is a cache hit: no miss, nothing refined, no new texture, the light still
    converged (the picture changed: its averaged passes start again)."""
    full = frame(renderer, demo_key, "lao_diffuse", True, converge=True)
    renderer.refine_idle(1e4)  # let its pre-lit volume bake, as idle time would
    before = renderer.stats()
    cut = frame(renderer, demo_key, "lao_diffuse", True, clip_min=(0.0, 0.0, 0.5))
    after = renderer.stats()
    light_total = full.refinement.total - renderer.averages.frames
    assert cut.refinement.step == light_total + 1 and full.refinement.converged
    assert after["cache"]["misses"] == before["cache"]["misses"], (before["cache"], after["cache"])
    assert after["cache"]["hits"] > before["cache"]["hits"]
    assert after["gpu_bytes"] == before["gpu_bytes"], "nothing new was computed or stored for the crop"
    # the lower (inferior) half is cut away; the top keeps its picture
    assert cut.rgba[72:, :, :3].mean() < 0.2 * full.rgba[72:, :, :3].mean()
    assert np.abs(cut.rgba[:24].astype(int) - full.rgba[:24]).mean() < 2


def test_the_frame_that_completes_a_light_change_leaves_the_prelit_bake_for_later(renderer):
    """A light change refined to the end in one frame (bench/vtk_peer.py's light-change frame) is
    one pass without the pre-lit volume: baking it would add a pass's worth of work to the frame
    the viewer waits for.  Idle time bakes it, and the next frames are averaged from it."""
    key = "prelit-later"
    renderer.add_volume(key, demo_volume(40))
    lit = frame(renderer, key, "global", True, refine_steps=64)
    baked = renderer._baked
    vid = id(renderer.gpu(key))
    ref = lit.refinement
    assert ref.illumination_converged and ref.averaged == 0
    assert not [k for k in baked._prelit if k.volume == vid], "no pre-lit volume baked in the frame"
    assert renderer.idle_pending()
    for _ in range(50):
        if not renderer.refine_idle(budget_ms=1000.0):
            break
    mine = [k for k in baked._prelit if k.volume == vid]
    assert len(mine) == 1, "idle time baked it"
    drag = frame(renderer, key, "global", True, refine_steps=0, interactive=True)  # one pass, from the bake
    assert [k for k in baked._prelit if k.volume == vid] == mine
    diff = np.abs(drag.rgba.astype(int) - lit.rgba.astype(int))
    assert lit.rgba[..., :3].mean() > 5
    # (as test_baked_light_matches_per_sample_light: a few pixels on sharp shadow edges differ)
    assert diff.mean() < 0.5 and np.percentile(diff, 99) <= 10 and diff.max() <= 40, (diff.mean(), diff.max())
    assert frame(renderer, key, "global", True, refine_steps=1).refinement.averaged >= 1
    renderer.remove_volume(key)


def test_a_states_bake_of_an_earlier_step_goes_when_the_next_is_baked(renderer):
    """The bakes keep no count of their own (the memory budget evicts them with everything else),
    but a state's atlas baked at an earlier step can never be asked for again: it goes at once."""
    key = "superseded-bakes"
    renderer.add_volume(key, demo_volume(32))
    try:
        vid = id(renderer.gpu(key))
        req = RenderRequest(tf=preset("CT-Bone"), mode="lao", width=32, height=32, refine_steps=1, interactive=True,
                            illumination=IlluminationParams(lao_directions=16))
        steps = [renderer.render(key, req).refinement for _ in range(3)]
        assert len({s.step for s in steps}) == 3 and not steps[-1].converged
        mine = [k for k in renderer._baked._baked if k.volume == vid]
        assert [k.step for k in mine] == [steps[-1].step], mine
    finally:
        renderer.remove_volume(key)
