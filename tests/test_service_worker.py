"""The render queue in-process, with the numpy stand-in renderer (no GL, no HTTP).

You should see: a full queue refuses at once, a newer job of a session
replaces its waiting one (latest wins), cancelled jobs are skipped, the
renderer lives on one thread only, and idle time refines the latest state.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import CancelledError

import numpy as np
import pytest

from voxlight.request import NO_POLICY, RenderRequest
from fake_renderer import FakeRenderer
from voxlight.service.worker import QueueFull, RenderJob, RenderWorker, Superseded, WorkerStopped
from voxlight.transfer import preset
from voxlight.volume import Volume

VOL = Volume(np.arange(8 * 9 * 10, dtype=np.float32).reshape(8, 9, 10), (1.0, 1.0, 1.0), "CT")
TF = preset("CT-Bone")


class ThreadCheckingRenderer(FakeRenderer):
    def __init__(self, gate: threading.Event | None = None, **kw):
        super().__init__(**kw)
        self.thread = threading.get_ident()
        self.gate = gate

    def render(self, key, request, policy=NO_POLICY):
        assert threading.get_ident() == self.thread, "renderer used from two threads"
        if self.gate is not None:
            self.gate.wait(10)
        return super().render(key, request, policy)


def job(session=None, mode="diffuse", tf=TF, **kw):
    return RenderJob("v", VOL, RenderRequest(tf=tf, mode=mode, width=16, height=16, **kw), session)


def wait_until_taken(w: RenderWorker) -> None:
    """Wait until the render thread has taken the queued job (it then blocks on the gate)."""
    deadline = time.monotonic() + 10
    while w.depth and time.monotonic() < deadline:
        time.sleep(0.005)
    assert w.depth == 0


@pytest.fixture()
def gated():
    gate = threading.Event()
    w = RenderWorker(lambda: ThreadCheckingRenderer(gate), queue_size=2, idle_refine=False)
    w.start()
    yield w, gate
    gate.set()
    w.stop()


def test_full_queue_refuses_at_once(gated):
    w, gate = gated
    first = w.submit(job())
    wait_until_taken(w)
    waiting = [w.submit(job()), w.submit(job())]
    t0 = time.perf_counter()
    with pytest.raises(QueueFull):
        w.submit(job())
    assert time.perf_counter() - t0 < 0.5  # the gate would hold a blocking submit for 10 s
    gate.set()
    for f in [first, *waiting]:
        assert f.result(10).frame.rgba.shape == (16, 16, 4)
    assert w.counts["rejected"] == 1


def test_latest_wins_per_session(gated):
    w, gate = gated
    busy = w.submit(job())
    wait_until_taken(w)
    old = w.submit(job("s", seed=1))
    other = w.submit(job("t"))
    new = w.submit(job("s", seed=2))  # replaces `old` in place; the queue does not grow
    with pytest.raises(Superseded):
        old.result(1)
    assert w.depth == 2
    gate.set()
    assert new.result(10) and other.result(10) and busy.result(10)


def test_cancelled_jobs_are_skipped(gated):
    w, gate = gated
    w.submit(job())
    wait_until_taken(w)
    gone = w.submit(job())
    assert gone.cancel()
    kept = w.submit(job())
    gate.set()
    kept.result(10)
    with pytest.raises(CancelledError):
        gone.result(0)
    assert w.counts["rendered"] == 2


def test_idle_time_refines_the_latest_state():
    w = RenderWorker(lambda: FakeRenderer(), queue_size=4, idle_refine=True, idle_budget_ms=5)
    w.start()
    try:
        first = w.submit(job(mode="lao", refine_steps=1)).result(10).frame.refinement
        assert first.step == 1 and not first.converged
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            later = w.submit(job(mode="lao", refine_steps=0)).result(10).frame.refinement
            if later.converged:
                break
            time.sleep(0.05)
        assert later.converged and w.counts["idle_steps"] > 0
    finally:
        w.stop()


def test_renderer_start_failure_is_reported():
    def broken():
        raise RuntimeError("no EGL")

    w = RenderWorker(broken)
    w.start()
    assert not w.ready and "no EGL" in w.error
    with pytest.raises(WorkerStopped, match="no EGL"):
        w.submit(job())
    w.stop()


def test_render_errors_reach_the_caller_and_the_thread_survives():
    class Failing(FakeRenderer):
        def render(self, key, request, policy=NO_POLICY):
            if request.seed == 13:
                raise ValueError("bad request for the renderer")
            return super().render(key, request, policy)

    w = RenderWorker(lambda: Failing(), idle_refine=False)
    w.start()
    try:
        with pytest.raises(ValueError, match="bad request"):
            w.submit(job(seed=13)).result(10)
        assert w.submit(job()).result(10).frame.refinement.converged
        assert w.forget_volume("v").result(10) is None
        assert w.stats()["volumes"] == 0
    finally:
        w.stop()


class RefineTimingRenderer(FakeRenderer):
    """Refinement steps take 40 ms, frames 5 ms; `hold` blocks the job with seed 99."""

    def __init__(self, hold: threading.Event):
        super().__init__()
        self.hold = hold

    def render(self, key, request, policy=NO_POLICY):
        if request.seed == 99:
            self.hold.wait(10)
        before = dict((k, v[0]) for k, v in self._states.items())
        frame = super().render(key, request, policy)
        refined = frame.refinement.step > before.get(self._last, 0)
        time.sleep(0.045 if refined else 0.005)
        frame.timings_ms["illumination"] = 40.0 if refined else 0.0
        return frame


def test_refinement_under_load_is_capped_but_a_new_state_gets_its_first_step():
    hold = threading.Event()
    w = RenderWorker(lambda: RefineTimingRenderer(hold), queue_size=8, idle_refine=False,
                     refine_share_under_load=0.25)
    w.start()
    try:
        # Alone in the queue: the frame refines (its step dominates the recent time).
        assert w.submit(job(mode="lao")).result(10).frame.refinement.step == 1
        blocker = w.submit(job(mode="emission", seed=99))
        wait_until_taken(w)
        under_load = w.submit(job(mode="lao"))            # others wait behind it: deferred
        new_state = w.submit(job(mode="lao", tf=preset("CT-Soft-Tissue")))  # never refined: gets its first step
        last = w.submit(job(mode="lao"))                   # nothing waits behind it: refines
        hold.set()
        blocker.result(10)
        assert under_load.result(10).frame.refinement.step == 1
        assert new_state.result(10).frame.refinement.step == 1
        assert last.result(10).frame.refinement.step == 2
        assert w.counts["deferred_refinement"] == 2
    finally:
        hold.set()
        w.stop()


def test_refinement_share_is_not_capped_at_one():
    hold = threading.Event()
    hold.set()
    w = RenderWorker(lambda: RefineTimingRenderer(hold), queue_size=8, idle_refine=False,
                     refine_share_under_load=1.0)
    w.start()
    try:
        futures = [w.submit(job(mode="lao")) for _ in range(4)]
        assert [f.result(10).frame.refinement.step for f in futures] == [1, 2, 3, 4]
        assert w.counts["deferred_refinement"] == 0
    finally:
        w.stop()


class RayCostRenderer(ThreadCheckingRenderer):
    """Ray casting costs 1 us a ray (a 256^2 frame: 65 ms); records the sizes it rendered."""

    def __init__(self, gate):
        super().__init__(gate)
        self.sizes = []

    def render(self, key, request, policy=NO_POLICY):
        frame = super().render(key, request, policy)
        self.sizes.append((request.width, request.height, request.interactive))
        frame.timings_ms.update(raycast=1e-3 * request.width * request.height, readback=0.0)
        return frame


def test_drag_frames_under_load_keep_their_frame_time_target_stills_stay_full():
    gate = threading.Event()
    made = []
    w = RenderWorker(lambda: made.append(RayCostRenderer(gate)) or made[0], queue_size=8, idle_refine=False,
                     interactive_frame_ms=20.0)
    w.start()
    try:
        def drag():
            return RenderJob("v", VOL, RenderRequest(tf=TF, mode="diffuse", width=256, height=200,
                                                     interactive=True))

        blocker = w.submit(job())
        wait_until_taken(w)
        measured = w.submit(drag())   # others wait behind it, but its cost is not known yet: full
        lowered = w.submit(drag())    # others wait: fewer rays, sent at the size asked for
        still = w.submit(RenderJob("v", VOL, RenderRequest(tf=TF, mode="diffuse", width=256, height=200)))
        gate.set()
        blocker.result(10)
        results = [f.result(10) for f in (measured, lowered, still)]
        alone = w.submit(drag()).result(10)  # nothing waits behind it: full
        for r in (*results, alone):
            assert r.frame.rgba.shape == (200, 256, 4)
        assert results[0].degraded is None and results[2].degraded is None and alone.degraded is None
        # 51 ms predicted against a 20 ms target: sqrt(20 / 51.2) = 0.625 of each edge
        assert results[1].degraded is not None and "rendered at 160x125" in results[1].degraded
        assert w.counts["interactive_lowered"] == 1
        assert made[0].sizes[1:] == [(256, 200, True), (160, 125, True), (256, 200, False), (256, 200, True)]
    finally:
        gate.set()
        w.stop()


def test_drag_frames_are_never_lowered_without_a_target_or_below_half_size():
    from voxlight.request import Frame, RefinementState
    from voxlight.service.interactive import InteractiveTarget

    drag = RenderRequest(tf=TF, mode="diffuse", width=256, height=256, interactive=True)
    off = InteractiveTarget(0.0)
    on = InteractiveTarget(1.0, min_scale=0.5)

    slow = Frame(np.zeros((256, 256, 4), np.uint8), RefinementState(0, 0), {"raycast": 500.0})
    for t in (off, on):
        t.observe("v", drag, slow)
    assert off.plan("v", drag, waiting=3) == (drag, None)
    lowered, note = on.plan("v", drag, waiting=3)
    assert (lowered.width, lowered.height) == (128, 128) and note
    assert on.plan("v", drag, waiting=0) == (drag, None)           # an idle service renders it in full
    still = RenderRequest(tf=TF, mode="diffuse", width=256, height=256)
    assert on.plan("v", still, waiting=3) == (still, None)         # a still is never lowered


def test_upsample_is_bilinear_with_aligned_pixel_centres():
    from voxlight.service.interactive import upsample

    ramp = np.zeros((4, 4, 4), np.uint8)
    ramp[..., 0] = (np.arange(4) * 60)[None, :]
    ramp[..., 3] = 255
    out = upsample(ramp, 8, 8)
    assert out.shape == (8, 8, 4) and (out[..., 3] == 255).all()
    # output pixel centre x' = (i + 0.5) / 2 - 0.5 in input pixels; clamped at the edges
    x = np.clip((np.arange(8) + 0.5) / 2 - 0.5, 0, 3)
    assert np.abs(out[0, :, 0].astype(float) - 60 * x).max() <= 0.5
    assert (out[:, 3, 0] == out[0, 3, 0]).all()  # constant along the other axis
    assert upsample(ramp, 4, 4) is ramp


def test_a_lowered_frame_says_so_in_its_headers_and_socket_status():
    from voxlight.request import RefinementState
    from voxlight.service.frames import DEGRADED_HEADER, EncodedFrame

    note = "drag frame under load: rendered at 128x128 and upsampled to 256x256"
    frame = EncodedFrame(b"x", "jpeg", 256, 256, RefinementState(1, 1), {}, degraded=(note,))
    assert frame.headers()[DEGRADED_HEADER] == note and frame.status()["degraded"] == [note]
    full = EncodedFrame(b"x", "jpeg", 256, 256, RefinementState(1, 1), {})
    assert DEGRADED_HEADER not in full.headers() and "degraded" not in full.status()


def test_the_next_frame_renders_while_the_last_one_is_encoded():
    """Encoding runs on the encoder thread, which answers the request: the render thread starts
    the next frame meanwhile, waits only when MAX_ENCODING frames are with the encoder, and
    idle refinement waits until every frame is out; an encoding error reaches its caller."""
    from voxlight.service.worker import MAX_ENCODING

    release = threading.Event()
    idle_while_encoding = []

    class Counting(FakeRenderer):
        rendered = 0

        def render(self, key, request, policy=NO_POLICY):
            Counting.rendered += 1
            return super().render(key, request, policy)

        def refine_idle(self, budget_ms):
            idle_while_encoding.append(not release.is_set())
            return super().refine_idle(budget_ms)

    def slow_encoder(rgba, fmt, quality, text):
        if fmt == "webp":
            raise ValueError("cannot encode this")
        release.wait(10)
        return b"encoded"

    w = RenderWorker(lambda: Counting(), queue_size=8, idle_refine=True, idle_budget_ms=5, encoder=slow_encoder)

    def still(k):
        return w.submit(RenderJob("v", VOL, RenderRequest(tf=TF, mode="lao", width=16, height=16, refine_steps=1,
                                                          seed=k), image_format="png"))

    def rendered(n):
        deadline = time.monotonic() + 5
        while Counting.rendered < n and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.2)
        return Counting.rendered

    w.start()
    try:
        encoded = [still(0)]
        assert rendered(1) == 1 and not idle_while_encoding  # its state refines on, but not while it encodes
        encoded += [still(k) for k in range(1, MAX_ENCODING + 2)]
        # the first is encoding, the next MAX_ENCODING - 1 wait for the encoder, one more is rendered
        # and waits for room; the last has not started
        assert rendered(MAX_ENCODING + 1) == MAX_ENCODING + 1 and not any(f.done() for f in encoded)
        assert w.depth == 1
        release.set()
        assert [f.result(10).body for f in encoded] == [b"encoded"] * len(encoded)
        assert all(f.result(0).encode_ms > 0 for f in encoded)
        deadline = time.monotonic() + 5
        while not idle_while_encoding and time.monotonic() < deadline:
            time.sleep(0.01)
        assert idle_while_encoding and not any(idle_while_encoding)
        with pytest.raises(ValueError, match="cannot encode"):
            w.submit(RenderJob("v", VOL, RenderRequest(tf=TF, mode="diffuse", width=16, height=16),
                               image_format="webp")).result(10)
        assert w.submit(job()).result(10).frame.refinement.converged  # the thread lives on
    finally:
        release.set()
        w.stop()
