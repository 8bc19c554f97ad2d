"""The FastAPI application: `create_app(settings)`, `run(settings)`, `serve_main(argv)`.

The lifespan loads the data directory, builds the demo volume and starts the
render thread (which creates the renderer, and so the GL context, on
itself); it fails start-up with the renderer's error when no GL context can
be made, rather than serving a service that cannot render.
"""

from __future__ import annotations

import argparse
import logging
import sys
from contextlib import asynccontextmanager
from pathlib import Path

import anyio
from fastapi import Depends, FastAPI
from fastapi.middleware.cors import CORSMiddleware

from .. import __version__
from . import errors, openapi
from .openapi import route_table  # noqa: F401 - the tests walk it
from .deps import AppState, require_api_key
from .frames import DEGRADED_HEADER, StreamSlots
from .dicomweb import PACS_AUTH_HEADER, Dicomweb, SourceConfigError
from .logmask import AccessLogMask, query_kinds
from .metrics import Metrics
from .middleware import REPLICA_HEADER, BodyLimit, ReplicaHeader
from .routes import dicomweb, export, meta, render, segmentations as segmentation_routes, slices, viewer, volumes
from .settings import Settings, get_settings, renderer_config
from .segmentations import SegmentationStore
from .store import VolumeStore
from .frames import DEGRADED_HEADER
from .worker import RenderWorker, WorkerStopped

log = logging.getLogger("voxlight.service")

DESCRIPTION = """Direct volume rendering of CT and MR with local ambient occlusion, global
shadows and first-order scattering, refined progressively.  Every frame answers
with `X-Refinement-Step`, `X-Refinement-Total`, `X-Converged` and `Server-Timing`;
repeat a request (or use `/stream`) until `X-Converged: true`.  With an API key
configured, send `Authorization: Bearer <key>` (or `?api_key=`); a browser signs in
once at `POST /session` for an HttpOnly session cookie."""


def renderer_factory(settings: Settings):
    """The one place the service reaches the GPU code: a callable that makes the renderer
    (on the render thread, which then owns its GL context)."""
    config = renderer_config(settings)

    def make():
        from ..gpu.renderer import Renderer

        return Renderer(config)

    if settings.render_process:
        from .render_process import RendererProcess

        return lambda: RendererProcess("voxlight.gpu.renderer:Renderer", config)
    return make


def _load_demo(store: VolumeStore) -> None:
    try:
        from ..demo import demo_volume
    except ImportError as exc:
        log.warning("demo volume unavailable: %s", exc)
        return
    store.add_demo(demo_volume())


@asynccontextmanager
async def lifespan(app: FastAPI):
    state: AppState = app.state.voxlight
    mask = AccessLogMask(query_kinds(app.openapi()))  # one masking rule: service/logmask.py
    for name in ("uvicorn.access", "uvicorn.error"):  # the WebSocket lines go to uvicorn.error
        logging.getLogger(name).addFilter(mask)
    s = state.settings
    await anyio.to_thread.run_sync(state.store.load_all)
    if s.demo:
        await anyio.to_thread.run_sync(_load_demo, state.store)
    await anyio.to_thread.run_sync(state.worker.start)
    if state.worker.error:
        raise RuntimeError(f"voxlight cannot render: {state.worker.error}")
    state.loaded = True
    log.info("voxlight ready: %d volume(s), data in %s, queue %d", len(state.store.list()), s.data_dir, s.queue_size)
    try:
        yield
    finally:
        await anyio.to_thread.run_sync(state.dicomweb.shutdown)
        await anyio.to_thread.run_sync(state.worker.stop)


def create_app(settings: Settings | None = None, make_renderer=None) -> FastAPI:
    """The application; `make_renderer` (a callable returning a `voxlight.renderer.Renderer`)
    replaces the GPU renderer, e.g. with the tests' numpy stand-in."""
    settings = settings or get_settings()
    metrics = Metrics()
    from .frames import encoder

    worker = RenderWorker(make_renderer or renderer_factory(settings), queue_size=settings.queue_size,
                          background_size=settings.max_streams,
                          idle_refine=settings.idle_refine, idle_budget_ms=settings.idle_budget_ms,
                          refine_share_under_load=settings.refine_share_under_load,
                          interactive_frame_ms=settings.interactive_frame_ms, encoder=encoder())
    metrics.bind(worker)

    def release(volume_id: str) -> None:  # deleted here or by another replica
        segmentations.forget_volume(volume_id)  # their files went with the volume's directory
        try:
            worker.forget_volume(volume_id)
        except WorkerStopped:
            pass  # nothing is on the GPU then

    store = VolumeStore(settings.data_dir, max_voxels=settings.max_voxels,
                        max_extracted_bytes=settings.max_extracted_bytes, on_removed=release,
                        ingest_timeout_s=settings.ingest_timeout_s)
    segmentations = SegmentationStore(settings.data_dir, max_voxels=settings.max_voxels,
                                      ingest_timeout_s=settings.ingest_timeout_s)
    pacs = Dicomweb(settings, store, metrics)  # a wrong source configuration stops start-up here

    # The API description and its pages need the key like every route but the probes
    # (README): they are served by meta.docs_router, behind the key, not by FastAPI itself.
    app = FastAPI(title="voxlight", version=__version__, description=DESCRIPTION, lifespan=lifespan,
                  docs_url=None, redoc_url=None, openapi_url=None)
    app.state.voxlight = AppState(settings, store, worker, metrics, pacs,
                                  StreamSlots(settings.max_streams, settings.max_streams_per_client),
                                  segmentations=segmentations)

    app.add_middleware(openapi.MethodNotAllowed, routes=lambda: route_table(app))
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "DELETE", "OPTIONS"],
                           allow_headers=["Authorization", "Content-Type", PACS_AUTH_HEADER, "Idempotency-Key"],
                           expose_headers=["X-Refinement-Step", "X-Refinement-Total", "X-Refinement-Averaged",
                                           "X-Refinement-Averaged-Total", "X-Converged",
                                           "Server-Timing", "Retry-After", DEGRADED_HEADER, REPLICA_HEADER,
                                           slices.SLICE_HEADER])
    app.add_middleware(BodyLimit, limit_for=settings.body_limit)
    if settings.replica_header:
        app.add_middleware(ReplicaHeader, replica=settings.replica_name)

    auth = [Depends(require_api_key)]
    app.include_router(meta.health_router)
    app.include_router(meta.router, dependencies=auth)
    app.include_router(meta.docs_router, dependencies=auth)
    app.include_router(volumes.router, dependencies=auth)
    app.include_router(segmentation_routes.router, dependencies=auth)
    app.include_router(render.router, dependencies=auth)  # the WebSocket checks key_ok itself
    app.include_router(slices.router, dependencies=auth)
    app.include_router(export.router, dependencies=auth)
    app.include_router(dicomweb.router, dependencies=auth)

    # the 500 answer is made outside the middleware stack, so it carries the replica header itself
    errors.install(app, {REPLICA_HEADER: settings.replica_name} if settings.replica_header else {})
    app.include_router(viewer.router)  # public: the page and its files hold no data
    app.include_router(viewer.session_router)  # public: where a browser signs in
    openapi.install(app, settings)
    return app


def run(settings: Settings | None = None, make_renderer=None, **overrides) -> None:
    """Serve until interrupted (blocking). `overrides` replace settings fields; `make_renderer`
    as for create_app."""
    import uvicorn

    settings = settings or get_settings()
    if overrides:
        settings = settings.model_copy(update={k: v for k, v in overrides.items() if v is not None})
    logging.basicConfig(level=settings.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    app = create_app(settings, make_renderer)
    # One process, one GL context: never several workers.  A client's address comes from
    # X-Forwarded-For only on a connection from the router (VOXLIGHT_TRUSTED_PROXIES).
    uvicorn.run(app, host=settings.host, port=settings.port, log_level=settings.log_level,
                ws="websockets-sansio" if _has_ws_sansio() else "auto",
                proxy_headers=bool(settings.trusted_proxies),
                forwarded_allow_ips=",".join(settings.trusted_proxies) or None)


def _has_ws_sansio() -> bool:
    try:
        from uvicorn.protocols.websockets import websockets_sansio_impl  # noqa: F401
        return True
    except Exception:  # noqa: BLE001
        return False


def build_parser(parser: argparse.ArgumentParser | None = None) -> argparse.ArgumentParser:
    p = parser or argparse.ArgumentParser(prog="voxlight serve",
                                          description="Serve volume renderings over HTTP (settings also "
                                                      "from VOXLIGHT_* environment variables)")
    p.add_argument("--host", help="address to bind (VOXLIGHT_HOST, default 127.0.0.1)")
    p.add_argument("--port", type=int, help="port (VOXLIGHT_PORT, default 8000)")
    p.add_argument("--data-dir", type=Path, help="uploaded volumes (VOXLIGHT_DATA_DIR, default "
                   "$XDG_DATA_HOME/voxlight or ~/.local/share/voxlight)")
    p.add_argument("--queue-size", type=int, help="render queue bound (VOXLIGHT_QUEUE_SIZE)")
    p.add_argument("--gl-backend", help="OpenGL context backend, e.g. egl (VOXLIGHT_GL_BACKEND)")
    p.add_argument("--no-demo", action="store_true", help="do not offer the built-in demo volume")
    return p


def serve_main(argv: list[str] | None = None, args: argparse.Namespace | None = None,
               make_renderer=None) -> int:
    """`voxlight serve [--host H] [--port P] [--data-dir D] ...`; returns an exit code.
    `make_renderer` as for create_app (tests/fake_serve.py passes the tests' stand-in)."""
    if args is None:
        args = build_parser().parse_args(argv)
    overrides = {"host": args.host, "port": args.port, "data_dir": args.data_dir,
                 "queue_size": args.queue_size, "gl_backend": args.gl_backend}
    if getattr(args, "no_demo", False):
        overrides["demo"] = False
    try:
        run(make_renderer=make_renderer, **overrides)
    except SourceConfigError as exc:  # the operator's DICOMweb sources: say what is wrong, no traceback
        print(f"voxlight serve: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # python -m voxlight.service.app
    raise SystemExit(serve_main())
