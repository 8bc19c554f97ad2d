"""How errors become answers: every client error a JSON {"detail": ...} with its
4xx, the render path's QueueFull / Superseded / VolumeGone / WorkerStopped as 503 / 409 / 410 / 503,
a DICOMweb source's fault (DicomwebError) with the status it carries, and
anything else a 500 that names only the exception type (the log has the rest).
There is deliberately no catch-all for ValueError: a bug must not look like a
client error; the request's own checks raise ParameterError."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from .dicomweb import DicomwebError
from ..renderer import GpuFault, ShaderError
from .frames import ClientGone
from .schemas import ParameterError
from .worker import QueueFull, Superseded, VolumeGone, WorkerStopped

log = logging.getLogger("voxlight.service")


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
    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError):
        return JSONResponse({"detail": validation_detail(exc.errors())}, status_code=422)

    @app.exception_handler(ParameterError)
    async def _bad_param(request: Request, exc: ParameterError):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(QueueFull)
    async def _full(request: Request, exc: QueueFull):
        return JSONResponse({"detail": f"{exc}; retry shortly"}, status_code=503, headers={"Retry-After": "1"})

    @app.exception_handler(DicomwebError)
    async def _dicomweb(request: Request, exc: DicomwebError):
        headers = {"Retry-After": str(exc.retry_after)} if exc.retry_after else None
        if exc.status == 401:
            headers = {**(headers or {}), "WWW-Authenticate": 'Bearer realm="pacs"'}  # not voxlight's own key
        return JSONResponse({"detail": exc.detail}, status_code=exc.status, headers=headers)

    @app.exception_handler(Superseded)
    async def _superseded(request: Request, exc: Superseded):
        return JSONResponse({"detail": str(exc)}, status_code=409)

    @app.exception_handler(ClientGone)
    async def _client_gone(request: Request, exc: ClientGone):  # nobody reads it: for the access log
        return JSONResponse({"detail": "the client closed the request before its frame started"},
                            status_code=499)

    @app.exception_handler(VolumeGone)
    async def _gone(request: Request, exc: VolumeGone):
        return JSONResponse({"detail": str(exc)}, status_code=410)

    @app.exception_handler(GpuFault)
    async def _gpu(request: Request, exc: GpuFault):
        # This frame failed on the GPU; the service goes on (after RendererLost with a new renderer).
        log.error("GPU fault on %s: %s: %s", request.url.path, type(exc).__name__, exc)
        if isinstance(exc, ShaderError):
            return JSONResponse({"detail": f"the GPU could not build a shader program ({type(exc).__name__}); "
                                           f"see the service log"}, status_code=500)
        return JSONResponse({"detail": f"GPU fault: {exc}"}, status_code=503, headers={"Retry-After": "2"})

    @app.exception_handler(WorkerStopped)
    async def _stopped(request: Request, exc: WorkerStopped):
        return JSONResponse({"detail": str(exc)}, status_code=503, headers={"Retry-After": "5"})

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception):
        log.error("internal error on %s %s: %s", request.method, request.url.path, type(exc).__name__,
                  exc_info=exc)
        return JSONResponse({"detail": f"internal error ({type(exc).__name__}); see the service log"},
                            status_code=500, headers=internal_error_headers or {})
