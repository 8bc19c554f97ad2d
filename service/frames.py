"""One frame end to end: schema -> RenderRequest -> render thread -> encoded image.

Shared by the render route, the stream and the viewer's WebSocket, so the
three agree on headers, timings and errors.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import anyio

from .. import budget
from ..camera import Camera
from ..encode import MEDIA_TYPES
from ..metadata import FrameValues, frame_text
from ..request import RefinementState, RefinePolicy
from .schemas import ParameterError, RenderParams, resolve
from .segmentations import UnknownSegmentation
from .store import VolumeRecord
from .worker import RenderJob

DEGRADED_HEADER = "X-Voxlight-Degraded"


class ClientGone(Exception):
    """The client disconnected while its frame waited (the job was taken out of the queue)."""


TIMING_ORDER = ("queue", "illumination", "raycast", "readback", "encode", "total")


def encoder():
    """The worker's encoder (service/app.py): every frame is encoded on its encoder thread."""
    from ..encode import encode_image  # numpy + OpenImageIO only: no GL

    return encode_image


@dataclass(frozen=True)
class EncodedFrame:
    body: bytes
    format: str
    width: int
    height: int
    refinement: RefinementState
    timings_ms: dict[str, float]
    rendered: dict = field(default_factory=dict)
    """What the frame was rendered with: every flat parameter (params.request_values)."""
    tf: dict = field(default_factory=dict)
    """The transfer function it was rendered with (window applied) and its "window": [level, width]."""
    view: dict | None = None
    """The camera it was cast with (voxlight.request.Frame.view): the viewer marks the crosshair
    point in the 3D view by it."""
    degraded: tuple[str, ...] = ()
    """What was lowered or cut short to render it (X-Voxlight-Degraded): the work budget's samples or
    refinement, a drag frame under load."""

    @property
    def media_type(self) -> str:
        return MEDIA_TYPES[self.format]

    @property
    def converged(self) -> bool:
        return self.refinement.converged

    def server_timing(self) -> str:
        return ", ".join(f"{k};dur={self.timings_ms[k]:.2f}" for k in TIMING_ORDER if k in self.timings_ms)

    def headers(self) -> dict[str, str]:
        return {
            "X-Refinement-Step": str(self.refinement.step),
            "X-Refinement-Total": str(self.refinement.total),
            "X-Refinement-Averaged": str(self.refinement.averaged),
            "X-Refinement-Averaged-Total": str(self.refinement.frames),
            "X-Converged": "true" if self.converged else "false",
            "Server-Timing": self.server_timing(),
            "Cache-Control": "no-store",
            **({DEGRADED_HEADER: "; ".join(self.degraded)} if self.degraded else {}),
        }

    def status(self) -> dict:
        """The WebSocket's JSON message that precedes the binary frame: where refinement
        stands (step of total work units: the illumination's, then the averaged passes of the
        view, voxlight.request.RefinementState; the total is stable for one view) and what the
        frame shows (its parameters and transfer function), so a viewer labels the frame on
        screen by what it is rather than by what was asked for last."""
        return {"type": "frame", "step": self.refinement.step, "total": self.refinement.total,
                "averaged": self.refinement.averaged, "averaged_total": self.refinement.frames,
                "converged": self.converged, "format": self.format, "width": self.width,
                "height": self.height, "bytes": len(self.body),
                "timings": {k: round(v, 2) for k, v in self.timings_ms.items()},
                "rendered": self.rendered, "tf": self.tf, "axes": view_axes(self.rendered), "view": self.view,
                **({"degraded": list(self.degraded)} if self.degraded else {})}


def view_axes(rendered: dict) -> dict | None:
    """The patient-frame (LPS) directions of the frame's screen right and up, from the camera it
    was rendered with: the viewer labels the frame's edges by them (A/P/L/R/S/I)."""
    if "azimuth" not in rendered or "elevation" not in rendered:
        return None
    right, up, _ = Camera(azimuth=rendered["azimuth"], elevation=rendered["elevation"]).basis()
    return {"right": [round(float(v), 4) for v in right], "up": [round(float(v), 4) for v in up]}


async def render_frame(state, record: VolumeRecord, params: RenderParams, *,
                       session: str | None = None, steps: int | None = None, background: bool = False,
                       connection=None) -> EncodedFrame:
    """Raises ParameterError, QueueFull, Superseded, VolumeGone, WorkerStopped, ClientGone or the
    renderer's error.  `connection`: the HTTP request, watched for a disconnect while the frame
    waits; `background`: a stream's follow-up frame (service/worker.py)."""
    t0 = time.perf_counter()
    s = state.settings
    resolved = resolve(params, record.volume, max_image_size=s.max_image_size, steps=steps)
    request = resolved.request
    try:
        request, lowered = budget.fit(record.volume, request, s.max_ray_samples)
    except budget.OverBudget as exc:
        raise ParameterError(str(exc)) from None
    described = FrameValues.of(request, resolved.window, resolved.encoding)  # once: the PNG text and the status
    name = record.meta.get("name")

    def text(frame) -> dict[str, str]:
        return frame_text(described, frame.refinement, volume_id=record.id, volume_name=name)

    labels = await _label_map(state, record, request)
    job = RenderJob(record.id, record.volume, request, session if session is not None else params.session,
                    policy=RefinePolicy(limit_ms=s.max_refine_ms, step_ms=s.frame_budget_ms),
                    image_format=params.format, quality=params.quality, text=text, gone=record.removed, background=background,
                    labels=labels)
    future = state.worker.submit(job)
    result = await (asyncio.wrap_future(future) if connection is None else
                    _unless_disconnected(state.worker, future, connection))
    frame = result.frame
    timings = {"queue": result.queue_ms}
    timings.update({k: float(v) for k, v in (frame.timings_ms or {}).items()})
    timings["encode"] = result.encode_ms
    timings["total"] = (time.perf_counter() - t0) * 1e3
    state.metrics.observe(timings)
    h, w = frame.rgba.shape[:2]
    level, width = request.tf.window()
    degraded = [lowered] if lowered else []
    ref = frame.refinement
    refine_ms = frame.timings_ms.get("illumination", 0.0) + frame.timings_ms.get("raycast", 0.0)  # its passes
    if "preview" in record.meta:  # a DICOMweb series still being fetched (service/deps.py get_frame_record)
        degraded.append(record.meta["preview"])
    if (request.converge or request.refine_steps > 1) and not ref.converged \
            and refine_ms >= s.max_refine_ms:  # a step (or an averaged pass) was refused
        degraded.append(f"refinement stopped at step {ref.step} of {ref.total} after the limit of "
                        f"{s.max_refine_ms:g} ms a frame; repeat the request to go on")
    if result.degraded:  # a drag frame lowered under load (service/worker.py)
        degraded.append(result.degraded)
    return EncodedFrame(result.body, params.format, w, h, frame.refinement, timings, rendered=described.values,
                        tf={**described.tf, "window": [level, width]}, view=frame.view,
                        degraded=tuple(degraded))


async def _label_map(state, record: VolumeRecord, request):
    """The label map of the segmentation the frame draws (None: it draws none); UnknownSegmentation
    when the volume has no such segmentation."""
    sid = request.labels.segmentation
    if sid is None:
        return None
    labels = await anyio.to_thread.run_sync(state.segmentations.label_map, record, sid)
    if labels is None:
        raise UnknownSegmentation(f"volume {record.id!r} has no segmentation {sid!r}; GET /volumes/"
                                  f"{record.id}/segmentations lists them")
    return labels


async def _unless_disconnected(worker, future, connection):
    """The job's result; if the client disconnects first, the job leaves the queue."""
    waiter = asyncio.wrap_future(future)
    watcher = asyncio.ensure_future(_disconnected(connection))
    try:
        done, _ = await asyncio.wait({waiter, watcher}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        watcher.cancel()
    if waiter in done:
        return waiter.result()
    if worker.cancel(future):
        raise ClientGone()
    return await waiter  # it had started: its result goes nowhere, but it is not left behind


async def _disconnected(connection) -> None:
    while True:
        message = await connection.receive()
        if message["type"] == "http.disconnect":
            return


class StreamSlots:
    """Open streams and viewer sockets: at most `total`, and `per_client` of one client address."""

    def __init__(self, total: int, per_client: int) -> None:
        self.total, self.per_client = total, per_client
        self._open: dict[str, int] = {}

    @staticmethod
    def client_of(conn) -> str:
        """The client's address: the peer's, or on a connection from the router the address the router
        saw (uvicorn reads X-Forwarded-For from VOXLIGHT_TRUSTED_PROXIES only; a client's own is ignored)."""
        return conn.client.host if conn.client else "?"

    def acquire(self, client: str) -> str | None:
        """None when a slot was taken (release it later), else why not."""
        if sum(self._open.values()) >= self.total:
            return f"this service has {self.total} streams open, its limit; retry later"
        if self._open.get(client, 0) >= self.per_client:
            return f"this client has {self.per_client} streams open, the limit per client; close one first"
        self._open[client] = self._open.get(client, 0) + 1
        return None

    def release(self, client: str) -> None:
        n = self._open.get(client, 0) - 1
        if n > 0:
            self._open[client] = n
        else:
            self._open.pop(client, None)

    @property
    def open(self) -> int:
        return sum(self._open.values())
