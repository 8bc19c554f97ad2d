"""Service settings from the environment (prefix ``VOXLIGHT_``).

`get_settings()` is cached; tests build a `Settings(...)` and hand it to
`create_app(settings)` (or override the `get_settings` dependency).
"""

from __future__ import annotations

import socket
from functools import lru_cache
from pathlib import Path

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict
from typing import Annotated


MULTIPART_FRAMING_BYTES = 65536


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VOXLIGHT_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Path("voxlight-data")
    """Uploaded volumes live in data_dir/<id>/ (volume.npy + meta.json)."""
    gpu_memory_budget: int = Field(2 << 30, gt=0)
    """Bytes of GPU memory for volumes and illumination states (LRU eviction beyond)."""
    gl_backend: str | None = None
    """moderngl/glcontext backend ("egl" by default); None: VOXLIGHT_GL_BACKEND or egl."""
    max_upload_bytes: int = Field(1 << 30, gt=0)
    max_extracted_bytes: int = Field(4 << 30, gt=0)
    """Limit on the uncompressed size of an uploaded zip."""
    max_voxels: int = Field(512 * 512 * 1024, gt=0)
    queue_size: int = Field(8, ge=1)
    """Render jobs waiting for the render thread; beyond that: 503 + Retry-After."""
    api_key: str | None = None
    """When set, every route but /healthz and /readyz needs `Authorization: Bearer <key>` (or ?api_key=)."""
    cors_origins: Annotated[list[str], NoDecode] = []
    """Comma-separated origins allowed to call the API from a browser."""
    frame_budget_ms: float = Field(250.0, gt=0)
    """Refinement time budget of one requested frame."""
    refine_share_under_load: float = Field(0.25, ge=0, le=1)
    """While frames wait, refinement steps may take at most this share of the render thread's
    recent time (the rest of the frames render from cached illumination; 1: no limit)."""
    idle_refine: bool = True
    """Refine the most recently used illumination state while no request waits."""
    idle_budget_ms: float = Field(50.0, gt=0)
    """Length of one idle refinement slice (a new request waits at most about this long)."""
    demo: bool = True
    """Offer the embedded demo volume under the id `demo`."""
    max_stream_frames: int = Field(512, ge=1)
    replica: str | None = None
    """How this replica names itself in X-Voxlight-Replica and /healthz: its address, host:port
    (default: host and port, or this machine's name and the port when bound to every address)."""
    replica_header: bool = True
    """Send X-Voxlight-Replica on every response (off: hide which replica answered)."""
    max_image_size: int = Field(2048, ge=16, le=4096)
    """Largest frame edge in pixels a request may ask for (the ray caster's own limit is 4096)."""
    renderer: str = "gpu"
    """"gpu" (voxlight.gpu.renderer.Renderer) or "fake" (a numpy stand-in for service tests only)."""
    log_level: str = "info"

    @field_validator("cors_origins", mode="before")
    @classmethod
    def _split_origins(cls, v):
        if isinstance(v, str):
            return [o.strip() for o in v.split(",") if o.strip()]
        return v

    @property
    def max_request_bytes(self) -> int:
        """The largest request body: an upload of max_upload_bytes and its multipart framing
        (the router in deploy/ refuses larger ones itself)."""
        return self.max_upload_bytes + MULTIPART_FRAMING_BYTES

    @property
    def replica_name(self) -> str:
        if self.replica:
            return self.replica
        host = socket.gethostname() if self.host in ("0.0.0.0", "::", "") else self.host
        return f"{host}:{self.port}"

    @field_validator("api_key", "gl_backend", "replica", mode="before")
    @classmethod
    def _empty_is_none(cls, v):
        return None if v == "" else v


@lru_cache
def get_settings() -> Settings:
    return Settings()
