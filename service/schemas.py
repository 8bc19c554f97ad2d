"""Request and response schemas, and their translation to `RenderRequest`.

`RenderParams` is used both as the query of `GET .../render|stream` and,
extended by `RenderBody`, as the JSON body of `POST .../render` and the
messages of the viewer's WebSocket.  Unknown fields are rejected so a typo
gives a 422 naming it instead of a silently ignored parameter.
"""

from __future__ import annotations

import math
import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from ..camera import Camera
from ..modes import MODE_NAMES
from ..request import IlluminationParams, RenderRequest, Shading
from ..volume import Volume

Mode = Literal[MODE_NAMES]
ImageFormat = Literal["png", "jpeg", "webp"]
_HEX = re.compile(r"^#?([0-9a-fA-F]{6}|[0-9a-fA-F]{8})$")

Finite = dict(allow_inf_nan=False)


class RenderParams(BaseModel):
    """A frame: volume-independent parameters (query string or JSON)."""

    model_config = ConfigDict(extra="forbid")

    mode: Mode = Field("diffuse", description="shading mode")
    preset: str | None = Field(None, max_length=80,
                               description="transfer function preset (see /presets); default by modality")
    width: int = Field(512, ge=16, le=2048)
    height: int = Field(512, ge=16, le=2048)
    azimuth: float = Field(0.0, ge=-1e6, le=1e6, description="degrees about the superior axis; 0 = anterior view")
    elevation: float = Field(0.0, ge=-90, le=90, description="degrees towards superior")
    zoom: float = Field(1.0, ge=0.1, le=20)
    pan_x: float = Field(0.0, ge=-10, le=10, description="view centre shift, fractions of the view height")
    pan_y: float = Field(0.0, ge=-10, le=10)
    projection: Literal["perspective", "orthographic"] = "perspective"
    light_azimuth: float = Field(0.0, ge=-1e6, le=1e6, description="direction towards the light, degrees")
    light_elevation: float = Field(0.0, ge=-90, le=90)
    format: ImageFormat = "png"
    quality: int = Field(90, ge=1, le=100, description="JPEG/WebP quality")
    session: str | None = Field(None, min_length=1, max_length=128, pattern=r"^[\w.:\-]+$",
                                description="viewer session: a newer frame replaces a waiting one (latest wins)")
    steps: int = Field(1, ge=0, le=64, description="illumination refinement steps before this frame")
    converge: bool = Field(False, description="refine to convergence before answering")
    seed: int = Field(0, ge=0, le=2**31 - 1)
    background: str = Field("#000000", description="#rrggbb or #rrggbbaa")
    samples_per_voxel: float = Field(1.0, ge=0.25, le=8)
    skip_empty: bool = Field(True, description="empty-space skipping (off only for comparisons)")
    # illumination (view-independent; part of the cache key)
    lao_directions: int = Field(32, ge=1, le=256)
    lao_radius_mm: float | None = Field(None, gt=0, le=500)
    shadow_size: float = Field(64, gt=0, le=512,
                               description="shadow volume edge in voxels (32..256) or a fraction (<= 1)")
    segment_length_mm: float | None = Field(None, gt=0, le=1000)
    scatter_directions: int = Field(16, ge=1, le=256)
    anisotropy: float = Field(0.0, ge=-0.95, le=0.95)
    emission: bool = Field(False, description="LAO with emission")
    emission_strength: float = Field(1.0, ge=0, le=100)
    # shading intensities (per frame)
    ambient: float | None = Field(None, ge=0, le=10, description="default: the transfer function's")
    diffuse: float | None = Field(None, ge=0, le=10, description="default: the transfer function's")
    specular: float | None = Field(None, ge=0, le=10, description="default: the transfer function's")
    shininess: float | None = Field(None, ge=1, le=1024, description="default: the TF's specular power")
    light_intensity: float = Field(1.0, ge=0, le=100)
    scattering_intensity: float = Field(1.0, ge=0, le=100)
    self_emission: float = Field(0.0, ge=0, le=100)
    api_key: str | None = Field(None, description="alternative to the Authorization header (for <img>/WebSocket)",
                                exclude=True)

    @field_validator("azimuth", "elevation", "zoom", "pan_x", "pan_y", "light_azimuth",
                     "light_elevation", "lao_radius_mm", "shadow_size", "segment_length_mm",
                     "anisotropy", "emission_strength", "samples_per_voxel", "ambient", "diffuse",
                     "specular", "shininess", "light_intensity", "scattering_intensity",
                     "self_emission", mode="after")
    @classmethod
    def _finite(cls, v):
        if v is not None and not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v

    @field_validator("shadow_size")
    @classmethod
    def _shadow(cls, v: float) -> float:
        if v > 1 and not (32 <= v <= 256 and float(v).is_integer()):
            raise ValueError("must be a whole edge length 32..256 or a fraction of the volume in (0, 1]")
        return v

    @field_validator("background")
    @classmethod
    def _bg(cls, v: str) -> str:
        if not _HEX.match(v):
            raise ValueError("must be a colour #rrggbb or #rrggbbaa")
        return v

    def background_rgba(self) -> tuple[float, float, float, float]:
        h = self.background.lstrip("#")
        h = h if len(h) == 8 else h + "ff"
        return tuple(int(h[i:i + 2], 16) / 255 for i in range(0, 8, 2))  # type: ignore[return-value]


class RenderBody(RenderParams):
    """POST body: the query parameters plus an inline TF and a clip box."""

    tf: dict[str, Any] | None = Field(
        None, description='inline transfer function {"points": [[value, r, g, b, alpha_per_mm], ...]}; '
                          "overrides preset")
    clip_min: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="clip box corner, 0..1 per axis")
    clip_max: tuple[float, float, float] = Field((1.0, 1.0, 1.0))

    @field_validator("clip_min", "clip_max")
    @classmethod
    def _clip(cls, v):
        if not all(math.isfinite(c) and 0 <= c <= 1 for c in v):
            raise ValueError("clip coordinates must be within 0..1")
        return v


class ViewerMessage(RenderBody):
    """A WebSocket message: render parameters plus what kind of frame."""

    interactive: bool = Field(False, description="a drag frame: answer once, no refinement loop")
    seq: int | None = Field(None, ge=0, description="echoed in the frame status, to tell stale frames")


class ParameterError(ValueError):
    """A parameter that passed the schema but not the renderer's checks (422)."""


def resolve_tf(params: RenderParams, volume: Volume):
    from .. import transfer

    try:
        tf_json = getattr(params, "tf", None)
        if tf_json is not None:
            return transfer.TransferFunction.from_json(tf_json)
        if params.preset:
            return transfer.preset(params.preset)
        return transfer.default_for(volume.modality)
    except transfer.TransferFunctionError as exc:
        raise ParameterError(f"transfer function: {exc}") from None


def to_request(params: RenderParams, volume: Volume, *, frame_budget_ms: float | None,
               steps: int | None = None) -> RenderRequest:
    """Build the immutable render request; raises ParameterError."""
    tf = resolve_tf(params, volume)
    shadow: int | float = int(params.shadow_size) if params.shadow_size > 1 else float(params.shadow_size)
    try:
        return RenderRequest(
            tf=tf,
            mode=params.mode,
            width=params.width,
            height=params.height,
            camera=Camera(azimuth=params.azimuth, elevation=params.elevation, zoom=params.zoom,
                          pan=(params.pan_x, params.pan_y), projection=params.projection),
            light_azimuth=params.light_azimuth,
            light_elevation=params.light_elevation,
            background=params.background_rgba(),
            clip_min=tuple(getattr(params, "clip_min", (0.0, 0.0, 0.0))),
            clip_max=tuple(getattr(params, "clip_max", (1.0, 1.0, 1.0))),
            samples_per_voxel=params.samples_per_voxel,
            seed=params.seed,
            illumination=IlluminationParams(
                lao_directions=params.lao_directions, lao_radius_mm=params.lao_radius_mm,
                shadow_size=shadow, segment_length_mm=params.segment_length_mm,
                scatter_directions=params.scatter_directions, anisotropy=params.anisotropy,
                emission=params.emission, emission_strength=params.emission_strength),
            skip_empty=params.skip_empty,
            shading=Shading(ambient=_or(params.ambient, getattr(tf, "ambient", 0.35)),
                            diffuse=_or(params.diffuse, getattr(tf, "diffuse", 0.75)),
                            specular=_or(params.specular, getattr(tf, "specular", 0.25)),
                            shininess=_or(params.shininess, getattr(tf, "specular_power", 32.0)),
                            light_intensity=params.light_intensity,
                            scattering=params.scattering_intensity, emission=params.self_emission),
            refine_steps=params.steps if steps is None else steps,
            converge=params.converge,
            time_budget_ms=frame_budget_ms,
        )
    except ValueError as exc:
        raise ParameterError(str(exc)) from None


def _or(value, default):
    return default if value is None else value


class VolumeOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: str
    name: str
    format: str
    source: str
    shape: list[int]
    spacing: list[float]
    modality: str
