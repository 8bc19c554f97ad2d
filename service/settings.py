"""Service settings from the environment (prefix ``VOXLIGHT_``): every knob of the
service and its renderer, validated, and listed in docs/settings.md (generated
from this class: ``python -m voxlight.service.settings > docs/settings.md``;
tests/test_settings.py fails when it is stale).

`get_settings()` is cached; tests build a `Settings(...)` and hand it to
`create_app(settings)`.  `renderer_config()` turns them into the renderer's
configuration (the GPU code reads no environment variables).
"""

from __future__ import annotations

import os
import socket
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from ..config import MAX_AVERAGED_FRAMES, RendererConfig
from ..illumination_store import STORE_DIR
from ..request import MAX_IMAGE_SIZE

_DEFAULT_RENDERER = RendererConfig()
DATA_DIR_SHOWN = "$XDG_DATA_HOME/voxlight (else ~/.local/share/voxlight)"


def default_data_dir() -> Path:
    """The per-user data directory of the XDG base directory specification."""
    base = os.environ.get("XDG_DATA_HOME") or ""
    return (Path(base) if os.path.isabs(base) else Path.home() / ".local" / "share") / "voxlight"


# The largest study the defaults take: a 512 x 512 x 2048 CT (whole-body angiography, a 0.6 mm run-off;
# 1 GiB of int16 voxels).  The upload, body and zip limits follow from it.
MAX_VOXELS_DEFAULT = 512 * 512 * 2048
MULTIPART_FRAMING_BYTES = 65536
UPLOAD_PATH = "/volumes"  # the one route that takes an upload's body


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VOXLIGHT_", extra="ignore")

    # --- service
    host: str = Field("127.0.0.1", description="address to bind")
    port: int = Field(8000, ge=0, le=65535, description="port to listen on")
    data_dir: Path = Field(default_factory=default_data_dir, json_schema_extra={"shown": DATA_DIR_SHOWN},
                           description="uploaded volumes live in data_dir/<id>/ (volume.npy + meta.json); the "
                                       "default is per user and outside any checkout, the same for every way of "
                                       "starting the service, so scans are never committed by accident")
    api_key: str | None = Field(None, description="when set, every route but /healthz, /readyz, the viewer page "
                                                  "and /session needs `Authorization: Bearer <key>`, the viewer's "
                                                  "session cookie, or ?api_key=")
    session_lifetime_s: float = Field(8 * 3600.0, gt=0, le=30 * 86400,
                                      description="how long a browser stays signed in after giving the API key "
                                                  "once (the viewer's session cookie)")
    cors_origins: Annotated[list[str], NoDecode] = Field(
        [], description="comma-separated origins allowed to call the API from a browser")
    demo: bool = Field(True, description="offer the embedded demo volume under the id `demo`")
    replica: str | None = Field(None, description="how this replica names itself in X-Voxlight-Replica and "
                                                  "/healthz: its address, host:port (default: host and port, "
                                                  "or this machine's name and the port when bound to every "
                                                  "address)")
    replica_header: bool = Field(True, description="send X-Voxlight-Replica on every response (off: hide "
                                                   "which replica answered)")
    log_level: str = Field("info", pattern=r"^(?i:critical|error|warning|info|debug|trace)$",
                           description="log level of the service and uvicorn")
    # --- uploads
    max_upload_bytes: int = Field(MAX_VOXELS_DEFAULT * 4, gt=0,
                                  description="largest upload accepted (413 beyond); the default takes a "
                                              "float32 file at the voxel limit, or its DICOM series")
    max_body_bytes: int = Field(1 << 20, gt=0, description="largest request body other than an upload (a POST "
                                                          "render's JSON, inline TF included): 413 beyond, before "
                                                          "reading past it")
    ingest_timeout_s: float = Field(300.0, gt=0, description="an upload that takes longer than this to unpack and "
                                                             "read is refused (413)")
    max_extracted_bytes: int = Field(4 << 30, gt=0, description="limit on the uncompressed size of an uploaded zip")
    max_voxels: int = Field(MAX_VOXELS_DEFAULT, gt=0,
                            description="largest volume accepted, in voxels (the default: a 512 x 512 x 2048 "
                                        "study; see Memory below for what a volume costs)")
    # --- frames and the render thread
    queue_size: int = Field(8, ge=1, description="render jobs waiting for the render thread; beyond that: "
                                                 "503 + Retry-After")
    max_image_size: int = Field(2048, ge=512, le=MAX_IMAGE_SIZE,
                                description=f"largest frame edge in pixels a request may ask for (at least "
                                            f"the default frame's 512; the ray caster's own limit is "
                                            f"{MAX_IMAGE_SIZE})")
    max_stream_frames: int = Field(512, ge=1, description="frames of one /stream response at most")
    max_turntable_pixels: int = Field(24 * 256 * 256, ge=4 * 16 * 16,
                                      description="pixels of one turntable in all (frames x width x height; the "
                                                  "default: 24 converged frames of 256 x 256, about 40 s of lao "
                                                  "on llvmpipe); beyond that: 422")
    max_streams: int = Field(8, ge=1, description="open /stream responses and viewer WebSockets together at most "
                                                  "(429, or the socket closed with 1013, beyond)")
    max_streams_per_client: int = Field(2, ge=1, description="open streams and sockets of one client address "
                                                             "(behind the router: the address the router saw, "
                                                             "see VOXLIGHT_TRUSTED_PROXIES)")
    trusted_proxies: Annotated[list[str], NoDecode] = Field(
        [], description="comma-separated addresses or networks (CIDR) of the router in front of this replica: "
                        "only a connection from one of them has its client address taken from X-Forwarded-For "
                        "(the per-client stream limit, the access log); empty: the peer's address, always")
    max_ray_samples: float = Field(float(1 << 32), gt=0,
                                   description="ray samples one frame may take (width x height x steps along the "
                                               "volume's diagonal): a frame over it is rendered with fewer "
                                               "samples_per_voxel and says so in X-Voxlight-Degraded (422 when "
                                               "even the coarsest sampling is over)")
    max_refine_ms: float = Field(15000.0, gt=0,
                                 description="refinement time one frame may take (converge=true, steps): no "
                                             "step starts after it; the frame says so in X-Voxlight-Degraded "
                                             "and the next request goes on")
    frame_budget_ms: float = Field(250.0, gt=0, description="refinement time budget of one requested frame")
    refine_share_under_load: float = Field(
        0.25, ge=0, le=1, description="while frames wait, refinement steps may take at most this share of the "
                                      "render thread's recent time (the other frames render from cached "
                                      "illumination; 1: no limit)")
    interactive_frame_ms: float = Field(
        40.0, ge=0, description="frame-time target of drag frames (interactive=true) while other frames wait: "
                                "such a frame is rendered with fewer rays (down to half its width and height) "
                                "and upsampled to its size to keep its ray casting within this; stills are "
                                "always full (0: never lower)")
    idle_refine: bool = Field(True, description="refine the most recently used illumination state while no "
                                                "request waits")
    idle_budget_ms: float = Field(50.0, gt=0, description="length of one idle refinement slice (a new request "
                                                          "waits at most about this long)")
    render_process: bool = Field(True, description="keep the GL context in a process of its own, so the HTTP "
                                                   "side answers while frames render (moderngl holds the GIL "
                                                   "during GL calls) and a GPU crash takes only that process "
                                                   "(a new one starts); off: a thread of the service's process")
    # --- the renderer (voxlight.config.RendererConfig)
    gpu_memory_budget: int = Field(_DEFAULT_RENDERER.memory_budget_bytes, gt=0,
                                   description="bytes of GPU memory for everything the renderer allocates "
                                               "(volumes, per-TF tables and volumes, gradients, illumination "
                                               "states, baked light): after each frame the least recently used "
                                               "parts go, never that frame's")
    gl_backend: str = Field(_DEFAULT_RENDERER.gl_backend, min_length=1,
                            description="moderngl/glcontext backend: egl (Mesa llvmpipe without a GPU, the "
                                        "NVIDIA driver with one) or default")
    egl_device: int | None = Field(None, ge=0, description="EGL device index (unset: the default device)")
    illumination_voxels: int | None = Field(
        None, gt=0, description="illumination voxels stored at full resolution before blocks are coarsened "
                                "(unset: 2^19 on a software rasteriser, 2^28 on a GPU)")
    bake_illumination: bool = Field(_DEFAULT_RENDERER.bake_illumination,
                                    description="bake a mode's light into one atlas / a pre-lit volume (off: "
                                                "per-sample lookups, for comparisons)")
    prelit_max_bytes: int = Field(_DEFAULT_RENDERER.prelit_max_bytes, ge=0,
                                  description="GPU bytes of the largest pre-lit volume baked (4 bytes a voxel; a larger "
                                              "volume's frames read the illumination terms)")
    illumination_store_bytes: int = Field(_DEFAULT_RENDERER.illumination_store_bytes, ge=0,
                                          description="disk bytes of converged illumination states kept in the "
                                                      "data directory (.illumination/, shared by the replicas: a "
                                                      "restarted replica or one taking over a volume answers from "
                                                      "them); least recently used removed first; 0: none kept")
    raycast_local_size: str = Field("x".join(map(str, _DEFAULT_RENDERER.raycast_local_size)),
                                    pattern=r"^\d{1,2}x\d{1,2}$",
                                    description="ray caster work-group shape WxH (8x8 measured best on llvmpipe)")
    dispatch_band_rows: int = Field(_DEFAULT_RENDERER.dispatch_band_rows, ge=1, le=4096,
                                    description="a frame is dispatched in bands of this many rows, so the "
                                                "event loop can answer requests while it renders")
    lao_directions_per_step: int = Field(_DEFAULT_RENDERER.lao_directions_per_step, ge=1, le=256,
                                         description="LAO directions of a refinement step without a time budget")
    scatter_directions_per_step: int = Field(_DEFAULT_RENDERER.scatter_directions_per_step, ge=1, le=256,
                                             description="in-scattering directions of a refinement step")
    averaged_frames: int = Field(_DEFAULT_RENDERER.averaged_frames, ge=1, le=MAX_AVERAGED_FRAMES,
                                 description="jittered passes (each with its own seed and sub-pixel offset) "
                                             "whose mean is a still view's converged frame, cast once its "
                                             "illumination has converged: one with each refined frame, the "
                                             "rest in idle time (converge=true: all); they count in "
                                             "X-Refinement-Step/Total (1: one pass, no averaging)")
    # --- DICOMweb sources (service/dicomweb/; the README's "From a PACS")
    dicomweb_sources: str | None = Field(
        None, description='JSON object: source name -> {"url": base URL of the DICOMweb root, "auth": one of '
                          '"none", "basic" (with "user_env"/"password_env": environment variables holding '
                          'them), "bearer" (with "token_env"), "passthrough" (the caller\'s own credentials '
                          'are forwarded)}')
    dicomweb_sources_file: Path | None = Field(
        None, description="a JSON file holding the same object (merged with VOXLIGHT_DICOMWEB_SOURCES; a name "
                          "may be defined once)")
    dicomweb_parallel: int = Field(8, ge=1, le=64, description="instances retrieved at once from one source "
                                                               "during a fetch")
    dicomweb_timeout_s: float = Field(30.0, gt=0, description="bound on one request to a PACS: a search or "
                                                              "access check as a whole, each read of a fetch (a "
                                                              "slower answer is a 504)")
    dicomweb_fetches_per_source: int = Field(4, ge=1, le=64,
                                             description="series fetches from one source at once (each with "
                                                         "VOXLIGHT_DICOMWEB_PARALLEL requests); more wait "
                                                         "(state `fetching`, phase `queued`) within their "
                                                         "VOXLIGHT_DICOMWEB_FETCH_TIMEOUT_S")
    dicomweb_source_concurrency: int = Field(8, ge=1, le=256,
                                             description="searches and access checks in progress to one source "
                                                         "at once; more wait for a slot up to "
                                                         "VOXLIGHT_DICOMWEB_TIMEOUT_S, then 503")
    dicomweb_max_qido_bytes: int = Field(16 << 20, gt=0, description="largest answer of a PACS to a search "
                                                                     "(502 beyond, before reading past it)")
    dicomweb_max_metadata_bytes: int = Field(128 << 20, gt=0,
                                             description="largest series metadata answer of a PACS (413 beyond, "
                                                         "before reading past it)")
    dicomweb_fetch_timeout_s: float = Field(900.0, gt=0, description="bound on a whole series fetch, its "
                                                                     "metadata included (504 beyond)")
    dicomweb_open_wait_s: float = Field(2.0, ge=0, le=120, description="how long POST /dicomweb/... waits for "
                                                                       "the fetch before answering 202 (?wait= "
                                                                       "overrides)")
    dicomweb_auth_cache_s: float = Field(60.0, ge=0, description="how long a PACS's answer to a passthrough "
                                                                 "access check is reused")

    @property
    def max_request_bytes(self) -> int:
        """The largest request body: an upload of max_upload_bytes and its multipart framing
        (the router in deploy/ refuses larger ones itself)."""
        return self.max_upload_bytes + MULTIPART_FRAMING_BYTES

    def body_limit(self, scope) -> tuple[int, str]:
        """The body limit of a request (middleware.BodyLimit) and how a 413 states it: an
        upload's (POST /volumes) max_request_bytes, every other request's max_body_bytes
        (the router in deploy/ applies the same two)."""
        if scope.get("path") == UPLOAD_PATH:
            return self.max_request_bytes, f"the upload limit of {self.max_upload_bytes} bytes"
        return self.max_body_bytes, f"the limit of {self.max_body_bytes} bytes"

    @property
    def replica_name(self) -> str:
        if self.replica:
            return self.replica
        host = socket.gethostname() if self.host in ("0.0.0.0", "::", "") else self.host
        return f"{host}:{self.port}"

    @field_validator("cors_origins", "trusted_proxies", mode="before")
    @classmethod
    def _split_origins(cls, v):
        if isinstance(v, str):
            return [o.strip() for o in v.split(",") if o.strip()]
        return v

    @field_validator("trusted_proxies")
    @classmethod
    def _networks(cls, v):
        import ipaddress

        for item in v:
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(f"{item!r} is not an IP address or CIDR network") from None
        return v

    @field_validator("api_key", "egl_device", "illumination_voxels", "replica", "dicomweb_sources",
                     "dicomweb_sources_file", mode="before")
    @classmethod
    def _empty_is_none(cls, v):
        return None if v == "" else v


def renderer_config(settings: Settings) -> RendererConfig:
    """The renderer's configuration from the settings."""
    w, h = (int(v) for v in settings.raycast_local_size.split("x"))
    return RendererConfig(
        memory_budget_bytes=settings.gpu_memory_budget, gl_backend=settings.gl_backend,
        egl_device=settings.egl_device, illumination_voxels=settings.illumination_voxels,
        bake_illumination=settings.bake_illumination, prelit_max_bytes=settings.prelit_max_bytes,
        raycast_local_size=(w, h), dispatch_band_rows=settings.dispatch_band_rows,
        lao_directions_per_step=settings.lao_directions_per_step,
        scatter_directions_per_step=settings.scatter_directions_per_step,
        averaged_frames=settings.averaged_frames,
        illumination_store_dir=(str(Path(settings.data_dir) / STORE_DIR) if settings.illumination_store_bytes
                                else None),
        illumination_store_bytes=settings.illumination_store_bytes)


@lru_cache
def get_settings() -> Settings:
    return Settings()


def reference() -> str:
    """docs/settings.md: every setting, its variable, default and meaning."""
    lines = ["# Settings", "",
             "Every setting of `voxlight serve` (and of the renderer that `voxlight render` starts) comes from",
             "an environment variable `VOXLIGHT_<NAME>`; an invalid value stops start-up with a message naming",
             "it. Generated from `service/settings.py` by `python -m voxlight.service.settings`.", "",
             "| variable | default | meaning |", "|---|---|---|"]
    for name, f in Settings.model_fields.items():
        default = f.default
        shown = (f.json_schema_extra or {}).get("shown") or ("unset" if default is None else ", ".join(
            default) or "empty" if isinstance(default, list) else str(default))
        lines.append(f"| `VOXLIGHT_{name.upper()}` | `{shown}` | {f.description} |")
    return "\n".join(lines + [""] + memory_note()) + "\n"


def memory_note() -> list[str]:
    """The "Memory" section of docs/settings.md: what the limits cost, from the defaults."""
    gib = 1 << 30
    voxels, budget, upload = (Settings.model_fields[name].default
                              for name in ("max_voxels", "gpu_memory_budget", "max_upload_bytes"))
    return [
        "## Memory",
        "",
        "What a volume costs follows from `VOXLIGHT_MAX_VOXELS` (N voxels) and `VOXLIGHT_GPU_MEMORY_BUDGET`:",
        "",
        "- **upload**: the file in the data directory's work space (at most `VOXLIGHT_MAX_UPLOAD_BYTES`,",
        "  a zip's members at most `VOXLIGHT_MAX_EXTRACTED_BYTES` more), then `volume.npy`: 2 bytes a voxel",
        "  (int16; 4 for float data);",
        "- **service process**: the voxels of every volume in use, 2 bytes a voxel (4 for float): a stored",
        "  volume's `volume.npy` is mapped (page cache, shared with the render process), a fetched series",
        "  is held in shared memory; about twice the voxels while a file is read and converted;",
        "- **render process**: reads the same mapping or shared memory (no copy of its own; a volume",
        "  stored at a coarser level is a copy at that level's size) and, on a software rasteriser",
        "  (Mesa llvmpipe), every GPU texture in its own memory: at most",
        "  about `VOXLIGHT_GPU_MEMORY_BUDGET` (a large volume's textures are stored at the coarser levels",
        "  that fit it, BENCHMARKS.md \"Large volumes\"), more only while one frame alone needs more.",
        "",
        f"At the defaults (N = {voxels} = 512 x 512 x 2048, a {budget / gib:g} GiB budget) the largest int16 "
        f"study is {2 * voxels / gib:g} GiB of voxels shared by the service and the render process, "
        f"plus the render process's {budget / gib:g} GiB of textures: about {(2 * voxels + budget) / gib:g} GiB "
        f"besides the "
        f"processes' own (about 0.3 GiB each). On a smaller machine lower `VOXLIGHT_MAX_VOXELS` and "
        f"`VOXLIGHT_GPU_MEMORY_BUDGET`; the upload limit ({upload} bytes) is 4 bytes a voxel of the default N.",
    ]


if __name__ == "__main__":  # python -m voxlight.service.settings > docs/settings.md
    print(reference(), end="")
