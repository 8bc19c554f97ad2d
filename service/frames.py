"""One frame end to end: schema -> RenderRequest -> render thread -> encoded image.

Shared by the render route, the stream and the viewer's WebSocket, so the
three agree on headers, timings and errors.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass, field

import anyio

from .. import params as frame_params
from ..encode import MEDIA_TYPES
from ..metadata import frame_text
from ..request import RefinementState
from .schemas import RenderParams, to_request
from .store import VolumeRecord
from .worker import RenderJob

DEGRADED_HEADER = "X-Voxlight-Degraded"

TIMING_ORDER = ("queue", "illumination", "raycast", "readback", "encode", "total")


def encoder():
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
    degraded: tuple[str, ...] = ()
    """What was lowered to render it (X-Voxlight-Degraded): a drag frame under load."""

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
            "X-Converged": "true" if self.converged else "false",
            "Server-Timing": self.server_timing(),
            "Cache-Control": "no-store",
            **({DEGRADED_HEADER: "; ".join(self.degraded)} if self.degraded else {}),
        }

    def status(self) -> dict:
        """The WebSocket's JSON message that precedes the binary frame: where refinement
        stands (step of total work units, stable for one illumination state) and what the
        frame shows (its parameters and transfer function), so a viewer labels the frame on
        screen by what it is rather than by what was asked for last."""
        return {"type": "frame", "step": self.refinement.step, "total": self.refinement.total,
                "converged": self.converged, "format": self.format, "width": self.width,
                "height": self.height, "bytes": len(self.body),
                "timings": {k: round(v, 2) for k, v in self.timings_ms.items()},
                "rendered": self.rendered, "tf": self.tf,
                **({"degraded": list(self.degraded)} if self.degraded else {})}


async def render_frame(state, record: VolumeRecord, params: RenderParams, *,
                       session: str | None = None, steps: int | None = None) -> EncodedFrame:
    """Raises ParameterError, QueueFull, Superseded, VolumeGone, WorkerStopped or the renderer's error."""
    t0 = time.perf_counter()
    request = to_request(params, record.volume, frame_budget_ms=state.settings.frame_budget_ms,
                         max_image_size=state.settings.max_image_size, steps=steps)
    window, encoding = frame_params.window_of(params), frame_params.encoding_of(params)
    name = record.meta.get("name")

    def text(frame) -> dict[str, str]:
        return frame_text(request, frame.refinement, volume_id=record.id, volume_name=name,
                          window=window, encoding=encoding)

    job = RenderJob(record.id, record.volume, request, session if session is not None else params.session,
                    image_format=params.format, quality=params.quality, text=text, gone=record.removed)
    result = await asyncio.wrap_future(state.worker.submit(job))
    frame = result.frame
    body, encode_ms = result.body, result.encode_ms
    if body is None:  # a worker without an encoder
        t1 = time.perf_counter()
        body = await anyio.to_thread.run_sync(encoder(), frame.rgba, params.format, params.quality, text(frame))
        encode_ms = (time.perf_counter() - t1) * 1e3
    timings = {"queue": result.queue_ms}
    timings.update({k: float(v) for k, v in (frame.timings_ms or {}).items()})
    timings["encode"] = encode_ms
    timings["total"] = (time.perf_counter() - t0) * 1e3
    state.metrics.observe(timings)
    h, w = frame.rgba.shape[:2]
    level, width = request.tf.window()
    return EncodedFrame(body, params.format, w, h, frame.refinement, timings,
                        rendered=frame_params.request_values(request, window, encoding),
                        tf={**request.tf.to_json(), "window": [level, width]},
                        degraded=(result.degraded,) if result.degraded else ())
