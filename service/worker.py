"""The render thread: the only thread that touches the renderer (and so GL).

HTTP handlers submit immutable `RenderJob`s and await the returned
`concurrent.futures.Future` (`asyncio.wrap_future`).  The queue is bounded:
a full queue raises `QueueFull` at once (the route answers 503 with
Retry-After).  Jobs carrying the same `session` obey *latest wins*: a new job
replaces the session's job that is still waiting (it takes over its place in
the queue), and the replaced job's future fails with `Superseded` (the route
answers 409).  Control calls (add/remove a volume, stats) bypass the bound
and run before waiting frames.  When nothing waits, the thread spends short
slices refining the most recently used illumination state
(`renderer.refine_idle`; once it has converged, baking its pre-lit volume,
then casting the latest still view's averaged passes a few rows at a time),
so a frame requested after a pause is further on.

Streams: the frames a `/stream` or a viewer socket pushes after its first
(`RenderJob.background`) wait in a queue of their own, bounded by the number
of streams, and run only when no other frame waits, so open streams, read or
not, never make a client's own request wait or answer 503.  A job whose
client has gone is taken out of the queue (`cancel`).

Refinement under load: a frame's refinement step (a few hundred ms on a
software rasteriser) delays every frame queued behind it.  While frames
wait, refinement may take at most `refine_share_under_load` of the render
thread's time over the last `REFINE_WINDOW_S` seconds; past that share a
frame is rendered with a deferring `RefinePolicy` (a state that has not started
still gets its first step, so a new light or preset is never shown unlit),
and refinement goes on with later frames and in idle time.

Drag frames under load: an `interactive` frame that starts while other frames
wait is rendered with fewer rays to keep its frame-time target and upsampled
to the size asked for (service/interactive.py); stills are never lowered.

Encoding: a rendered frame is encoded (PNG/JPEG/WebP) on an encoder thread,
which answers its request, while the render thread starts the next frame
(the render process casts it meanwhile).  At most `MAX_ENCODING` frames are
encoding or waiting for the encoder; past that the render thread waits, so
raw frames never pile up.  Idle refinement starts only once every frame is
out (on llvmpipe it takes every core).
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from typing import Any, Callable

from ..renderer import Renderer, RendererLost
from ..request import NO_POLICY, Frame, RefinePolicy, RenderRequest
from ..segmentation import labels_key
from ..volume import Volume
from .interactive import InteractiveTarget, upsample

# Idle refinement waits this long after a frame is answered (see _loop).
IDLE_GRACE_S = 0.02
# Refinement's share of the render thread is measured over this window.
REFINE_WINDOW_S = 5.0
# Frames encoding or waiting for the encoder thread before the render thread waits for it.
MAX_ENCODING = 2
log = logging.getLogger("voxlight.service.worker")


class QueueFull(RuntimeError):
    """The bounded render queue is full; retry later."""


class Superseded(RuntimeError):
    """A newer request of the same session replaced this one before it started."""


class WorkerStopped(RuntimeError):
    """The render thread is not running (start-up failed or shutting down)."""


class VolumeGone(RuntimeError):
    """The job's volume was deleted after the job captured it (the route answers 410)."""


@dataclass(frozen=True, eq=False)
class RenderJob:
    """Everything one frame needs, captured up front (safe to cross threads)."""

    volume_id: str
    volume: Volume
    request: RenderRequest
    session: str | None = None
    policy: RefinePolicy = NO_POLICY
    """How much refinement the service lets the frame do (its work bound per request)."""
    image_format: str | None = None
    """Encode it on the worker's encoder thread (png|jpeg|webp); None: leave the frame raw."""
    quality: int = 90
    text: Callable[[Frame], dict[str, str]] | None = None
    """The PNG text chunks of the rendered frame (voxlight/metadata.py), if any."""
    background: bool = False
    """A stream's follow-up frame: queued apart, run when no other frame waits."""
    labels: Volume | None = None
    """The label map of the segmentation `request.labels` draws (voxlight/segmentation.py), added to
    the renderer beside the volume."""
    gone: threading.Event | None = None
    """Set when the volume is deleted (the store's record flag): the job is then refused,
    so a job captured before a delete can never bring the volume back."""

    @property
    def deleted(self) -> bool:
        return self.gone is not None and self.gone.is_set()


@dataclass
class RenderResult:
    frame: Frame
    queue_ms: float
    render_ms: float
    body: bytes | None = None
    encode_ms: float = 0.0
    degraded: str | None = None
    """What was lowered to render this frame (a drag frame under load), else None."""


@dataclass(eq=False)
class _Entry:
    job: RenderJob | None
    fn: Callable[[Renderer], Any] | None
    future: Future
    submitted: float = field(default_factory=time.perf_counter)


class RenderWorker:
    def __init__(self, renderer_factory: Callable[[], Renderer], *, queue_size: int = 8,
                 background_size: int = 8, idle_refine: bool = True, idle_budget_ms: float = 50.0,
                 refine_share_under_load: float = 0.25, interactive_frame_ms: float = 0.0,
                 encoder: Callable[[Any, str, int], bytes] | None = None) -> None:
        self._factory = renderer_factory
        self._encoder = encoder
        self.queue_size = queue_size
        self.background_size = background_size
        self.idle_refine = idle_refine
        self.idle_budget_ms = idle_budget_ms
        self.refine_share_under_load = refine_share_under_load
        self.interactive = InteractiveTarget(interactive_frame_ms)
        self._recent_frames: deque[tuple[float, float, float]] = deque()  # (end, busy ms, refine ms)
        self._cond = threading.Condition()
        self._jobs: deque[_Entry] = deque()
        self._background: deque[_Entry] = deque()
        self._control: deque[_Entry] = deque()
        self._stopping = False
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._registered: dict[str, Volume] = {}
        self._renderer: Renderer | None = None
        self._idle_pending = False
        self._encode_pool: ThreadPoolExecutor | None = None
        self._encoding = 0  # frames handed to the encoder thread and not yet answered
        self._encoded_at = 0.0  # when the encoder last answered a frame
        self.error: str | None = None
        self.lost: str | None = None
        """Why the renderer was lost, while a new one is being made (RendererProcess.watch)."""
        self._lost_renderer: Renderer | None = None
        self._stats: dict = {}
        self.counts = {"rendered": 0, "superseded": 0, "rejected": 0, "failed": 0, "idle_steps": 0,
                       "deferred_refinement": 0, "interactive_lowered": 0, "gone": 0, "cancelled": 0,
                       "renderer_restarts": 0}

    # --- lifecycle --------------------------------------------------------
    def start(self, timeout: float = 120.0) -> None:
        """Start the render thread and wait until the renderer exists (or failed)."""
        if self._encoder is not None:
            self._encode_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="voxlight-encode")
        self._thread = threading.Thread(target=self._run, name="voxlight-render", daemon=True)
        self._thread.start()
        self._ready.wait(timeout)

    @property
    def ready(self) -> bool:
        return self._ready.is_set() and self.error is None and self.lost is None and not self._stopping

    def stop(self, timeout: float = 30.0) -> None:
        with self._cond:
            self._stopping = True
            pending = list(self._control) + list(self._jobs) + list(self._background)
            self._control.clear()
            self._jobs.clear()
            self._background.clear()
            self._cond.notify_all()
        for e in pending:
            if not e.future.done():
                e.future.set_exception(WorkerStopped("the service is shutting down"))
        if self._thread is not None:
            self._thread.join(timeout)
        if self._encode_pool is not None:
            self._encode_pool.shutdown(wait=False)  # the frames it holds are still answered

    # --- submission (any thread) ------------------------------------------
    @property
    def depth(self) -> int:
        return len(self._jobs)

    @property
    def background_depth(self) -> int:
        return len(self._background)

    def submit(self, job: RenderJob) -> Future:
        """Queue a frame; raises QueueFull or WorkerStopped at once, never blocks."""
        fut: Future = Future()
        replaced: _Entry | None = None
        if job.deleted:
            self.counts["gone"] += 1
            raise VolumeGone(f"volume {job.volume_id!r} was deleted")
        with self._cond:
            self._check_running()
            entry = _Entry(job, None, fut)
            queue, bound = (self._background, self.background_size) if job.background else \
                (self._jobs, self.queue_size)
            if job.session is not None:
                for q in (self._jobs, self._background):
                    for i, old in enumerate(q):
                        if old.job is not None and old.job.session == job.session:
                            replaced = old
                            del q[i]
                            break
                    if replaced is not None:
                        break
                if replaced is not None:
                    # takes over the replaced job's place when in the same queue
                    if q is queue:
                        queue.insert(i, entry)
                    else:
                        queue.append(entry)
            if replaced is None:
                if len(queue) >= bound:
                    self.counts["rejected"] += 1
                    raise QueueFull(f"render queue full ({bound} {'stream ' if job.background else ''}"
                                    f"frames waiting)")
                queue.append(entry)
            self._cond.notify_all()
        if replaced is not None:
            self.counts["superseded"] += 1
            replaced.future.set_exception(Superseded(
                "superseded by a newer request of the same session before it started"))
        return fut

    def cancel(self, fut: Future) -> bool:
        """The client of a waiting job has gone: take it out of the queue (False when it
        has started or finished; it then runs to its end, which the work budget bounds)."""
        with self._cond:
            for q in (self._jobs, self._background):
                for e in q:
                    if e.future is fut:
                        q.remove(e)
                        break
                else:
                    continue
                break
            else:
                return False
        if fut.cancel():
            self.counts["cancelled"] += 1
            return True
        return False

    def call(self, fn: Callable[[Renderer], Any]) -> Future:
        """Run fn(renderer) on the render thread, ahead of waiting frames."""
        fut: Future = Future()
        with self._cond:
            self._check_running()
            self._control.append(_Entry(None, fn, fut))
            self._cond.notify_all()
        return fut

    def forget_volume(self, volume_id: str) -> Future:
        """A volume was deleted: its waiting frames fail with VolumeGone now, and its GPU
        resources (textures, illumination states, baked light) are released ahead of every
        waiting frame.  Jobs whose `gone` flag is set are refused from now on, so neither a
        waiting job nor one captured before the delete registers it again."""
        with self._cond:
            dropped = []
            for q in (self._jobs, self._background):
                gone = [e for e in q if e.job is not None and e.job.volume_id == volume_id and e.job.deleted]
                for e in gone:
                    q.remove(e)
                dropped += gone
        for e in dropped:
            self.counts["gone"] += 1
            e.future.set_exception(VolumeGone(f"volume {volume_id!r} was deleted"))

        def _remove(renderer: Renderer) -> None:
            if self._registered.pop(volume_id, None) is not None:
                renderer.remove_volume(volume_id)  # its segmentations' label maps too
            self._forget_label_maps(volume_id)
            self._idle_pending = renderer.idle_pending()

        return self.call(_remove)

    def _forget_label_maps(self, volume_id: str) -> None:
        """The volume's label maps are no longer in the renderer (Renderer.remove_volume and
        add_volume drop them with it); a labelled frame adds its own again."""
        for key in [k for k in self._registered if k.startswith(labels_key(volume_id, ""))]:
            del self._registered[key]

    def forget_labels(self, volume_id: str, segmentation: str) -> Future:
        """A segmentation was deleted: its label map leaves the renderer."""
        key = labels_key(volume_id, segmentation)

        def _remove(renderer: Renderer) -> None:
            if self._registered.pop(key, None) is not None:
                renderer.remove_volume(key)

        return self.call(_remove)

    def stats(self) -> dict:
        """Last renderer.stats() snapshot (taken on the render thread after each job)."""
        return dict(self._stats)

    def _check_running(self) -> None:
        if self._stopping:
            raise WorkerStopped("the service is shutting down")
        if self.error is not None:
            raise WorkerStopped(f"the renderer is unavailable: {self.error}")
        if self._thread is None:
            raise WorkerStopped("the render thread has not been started")

    # --- the render thread ------------------------------------------------
    def _run(self) -> None:
        try:
            renderer = self._factory()
        except Exception as exc:  # noqa: BLE001 - reported by /readyz and every request
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("renderer start-up failed: %s", self.error)
            self._ready.set()
            return
        self._renderer = renderer
        self._watch(renderer)
        try:
            self._refresh_stats(renderer)
            self._ready.set()
            log.info("render thread ready")
            self._loop(renderer)
        finally:
            with self._cond:  # left by a renderer that could not be made again
                pending = list(self._control) + list(self._jobs) + list(self._background)
                self._control.clear()
                self._jobs.clear()
                self._background.clear()
            for e in pending:
                if not e.future.done():
                    e.future.set_exception(WorkerStopped(f"the renderer is unavailable: {self.error}"))
            try:
                if self._renderer is not None:
                    self._renderer.close()
            except Exception:  # noqa: BLE001
                log.exception("renderer.close() failed")

    def _loop(self, renderer: Renderer) -> None:
        answered = 0.0  # when the last frame was handed back
        while True:
            with self._cond:
                while not (self._control or self._jobs or self._background or self._stopping or
                           (self.idle_refine and self._idle_pending) or self._lost_renderer is not None):
                    self._cond.wait()
                if self._stopping:
                    return
                lost, self._lost_renderer = self._lost_renderer, None
            if lost is renderer:  # it died while idle: a new one before the next frame
                renderer = self._restart(renderer)
                if renderer is None:
                    return
                self._refresh_stats(renderer)
                continue
            with self._cond:
                entry = (self._control.popleft() if self._control else
                         self._jobs.popleft() if self._jobs else
                         self._background.popleft() if self._background else None)
                if entry is None:
                    if self._encoding:  # a frame is still being encoded: refinement would slow it
                        self._cond.wait()  # (woken by the encoder's answer or a new job)
                        continue
                    # moderngl keeps the GIL during GL calls: an idle step started
                    # right after a frame would hold back the event loop that is
                    # sending that frame.  Give it a moment (new jobs still wake us).
                    grace = IDLE_GRACE_S - (time.perf_counter() - max(answered, self._encoded_at))
                    if grace > 0:
                        self._cond.wait(grace)
                        continue
            if entry is None:
                renderer = self._idle_step(renderer)
                if renderer is None:
                    return
                continue
            if not entry.future.set_running_or_notify_cancel():
                continue  # the client went away before its frame started
            started = time.perf_counter()
            try:
                if entry.fn is not None:
                    result = entry.fn(renderer)
                else:
                    result = self._render(renderer, entry, started)
            except BaseException as exc:  # noqa: BLE001 - handed to the awaiting request
                if entry.job is not None and not isinstance(exc, VolumeGone):
                    self.counts["failed"] += 1
                    log.warning("render failed: %s: %s", type(exc).__name__, exc)
                if isinstance(exc, RendererLost):
                    renderer = self._restart(renderer)
                    if renderer is None:
                        entry.future.set_exception(exc)
                        return
                self._refresh_stats(renderer)
                entry.future.set_exception(exc)
            else:
                self._refresh_stats(renderer)  # before the answer: a client may ask /stats next
                if isinstance(result, RenderResult) and self._encodes(entry.job):
                    self._encode_later(entry, result)  # the encoder thread answers
                else:
                    entry.future.set_result(result)
            answered = time.perf_counter()

    def _render(self, renderer: Renderer, entry: _Entry, started: float) -> RenderResult:
        job = entry.job
        assert job is not None
        if job.deleted:  # deleted while it waited (or captured before the delete)
            self.counts["gone"] += 1
            raise VolumeGone(f"volume {job.volume_id!r} was deleted")
        if self._registered.get(job.volume_id) is not job.volume:
            if job.volume_id in self._registered:
                renderer.remove_volume(job.volume_id)
            self._forget_label_maps(job.volume_id)  # the renderer drops them with the volume: added again below
            renderer.add_volume(job.volume_id, job.volume)
            self._registered[job.volume_id] = job.volume
        if job.labels is not None:
            key = labels_key(job.volume_id, job.request.labels.segmentation)
            if self._registered.get(key) is not job.labels:
                renderer.add_volume(key, job.labels)
                self._registered[key] = job.labels
        request, policy = job.request, job.policy
        if (self._jobs or self._background) and self._should_defer(request, policy, started):
            policy = replace(policy, defer=True)
            self.counts["deferred_refinement"] += 1
        request, lowered = self.interactive.plan(job.volume_id, request, len(self._jobs))
        frame = renderer.render(job.volume_id, request, policy)
        self.interactive.observe(job.volume_id, request, frame)
        if lowered is not None:
            self.counts["interactive_lowered"] += 1
            frame = replace(frame, rgba=upsample(frame.rgba, job.request.height, job.request.width))
        done = time.perf_counter()
        self._recent_frames.append((done, (done - started) * 1e3, frame.timings_ms.get("illumination", 0.0)))
        self.counts["rendered"] += 1
        self._idle_pending = renderer.idle_pending()
        return RenderResult(frame, (started - entry.submitted) * 1e3, (done - started) * 1e3, degraded=lowered)

    def _encodes(self, job: RenderJob | None) -> bool:
        return job is not None and job.image_format is not None and self._encode_pool is not None

    def _encode_later(self, entry: _Entry, result: RenderResult) -> None:
        """Hand the frame to the encoder thread, which answers the request; waits while
        MAX_ENCODING frames are there already."""
        with self._cond:
            while self._encoding >= MAX_ENCODING:
                self._cond.wait()
            self._encoding += 1
        try:
            self._encode_pool.submit(self._encode, entry, result, time.perf_counter())
        except RuntimeError as exc:  # the pool is shut down (the service is stopping)
            self._encoded(entry, WorkerStopped(f"the service is shutting down ({exc})"))

    def _encode(self, entry: _Entry, result: RenderResult, handed: float) -> None:
        """On the encoder thread: encode the frame with its PNG text and answer its request."""
        job = entry.job
        try:
            text = job.text(result.frame) if job.text is not None else None
            result.body = self._encoder(result.frame.rgba, job.image_format, job.quality, text)
            result.encode_ms = (time.perf_counter() - handed) * 1e3  # with its wait for the encoder
        except BaseException as exc:  # noqa: BLE001 - handed to the awaiting request
            self.counts["failed"] += 1
            log.warning("encoding failed: %s: %s", type(exc).__name__, exc)
            self._encoded(entry, exc)
        else:
            self._encoded(entry, result)

    def _encoded(self, entry: _Entry, outcome) -> None:
        with self._cond:
            self._encoding -= 1
            self._encoded_at = time.perf_counter()
            self._cond.notify_all()
        if isinstance(outcome, BaseException):
            entry.future.set_exception(outcome)
        else:
            entry.future.set_result(outcome)

    def refine_share(self, now: float | None = None) -> float:
        """Refinement's share of the render thread's frame time over the last REFINE_WINDOW_S."""
        now = time.perf_counter() if now is None else now
        while self._recent_frames and self._recent_frames[0][0] < now - REFINE_WINDOW_S:
            self._recent_frames.popleft()
        busy = sum(f[1] for f in self._recent_frames)
        return sum(f[2] for f in self._recent_frames) / busy if busy > 0 else 0.0

    def _should_defer(self, request: RenderRequest, policy: RefinePolicy, now: float) -> bool:
        if request.converge or request.refine_steps <= 0 or policy.defer:
            return False
        return self.refine_share(now) >= self.refine_share_under_load

    def _restart(self, old: Renderer) -> Renderer | None:
        """A new renderer after the old one's context (or process) was lost; its volumes are
        added again as frames need them.  None when none can be made (then every request
        answers 503 with the reason)."""
        log.error("the renderer was lost; making a new one")
        try:
            old.close()
        except Exception:  # noqa: BLE001 - it is gone anyway
            pass
        self._registered.clear()
        self._idle_pending = False
        try:
            renderer = self._factory()
        except Exception as exc:  # noqa: BLE001
            self.error = f"{type(exc).__name__}: {exc}"
            log.error("the renderer cannot be made again: %s", self.error)
            self._renderer = None
            return None
        self.counts["renderer_restarts"] += 1
        self._renderer = renderer
        self._watch(renderer)
        self.lost = None
        return renderer

    def _watch(self, renderer: Renderer) -> None:
        """A renderer that can tell of its own end (RendererProcess) tells the render thread at once."""
        watch = getattr(renderer, "watch", None)
        if watch is None:
            return

        def ended(reason: str) -> None:
            with self._cond:
                if renderer is not self._renderer:
                    return  # already replaced (a frame met the loss first)
                log.error("%s; starting a new one", reason)
                self.lost, self._lost_renderer = reason, renderer
                self._cond.notify_all()

        watch(ended)

    def _idle_step(self, renderer: Renderer) -> Renderer | None:
        try:
            more = bool(renderer.refine_idle(self.idle_budget_ms))
        except RendererLost as exc:
            log.warning("idle refinement failed: %s", exc)
            return self._restart(renderer)
        except Exception as exc:  # noqa: BLE001
            log.warning("idle refinement failed: %s: %s", type(exc).__name__, exc)
            more = False
        if more:
            self.counts["idle_steps"] += 1
        self._idle_pending = more
        self._refresh_stats(renderer)
        return renderer

    def _refresh_stats(self, renderer: Renderer) -> None:
        try:
            self._stats = dict(renderer.stats())
        except Exception:  # noqa: BLE001
            log.exception("renderer.stats() failed")
