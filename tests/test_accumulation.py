"""Averaged refinement frames (gpu/accumulate.py): a still view's converged frame is the mean
of jittered passes, each with its own seed and sub-pixel offset.

You should see: the converged frame equal to the numpy mean of its single passes; two
converged frames of different base seeds much closer to each other than two single passes;
a camera change starting the count again; a drag frame leaving the average alone; idle time
finishing the average a slice of rows at a time; the steps and totals over HTTP.
"""

from __future__ import annotations

from dataclasses import replace

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight.camera import Camera, Light
from voxlight.gpu.accumulate import Averaged, pass_offset, pass_request, pass_seed
from voxlight.request import IlluminationParams, RenderRequest
from voxlight.transfer import TransferFunction
from voxlight.volume import Volume

SIZE = 64
# an opaque, bone-like TF: a step from air to a hard surface (the grain is worst there)
OPAQUE = TransferFunction([[-1000, 0, 0, 0, 0], [150, 0, 0, 0, 0], [250, 0.95, 0.9, 0.8, 0.9],
                           [3000, 1, 1, 1, 1]])


def sphere(n: int = 40) -> Volume:
    """A ball of 'bone' in air with a partial-volume edge of two voxels."""
    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32) - (n - 1) / 2
    r = np.sqrt(x * x + y * y + z * z)
    return Volume(np.clip((0.35 * n - r) / 2 + 0.5, 0, 1).astype(np.float32) * 2000 - 1000, (1.0, 1.0, 1.0), "CT")


@pytest.fixture(scope="module")
def ball(renderer):
    key = "accumulation-ball"
    renderer.add_volume(key, sphere())
    yield key
    renderer.remove_volume(key)


def still(mode: str = "lao_diffuse", **kw) -> RenderRequest:
    return RenderRequest(**{"tf": OPAQUE, "mode": mode, "width": SIZE, "height": SIZE, "seed": 5,
                            "camera": Camera(azimuth=30, elevation=20, zoom=1.6, fit="volume"), "light": Light(60),
                            "illumination": IlluminationParams(lao_directions=4, scatter_directions=2,
                                                               shadow_size=32), **kw})


def single_pass(renderer, key, request: RenderRequest, index: int) -> np.ndarray:
    """Pass `index` of the view alone (a drag frame is one pass and touches no average)."""
    return renderer.render(key, replace(pass_request(request, index), interactive=True, converge=False,
                                        refine_steps=0)).rgba.astype(np.float64)


def test_pass_seeds_and_offsets():
    assert pass_seed(5, 0) == 5 and pass_offset(0) == (0.0, 0.0), "pass 0 is the request itself"
    offsets = np.array([pass_offset(k) for k in range(16)])
    assert (np.abs(offsets) <= 0.5).all() and len({pass_seed(5, k) for k in range(16)}) == 16
    for n in (2, 4, 8, 16):  # an even number of passes is centred on the pixel (no sub-pixel shift)
        assert np.abs(offsets[:n].mean(axis=0)).max() < 1e-9
    # and they spread over it: every quarter of the pixel holds some of the first eight off the centre
    quarters = np.histogram2d(offsets[2:8, 0], offsets[2:8, 1], bins=2, range=[[-0.5, 0.5]] * 2)[0]
    assert quarters.min() >= 1, quarters


@pytest.mark.parametrize("mode", ["lao_diffuse", "global"])
def test_the_converged_frame_is_the_mean_of_its_passes(renderer, ball, mode):
    req = still(mode, seed=11)
    frame = renderer.render(ball, replace(req, converge=True))
    n = renderer.averages.frames
    light = renderer.illumination_state(ball, req).refinement
    assert frame.refinement.converged and frame.refinement.total == light.total + n
    passes = np.stack([single_pass(renderer, ball, req, k) for k in range(n)])
    mean = passes.mean(axis=0)
    diff = np.abs(frame.rgba - mean)
    assert diff.max() <= 1.0, f"the converged frame is off the mean of its {n} passes by {diff.max()}"
    assert np.abs(passes[0] - mean).mean() > 0.2, "the passes differ (else the test shows nothing)"


def test_averaging_lowers_the_seed_to_seed_difference(renderer, ball):
    """Two renders that differ only in the seed: the grain is the difference."""
    a, b = still(seed=1), still(seed=2)
    conv = np.abs(renderer.render(ball, replace(a, converge=True)).rgba.astype(np.float64)
                  - renderer.render(ball, replace(b, converge=True)).rgba)
    one = np.abs(single_pass(renderer, ball, a, 0) - single_pass(renderer, ball, b, 0))  # lit: after converging
    covered = single_pass(renderer, ball, a, 0)[..., :3].max(axis=2) > 20
    assert covered.sum() > 0.25 * SIZE * SIZE, "the ball must fill much of the frame"
    ratio = conv[covered].mean() / one[covered].mean()
    assert one[covered].mean() > 0.5, "single passes show grain (else the test shows nothing)"
    assert ratio < 0.5, f"converged frames differ by {ratio:.2f} of what single passes do"


def test_steps_count_the_averaged_passes_and_a_camera_change_restarts_them(renderer, ball):
    n = renderer.averages.frames
    req = still(seed=21)
    steps = [renderer.render(ball, req).refinement for _ in range(3)]
    light = renderer.illumination_state(ball, req).refinement
    assert light.converged, "four LAO directions converge in one step"
    assert [s.step for s in steps] == [light.total + k for k in (1, 2, 3)]
    assert all(s.total == light.total + n for s in steps)
    moved = renderer.render(ball, replace(req, camera=Camera(azimuth=80, elevation=20, fit="volume")))
    assert moved.refinement.step == light.total + 1, "a new camera starts a new average"
    back = renderer.render(ball, replace(req, refine_steps=0))
    assert back.refinement.step == light.total + 3, "the earlier view kept its average (steps=0: no pass)"


def test_a_drag_frame_leaves_the_average_alone(renderer, ball):
    req = still(seed=31)
    for _ in range(3):
        renderer.render(ball, req)
    drag = renderer.render(ball, replace(req, interactive=True, camera=Camera(azimuth=50, fit="volume")))
    same_view_drag = renderer.render(ball, replace(req, interactive=True))
    light = renderer.illumination_state(ball, req).refinement
    assert not drag.refinement.converged and same_view_drag.refinement.step == light.total, "one pass"
    fourth = renderer.render(ball, req)
    assert fourth.refinement.step == light.total + 4
    mean = np.mean([single_pass(renderer, ball, req, k) for k in range(4)], axis=0)
    assert np.abs(fourth.rgba - mean).max() <= 1.0


def test_an_unpaired_pass_waits_for_its_opposite():
    """Passes 2k and 2k+1 have opposite sub-pixel offsets: a mean with one of them alone would
    sit off the pixel centre, so it shows the passes before it until its opposite comes (the
    last pass of the view is always shown)."""
    average = Averaged(2, 2, frames=5)
    frames = [np.full((2, 2, 4), v, np.uint8) for v in (10, 20, 90, 30, 250)]
    shown = []
    for rgba in frames:
        average.add(rgba)
        shown.append((average.shown, int(average.mean()[0, 0, 0])))
    assert shown == [(1, 10), (2, 15), (2, 15), (4, 38), (5, 80)], shown


def test_idle_time_finishes_the_average_a_slice_at_a_time(renderer, ball):
    """An idle slice of no budget casts one work group's rows (8): a pass takes SIZE / 8 slices,
    so a frame that arrives waits for a few rows, never for a whole pass."""
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=renderer.ctx, averaged_frames=3, memory_budget_bytes=1 << 30)
    try:
        r.add_volume("ball", sphere())
        req = still(seed=41)
        first = r.render("ball", req)
        light = r.illumination_state("ball", req).refinement
        # the frame that completes the light is one pass without the pre-lit volume (not yet one of
        # the averaged passes): idle time bakes the light and casts all three
        assert first.refinement.step == light.total and first.refinement.averaged == 0
        slices = 0
        while r.idle_pending():
            r.refine_idle(0.0)
            slices += 1
            assert slices < 100
        assert slices >= 3 * SIZE // 8, slices  # three passes, 8 rows a slice (and the bake's slices)
        done = r.render("ball", replace(req, refine_steps=0))
        assert done.refinement.converged and done.refinement.step == light.total + 3
        mean = np.mean([single_pass(r, "ball", req, k) for k in range(3)], axis=0)
        assert np.abs(done.rgba - mean).max() <= 1.0
        assert r.stats()["averaged"]["bytes"] >= SIZE * SIZE * 4 * 2
        assert r._idle_target is None, "the texture of idle passes goes once the view has all of them"
    finally:
        r.close()


def test_idle_averaging_waits_for_a_quiet_spell(renderer, ball):
    """Idle time casts averaged passes only once no frame has come for AVERAGING_QUIET_S: with
    several viewers the latest still view is soon superseded, and its passes delayed the others'
    frames (the load test's p95, BENCHMARKS.md).  Meanwhile an idle call only sleeps a little."""
    import time

    from voxlight.gpu import renderer as renderer_module
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=renderer.ctx, averaged_frames=3, memory_budget_bytes=1 << 30)
    try:
        r.add_volume("ball", sphere())
        req = still(seed=43)
        r.render("ball", req)
        light = r.illumination_state("ball", req).refinement.total
        while r._recent is not None and r._refine_idle(r._recent, 1e9):
            pass  # the light's own idle work (the bake) first
        t = time.perf_counter()
        assert r.refine_idle(1e9)  # too soon after the frame: nothing cast
        assert time.perf_counter() - t <= renderer_module.AVERAGING_WAIT_S + 0.05
        look = replace(req, refine_steps=0)
        assert r.render("ball", look).refinement.step == light + 1  # still the frame's one pass
        time.sleep(renderer_module.AVERAGING_QUIET_S)
        r.refine_idle(1e9)
        r.refine_idle(1e9)
        assert r.render("ball", look).refinement.step > light + 1  # a quiet spell: idle passes
    finally:
        r.close()


# --------------------------------------------------------------------------- HTTP
@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("accumulation")
    s = ServiceProcess(d / "data", d / "server.log", idle_refine="false", averaged_frames=4).start()
    yield s
    s.stop()


def refinement(resp: httpx.Response) -> tuple[int, int, bool]:
    assert resp.status_code == 200, resp.text
    h = resp.headers
    return int(h["x-refinement-step"]), int(h["x-refinement-total"]), h["x-converged"] == "true"


@pytest.mark.http
def test_refinement_headers_count_the_averaged_frames(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        p = {"width": 32, "height": 32, "mode": "diffuse", "azimuth": 10}
        seen = [refinement(c.get("/volumes/demo/render", params=p)) for _ in range(5)]
        assert seen == [(1, 4, False), (2, 4, False), (3, 4, False), (4, 4, True), (4, 4, True)]
        assert refinement(c.get("/volumes/demo/render", params={**p, "azimuth": 40})) == (1, 4, False)
        q = {**p, "mode": "lao", "lao_directions": 8, "converge": "true"}
        assert refinement(c.get("/volumes/demo/render", params=q)) == (12, 12, True), "8 directions + 4 frames"
        r = c.get("/volumes/demo/render", params={**q, "converge": "false", "interactive": "true", "steps": 0})
        assert refinement(r) == (8, 12, False), "a drag frame is one pass"
        assert (r.headers["x-refinement-averaged"], r.headers["x-refinement-averaged-total"]) == ("0", "4")
        r = c.get("/volumes/demo/render", params=q)
        assert (r.headers["x-refinement-averaged"], r.headers["x-refinement-averaged-total"]) == ("4", "4")
        with c.stream("GET", "/volumes/demo/stream", params={**p, "azimuth": 70}) as r:
            body = r.read()
        parts = [x for x in body.split(b"--voxlightframe") if b"Content-Type: image/png" in x]
        assert [b"X-Refinement-Step: %d" % k in part for k, part in enumerate(parts, 1)] == [True] * 4
        assert b"X-Converged: true" in parts[-1]


def test_the_refinement_state_says_when_the_light_is_done(renderer, ball):
    req = still(seed=51)
    first = renderer.render(ball, req).refinement
    drag = renderer.render(ball, replace(req, interactive=True)).refinement
    assert first.illumination_converged and not first.converged
    assert (first.averaged, first.frames) == (1, renderer.averages.frames)
    assert drag.illumination_converged and drag.averaged == 0
    more = IlluminationParams(lao_directions=16, shadow_size=32)  # four steps of 4 directions
    fresh = renderer.render(ball, replace(req, illumination=more)).refinement
    assert not fresh.illumination_converged and fresh.averaged == 0, "a new state refines first"
