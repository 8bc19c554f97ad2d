"""/presets, /modes, /formats, /healthz, /readyz, /metrics, /stats, and the API description
(/openapi.json, /docs, /redoc: behind the API key like the rest, README)."""

from __future__ import annotations

import os

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from prometheus_client import CONTENT_TYPE_LATEST

from ... import __version__
from ..deps import SettingsDep, StateDep

router = APIRouter(tags=["service"])


@router.get("/presets", summary="Transfer function presets (3D Slicer's)")
async def presets() -> list[dict]:
    from ... import transfer

    from ...modes import mode_for_preset

    out = []
    for name in transfer.preset_names():
        tf = transfer.preset(name)
        out.append({"name": name, "range": list(tf.value_range), "points": len(tf.points),
                    "mode": mode_for_preset(name)})  # the mode it is made for (null: any)
    return out


@router.get("/modes", summary="Shading modes (the `mode` parameter), in the viewer's order")
async def modes() -> list[dict]:
    from ...modes import MODES

    return [m.describe() for m in MODES.values()]


@router.get("/formats", summary="Volume file formats an upload (POST /volumes) may be")
async def upload_formats() -> list[dict]:
    from ...io import formats

    return formats.describe()


@router.get("/presets/{name}", summary="One preset's control points")
async def preset(name: str) -> dict:
    from ... import transfer

    try:
        return transfer.preset(name).to_json()
    except transfer.TransferFunctionError as exc:
        return JSONResponse({"detail": str(exc)}, status_code=404)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(state: StateDep) -> Response:
    return Response(state.metrics.render(), media_type=CONTENT_TYPE_LATEST)


@router.get("/stats", summary="Renderer statistics (GPU memory, illumination cache) as JSON")
async def stats(state: StateDep) -> dict:
    return {"renderer": state.worker.stats(), "jobs": dict(state.worker.counts),
            "queue_depth": state.worker.depth, "queue_size": state.worker.queue_size}


health_router = APIRouter(tags=["service"])


@health_router.get("/healthz", summary="Liveness; names the replica and its process (never needs the API key)")
async def healthz(settings: SettingsDep) -> dict:
    return {"status": "ok", "replica": settings.replica_name, "pid": os.getpid(), "version": __version__}


# Kubernetes probes and load balancers send no key, so neither health route needs one.
@health_router.get("/readyz", summary="Ready: volumes loaded and the render thread up (never needs the API key)")
async def readyz(state: StateDep) -> JSONResponse:
    w = state.worker
    body = {"ready": bool(state.loaded and w.ready), "volumes": len(state.store.list()),
            "queue_depth": w.depth, "queue_size": w.queue_size}
    if w.error:
        body["detail"] = f"renderer unavailable: {w.error}"
    elif w.lost:
        body["detail"] = f"renderer restarting: {w.lost}"
    elif not body["ready"]:
        body["detail"] = "starting"
    body.update(state.dicomweb.readiness())  # a wedged PACS degrades the service, it stays ready
    return JSONResponse(body, status_code=200 if body["ready"] else 503)


docs_router = APIRouter(include_in_schema=False)


def _with_key(request: Request, url: str) -> str:
    """The description's URL for the doc pages' own fetch, with the ?api_key= they came with."""
    key = request.query_params.get("api_key")
    if not key:
        return url
    from urllib.parse import urlencode

    return f"{url}?{urlencode({'api_key': key})}"


@docs_router.get("/openapi.json")
async def openapi(request: Request) -> JSONResponse:
    return JSONResponse(request.app.openapi())


@docs_router.get("/docs")
async def swagger(request: Request) -> HTMLResponse:
    return get_swagger_ui_html(openapi_url=_with_key(request, "openapi.json"), title="voxlight API")


@docs_router.get("/redoc")
async def redoc(request: Request) -> HTMLResponse:
    return get_redoc_html(openapi_url=_with_key(request, "openapi.json"), title="voxlight API")
