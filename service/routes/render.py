"""Frames: single (GET/POST .../render), streamed (.../stream) and the viewer's WebSocket.

Errors of the render path are raised as ParameterError / QueueFull /
Superseded / WorkerStopped / ... and answered by `service.errors.answer_for`
(422 / 503 + Retry-After / 409 / 503 ...): as JSON for HTTP, as an error
message with the same status and detail on the viewer socket.
"""

from __future__ import annotations

import asyncio
import json
import secrets
from typing import Annotated

import anyio
from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response, StreamingResponse
from pydantic import ValidationError

from ..deps import FrameRecordDep, StateDep, find_volume, key_ok
from ..dicomweb import DicomwebError
from ..errors import answer_for
from ..frames import EncodedFrame, render_frame
from ..schemas import ParameterError, RenderBody, RenderParams, ViewerMessage
from ..store import VolumeRecord, valid_id
from ..worker import QueueFull, Superseded, VolumeGone, WorkerStopped

router = APIRouter(prefix="/volumes/{volume_id}", tags=["render"])

FRAME_HEADERS = {
    "X-Refinement-Step": {"description": "refinement work done (voxlight.request.RefinementState): the "
                                         "illumination's, one unit per LAO or in-scattering direction and one for "
                                         "the shadow volume, then one per jittered pass averaged into the frame "
                                         "(they start once the illumination has converged; a mode without "
                                         "illumination starts with them)", "schema": {"type": "integer"}},
    "X-Refinement-Total": {"description": "the work of the converged frame: the illumination state's (fixed by "
                                          "its parameters) plus the averaged passes of a converged frame "
                                          "(VOXLIGHT_AVERAGED_FRAMES); it never changes while one view refines",
                           "schema": {"type": "integer"}},
    "X-Refinement-Averaged": {"description": "of X-Refinement-Step: the jittered passes averaged into this frame "
                                             "(0 while the illumination refines, and in a drag frame)",
                              "schema": {"type": "integer"}},
    "X-Refinement-Averaged-Total": {"description": "of X-Refinement-Total: the averaged passes of the converged "
                                                   "frame; the illumination has converged once Step - Averaged "
                                                   "reaches Total - Averaged-Total",
                                    "schema": {"type": "integer"}},
    "X-Converged": {"description": "true when further requests would not change the frame",
                    "schema": {"type": "string", "enum": ["true", "false"]}},
    "Server-Timing": {"description": "queue, illumination, raycast, readback, encode, total (ms)",
                      "schema": {"type": "string"}},
    "X-Voxlight-Degraded": {"description": "present when the work budget lowered samples_per_voxel "
                                           "(VOXLIGHT_MAX_RAY_SAMPLES) or stopped the refinement "
                                           "(VOXLIGHT_MAX_REFINE_MS): what, and why", "schema": {"type": "string"}},
}
_IMAGE_RESPONSES = {
    200: {"content": {"image/png": {}, "image/jpeg": {}, "image/webp": {}}, "headers": FRAME_HEADERS,
          "description": "the frame"},
    409: {"description": "superseded by a newer request of the same session (latest wins)"},
    503: {"description": "render queue full (Retry-After) or renderer unavailable"},
}


def _image(frame: EncodedFrame) -> Response:
    return Response(frame.body, media_type=frame.media_type, headers=frame.headers())


async def _queue_open(request: Request) -> None:
    """A full queue answers 503 before the frame's volume and parameters are looked at, so
    the refusals of a burst do not wait for the parsing of every request ahead of them (a
    frame with a session may replace its session's waiting one: it goes on)."""
    worker = request.app.state.voxlight.worker
    if worker.depth >= worker.queue_size and "session" not in request.query_params:
        worker.counts["rejected"] += 1
        raise QueueFull(f"render queue full ({worker.queue_size} frames waiting)")


@router.get("/render", summary="Render one frame", responses=_IMAGE_RESPONSES, response_class=Response,
            dependencies=[Depends(_queue_open)])
async def render_get(record: FrameRecordDep, state: StateDep, request: Request,
                     params: Annotated[RenderParams, Query()]) -> Response:
    frame = await render_frame(state, record, params, connection=request)
    state.metrics.requests.labels("render", "200").inc()
    return _image(frame)


@router.post("/render", summary="Render one frame (JSON body: the query parameters and an inline TF)",
             responses=_IMAGE_RESPONSES, response_class=Response)
async def render_post(record: FrameRecordDep, state: StateDep, request: Request,
                      params: Annotated[RenderBody, Body()]) -> Response:
    frame = await render_frame(state, record, params, connection=request)
    state.metrics.requests.labels("render", "200").inc()
    return _image(frame)


BOUNDARY = "voxlightframe"
DELETED_CLOSE_CODE = 4410  # the viewer socket's volume was deleted (like HTTP 410)
DELETE_POLL_S = 0.25  # how soon an idle socket notices its volume's deletion


@router.get("/stream", summary="multipart/x-mixed-replace stream of refined frames until converged",
            responses={200: {"content": {f"multipart/x-mixed-replace; boundary={BOUNDARY}": {}}}},
            response_class=StreamingResponse)
async def stream(record: FrameRecordDep, state: StateDep, request: Request,
                 params: Annotated[RenderParams, Query()]) -> StreamingResponse:
    session = params.session or f"stream-{secrets.token_hex(6)}"
    client = state.streams.client_of(request)
    refused = state.streams.acquire(client)
    if refused:
        raise HTTPException(429, refused, headers={"Retry-After": "5"})
    try:
        first = await render_frame(state, record, params, session=session,  # errors answer normally
                                   connection=request)
    except BaseException:
        state.streams.release(client)
        raise
    limit = state.settings.max_stream_frames

    def part(frame: EncodedFrame, last: bool) -> bytes:
        head = "".join(f"{k}: {v}\r\n" for k, v in frame.headers().items())
        tail = f"\r\n--{BOUNDARY}--\r\n" if last else f"\r\n--{BOUNDARY}\r\n"
        return (f"Content-Type: {frame.media_type}\r\nContent-Length: {len(frame.body)}\r\n{head}\r\n"
                .encode() + frame.body + tail.encode())

    async def frames():
        nonlocal record
        try:
            frame, n = first, 1
            yield f"--{BOUNDARY}\r\n".encode()
            while True:
                done = (frame.converged and not _is_preview(record)) or n >= limit
                yield part(frame, done)
                if done:
                    return
                if _is_preview(record):  # a fetch's next preview, or its complete volume, refines the stream
                    try:
                        record = await _newer(request, state, record, wait=frame.converged)
                    except Exception:  # noqa: BLE001 - the fetch failed or the volume went: the stream ends
                        yield f"--{BOUNDARY}--\r\n".encode()
                        return
                while True:
                    try:  # the next frames wait behind every client's own requests
                        frame = await _background_frame(state, record, params, session)
                        break
                    except QueueFull:
                        await asyncio.sleep(0.05)
                    except (Superseded, VolumeGone, WorkerStopped):  # VolumeGone: deleted, here or elsewhere
                        yield f"--{BOUNDARY}--\r\n".encode()
                        return
                n += 1
        finally:
            state.streams.release(client)

    headers = {**first.headers(), "X-Accel-Buffering": "no"}
    state.metrics.requests.labels("stream", "200").inc()
    return StreamingResponse(frames(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}",
                             headers=headers)


@router.websocket("/ws")
async def viewer_socket(websocket: WebSocket, volume_id: str) -> None:
    """The viewer's channel.

    Client -> server: JSON render parameters (the POST body fields) plus
    ``"interactive": true`` for drag frames (answered once, no refinement).
    Server -> client: a JSON status ``{"type": "frame", "step", "total",
    "converged", "timings", ...}`` followed by the binary image; for a still
    (non-interactive) request it keeps sending refined frames until converged
    or a newer message arrives (latest wins).  Bad parameters answer
    ``{"type": "error", "detail": ...}`` and the socket stays open.
    Authentication (when the service has a key): the session cookie of a signed-in
    browser (from the service's own origin), ``Authorization: Bearer`` or ``?api_key=``
    (service/deps.py).
    Deleting the volume closes its sockets with code 4410 (after an error message).
    A DICOMweb series still being fetched is served from its preview: each frame's status has
    ``"preview": {"instances_in", "instances_total"}``, and each newer preview, then the complete
    volume, sends the last request's frame again by itself; before the first preview a request is
    answered ``{"type": "waiting"}`` and its frame follows; a failed fetch sends its error and closes 1011.
    """
    state = websocket.app.state.voxlight
    # Refusals accept first and then close, so the client sees the close code and reason
    # (a close before accepting is an HTTP 403 to the client, with neither).
    if not key_ok(websocket, state.settings):
        await websocket.accept()
        await websocket.close(code=1008, reason="missing or wrong API key")
        return
    await websocket.accept()
    try:
        record = await find_volume(websocket, state, volume_id) if valid_id(volume_id) else None
    except DicomwebError as exc:  # a passthrough source's PACS refused the caller (?pacs_auth=)
        await websocket.close(code=1008, reason=answer_for(exc, SOCKET).detail[:120])
        return
    if record is not None and not isinstance(record, VolumeRecord):
        if record.state != "fetching":
            await websocket.close(code=1008, reason=f"volume {volume_id!r} is not ready ({record.state})")
            return
        record = None  # its frames come from the fetch's previews, then its complete volume
    elif record is None:
        await websocket.close(code=1008, reason="unknown volume; GET /volumes lists them")
        return
    client = state.streams.client_of(websocket)
    refused = state.streams.acquire(client)
    if refused:
        await websocket.close(code=1013, reason=refused[:120])  # try again later
        return
    try:
        await _viewer_loop(websocket, state, volume_id, record)
    finally:
        state.streams.release(client)


async def _viewer_loop(websocket: WebSocket, state, volume_id: str, record: VolumeRecord | None) -> None:
    """`record` None: a DICOMweb series whose fetch has no preview yet.  While the frames are cast from
    a fetch's preview, a newer preview or the complete volume renders the last message again, so the
    picture on screen refines to the whole series without a new request."""
    session = f"ws-{secrets.token_hex(6)}"
    latest: dict = {"raw": None}
    arrived = asyncio.Event()
    msg: ViewerMessage | None = None

    async def reader():
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                raise WebSocketDisconnect(message.get("code", 1000))
            latest["raw"] = message.get("text")  # None: a binary message, answered with an error
            arrived.set()

    async def deleted() -> None:
        await websocket.send_json({"type": "error", "detail": f"volume {volume_id!r} was deleted"})
        await websocket.close(code=DELETED_CLOSE_CODE)

    async def fetch_ended(exc: Exception) -> None:
        """What `_newer` raised: the volume deleted (VolumeGone) or the fetch's error (close 1011)."""
        if isinstance(exc, VolumeGone):
            await deleted()
            return
        await _send_error(websocket, exc)
        await websocket.close(code=1011)

    reader_task = asyncio.create_task(reader())
    try:
        while True:
            waiter = asyncio.create_task(arrived.wait())
            done: set = set()
            refined = False
            while not done and not refined:  # between messages: watch for the volume's deletion as well
                done, _ = await asyncio.wait({waiter, reader_task}, timeout=DELETE_POLL_S,
                                             return_when=asyncio.FIRST_COMPLETED)
                if done:
                    break
                if record is None or _is_preview(record):  # a fetch under way
                    try:
                        newer = await _newer(websocket, state, record, wait=False)
                    except Exception as exc:  # noqa: BLE001 - deleted, or the fetch failed
                        waiter.cancel()
                        await fetch_ended(exc)
                        return
                    refined = newer is not record and msg is not None  # the frame on screen is cast again
                    record = newer
                elif not await _still_there(state, record):
                    waiter.cancel()
                    await deleted()
                    return
            if reader_task in done:
                waiter.cancel()
                reader_task.result()  # re-raises the disconnect
                return
            if not refined:
                arrived.clear()
                try:
                    msg = _message(latest["raw"])
                except (ParameterError, RequestValidationError) as exc:
                    await _send_error(websocket, exc)
                    continue
                if record is None or _is_preview(record):  # a fetch under way: its newest preview
                    try:
                        record = await _newer(websocket, state, record, wait=False)
                    except Exception as exc:  # noqa: BLE001 - deleted, or the fetch failed
                        await fetch_ended(exc)
                        return
                else:  # another replica may have deleted it
                    record = await anyio.to_thread.run_sync(state.store.lookup, record.id)
                    if record is None:
                        await deleted()
                        return
            else:
                waiter.cancel()
            if record is None:  # no instance in yet: the frame follows the first preview
                await websocket.send_json({"type": "waiting", "seq": msg.seq,
                                           "detail": "the series is being fetched; the first frame follows "
                                                     "its first instances"})
                continue
            first = True
            while True:
                try:  # a still's refined frames after its first wait behind others' requests
                    frame = await (render_frame(state, record, msg, session=session) if first else
                                   _background_frame(state, record, msg, session))
                    first = False
                except QueueFull:
                    await websocket.send_json({"type": "busy", "detail": "render queue full; retrying"})
                    await asyncio.sleep(0.1)
                    if arrived.is_set():
                        break
                    continue
                except VolumeGone:
                    await deleted()
                    return
                except Exception as exc:  # noqa: BLE001 - answered as HTTP would; the service's own fault closes
                    if (await _send_error(websocket, exc)).status >= 500:
                        await websocket.close(code=1011)
                        return
                    break
                status = frame.status()
                status["interactive"] = msg.interactive
                status["seq"] = msg.seq
                if _is_preview(record):  # the viewer labels it (viewer.js label)
                    status["preview"] = dict(zip(("instances_in", "instances_total"),
                                                 record.meta["preview_instances"]))
                await websocket.send_json(status)
                await websocket.send_bytes(frame.body)
                state.metrics.requests.labels("ws", "200").inc()
                if msg.interactive or frame.converged or arrived.is_set():
                    break
                if _is_preview(record):  # a newer preview refines further than this one's next step
                    try:
                        record = await _newer(websocket, state, record, wait=False)
                    except Exception:  # noqa: BLE001 - seen (and answered) between messages
                        break
    except WebSocketDisconnect:
        return
    finally:
        reader_task.cancel()


def _is_preview(record: VolumeRecord | None) -> bool:
    return record is not None and "preview" in record.meta


async def _newer(conn, state, record: VolumeRecord | None, *, wait: bool) -> VolumeRecord | None:
    """For the frames of a series being fetched (`record` its preview, or None before the first one):
    the fetch's newer preview or its complete volume, else `record` itself; with `wait`, polls every
    DELETE_POLL_S until there is a newer one.  Raises VolumeGone for a volume no longer known, and
    the fetch's error once it failed."""
    volume_id = conn.path_params["volume_id"]
    while True:
        found = await find_volume(conn, state, volume_id)
        if found is None:
            raise VolumeGone(f"volume {volume_id!r} was deleted")
        current = found if isinstance(found, VolumeRecord) else found.preview_record()
        if current is None and found.state != "fetching":
            raise found.error()
        if current is not None and (record is None or current.volume is not record.volume):
            return current
        if not wait:
            return record
        await asyncio.sleep(DELETE_POLL_S)


async def _still_there(state, record: VolumeRecord) -> bool:
    """The volume of a stream or socket is still stored (not deleted on any replica since)."""
    return await anyio.to_thread.run_sync(state.store.still_there, record)


async def _background_frame(state, record: VolumeRecord, params, session: str) -> EncodedFrame:
    """A stream's or socket's next frame.  It waits until no client's own frame does, which under
    load may be long, so the store is asked every DELETE_POLL_S while it waits, not only between
    frames: a delete on another replica is seen only so.  Raises VolumeGone once it is gone (and
    what render_frame raises)."""
    if not await _still_there(state, record):
        raise VolumeGone(f"volume {record.id!r} was deleted")
    task = asyncio.ensure_future(render_frame(state, record, params, session=session, background=True))
    try:
        while not (await asyncio.wait({task}, timeout=DELETE_POLL_S))[0]:
            if not await _still_there(state, record):  # forgotten: the worker drops its waiting frame
                raise VolumeGone(f"volume {record.id!r} was deleted")
        return task.result()
    finally:
        task.cancel()


SOCKET = "the viewer socket"  # where a socket's errors are logged from


def _message(raw: str | None) -> ViewerMessage:
    """A socket message's parameters; ParameterError or RequestValidationError (answered 422)."""
    if raw is None:
        raise ParameterError("messages are JSON text; a binary message is not one")
    try:
        value = json.loads(raw)
    except ValueError as exc:
        raise ParameterError(f"message is not valid JSON: {exc}") from None
    try:
        return ViewerMessage.model_validate(value)
    except ValidationError as exc:
        raise RequestValidationError(exc.errors()) from None


async def _send_error(websocket: WebSocket, exc: BaseException):
    """The socket's error message: the status and detail HTTP would answer."""
    answer = answer_for(exc, SOCKET)
    await websocket.send_json({"type": "error", "status": answer.status, "detail": answer.detail})
    return answer
