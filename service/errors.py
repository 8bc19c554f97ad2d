"""How errors become answers, in one place (`answer_for`) for HTTP and the viewer socket: every
client error a JSON {"detail": ...} with its 4xx, the render path's QueueFull / Superseded /
VolumeGone / WorkerStopped as 503 / 409 / 410 / 503, a DICOMweb source's fault (DicomwebError) with
the status it carries, a GPU fault 503 (a shader that does not build 500), and anything else a 500
that names only the exception type (the log has the rest).
There is deliberately no catch-all for ValueError: a bug must not look like a
client error; the request's own checks raise ParameterError."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from .dicomweb import DicomwebError
from ..renderer import GpuFault, ShaderError
from .frames import ClientGone
from .schemas import ParameterError
from .segmentations import UnknownSegmentation
from .worker import QueueFull, Superseded, VolumeGone, WorkerStopped

log = logging.getLogger("voxlight.service")


@dataclass(frozen=True)
class Answer:
    """What a client is told about a request that failed: an HTTP status, its detail and headers."""

    status: int
    detail: str
    headers: dict[str, str] | None = None


_ANSWERS: dict[type, Callable[[Exception, str], Answer]] = {}
"""Exception type -> its answer; anything not listed (nor a subclass) is a bug, answered 500."""


def _answers(*kinds: type):
    def register(fn):
        _ANSWERS.update(dict.fromkeys(kinds, fn))
        return fn
    return register


@_answers(RequestValidationError)
def _invalid(exc, where):
    return Answer(422, validation_detail(exc.errors()))


@_answers(ParameterError)
def _bad_param(exc, where):
    return Answer(422, str(exc))


@_answers(QueueFull)
def _full(exc, where):
    return Answer(503, f"{exc}; retry shortly", {"Retry-After": "1"})


@_answers(DicomwebError)
def _dicomweb(exc, where):
    headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after else None
    if exc.status == 401:
        headers = {**(headers or {}), "WWW-Authenticate": 'Bearer realm="pacs"'}  # not voxlight's own key
    return Answer(exc.status, exc.detail, headers)


@_answers(UnknownSegmentation)
def _unknown_segmentation(exc, where):
    return Answer(404, str(exc))


@_answers(Superseded)
def _superseded(exc, where):
    return Answer(409, str(exc))


@_answers(ClientGone)
def _client_gone(exc, where):  # nobody reads it: for the access log
    return Answer(499, "the client closed the request before its frame started")


@_answers(VolumeGone)
def _gone(exc, where):
    return Answer(410, str(exc))


@_answers(GpuFault)
def _gpu(exc, where):
    # This frame failed on the GPU; the service goes on (after RendererLost with a new renderer).
    log.error("GPU fault on %s: %s: %s", where, type(exc).__name__, exc)
    if isinstance(exc, ShaderError):
        return Answer(500, f"the GPU could not build a shader program ({type(exc).__name__}); see the service log")
    return Answer(503, f"GPU fault: {exc}", {"Retry-After": "2"})


@_answers(WorkerStopped)
def _stopped(exc, where):
    return Answer(503, str(exc), {"Retry-After": "5"})


def answer_for(exc: BaseException, where: str) -> Answer:
    """The answer to `exc`, raised while serving `where` (a request's method and path, or the viewer
    socket), for HTTP and the socket alike; GPU faults and internal errors are logged here."""
    for kind in type(exc).__mro__:
        if kind in _ANSWERS:
            return _ANSWERS[kind](exc, where)
    log.error("internal error on %s: %s", where, type(exc).__name__, exc_info=exc)
    return Answer(500, f"internal error ({type(exc).__name__}); see the service log")


def validation_detail(errors) -> str:
    parts = []
    for e in errors:
        loc = [str(p) for p in e.get("loc", ()) if p not in ("query", "body", "path")]
        where = ".".join(loc) or "request"
        got = e.get("input")
        suffix = "" if isinstance(got, (dict, list)) or got is None else f" (got {str(got)[:60]!r})"
        parts.append(f"{where}: {e.get('msg', 'invalid')}{suffix}")
    return "; ".join(parts)


def install(app: FastAPI, internal_error_headers: dict[str, str] | None = None) -> None:
    """Every failed request answered through `answer_for`.  What no other handler takes is answered
    outside the middleware (Starlette's handler of last resort), so those answers get
    `internal_error_headers` (which replica answered) here."""
    def handler(extra_headers: dict[str, str] | None):
        async def answer(request: Request, exc: Exception):
            a = answer_for(exc, f"{request.method} {request.url.path}")
            headers = {**extra_headers, **(a.headers or {})} if extra_headers else a.headers
            return JSONResponse({"detail": a.detail}, status_code=a.status, headers=headers)
        return answer

    for kind in _ANSWERS:
        app.add_exception_handler(kind, handler(None))
    app.add_exception_handler(Exception, handler(internal_error_headers or {}))
