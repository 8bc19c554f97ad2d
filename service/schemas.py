"""Request and response schemas, and their translation to `RenderRequest`.

`RenderParams` is used both as the query of `GET .../render|stream` and,
extended by `RenderBody`, as the JSON body of `POST .../render` and the
messages of the viewer's WebSocket.  Their frame parameters are generated
from the request model's field list (voxlight/params.py), like the CLI's
flags.  Unknown fields are rejected so a typo gives a 422 naming it instead
of a silently ignored parameter.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from .. import params as frame_params
from .. import transfer
from ..request import RenderRequest
from ..volume import Volume


class _HTTPFields(BaseModel):
    """What only the HTTP front end has besides the frame's parameters."""

    model_config = ConfigDict(extra="forbid")

    preset: str | None = Field(None, max_length=80,
                               description="transfer function preset (see /presets); default by modality")
    session: str | None = Field(None, min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:\-]+$",
                                # ASCII spelled out: \w is Unicode in the service's regex engine, ASCII in
                                # JSON Schema's (ECMA-262), so "é" passed here and broke the document
                                description="viewer session: a newer frame replaces a waiting one (latest wins)")
    api_key: str | None = Field(None, description="alternative to the Authorization header (for <img>/WebSocket)",
                                exclude=True)
    pacs_auth: str | None = Field(None, description="PACS credentials for a volume of a passthrough DICOMweb "
                                                  "source: alternative to X-PACS-Authorization (for <img>/WebSocket)",
                                  exclude=True)


class _HTTPBodyFields(_HTTPFields):
    tf: dict[str, Any] | None = Field(
        None, description='inline transfer function {"points": [[value, r, g, b, alpha_per_mm], ...]}; '
                          "overrides preset")


# The frame's parameters come from the one field list of the request model (voxlight/params.py).
RenderParams = frame_params.frame_model(
    "RenderParams", _HTTPFields,
    doc="A frame: volume-independent parameters (query string or JSON).")
RenderBody = frame_params.frame_model(
    "RenderBody", _HTTPBodyFields, json=True,
    doc="POST body: the query parameters plus an inline TF.")


class ViewerMessage(RenderBody):
    """A WebSocket message: render parameters plus its sequence number.  An `interactive`
    (drag) frame is answered once, with no refinement loop."""

    seq: int | None = Field(None, ge=0, description="echoed in the frame status, to tell stale frames")


class ParameterError(ValueError):
    """A parameter that passed the schema but not the renderer's checks (422)."""


def resolve_tf(params, volume: Volume):
    try:
        return transfer.choose(getattr(params, "tf", None), params.preset, volume.modality)
    except transfer.TransferFunctionError as exc:
        raise ParameterError(f"transfer function: {exc}") from None


def resolve(params, volume: Volume, *, max_image_size: int, steps: int | None = None) -> frame_params.Resolved:
    """A frame's parameters resolved once (params.resolve: the immutable render request, its window
    and encoding); raises ParameterError."""
    tf = resolve_tf(params, volume)
    if max(params.width, params.height) > max_image_size:
        raise ParameterError(f"image size {params.width}x{params.height}: this service renders at most "
                             f"{max_image_size} pixels a side (width, height)")
    values = params.model_dump() if steps is None else {**params.model_dump(), "steps": steps}
    try:
        return frame_params.resolve(values, tf)
    except ValueError as exc:
        raise ParameterError(str(exc)) from None


def to_request(params, volume: Volume, *, max_image_size: int, steps: int | None = None) -> RenderRequest:
    """Only the render request of `resolve`; raises ParameterError."""
    return resolve(params, volume, max_image_size=max_image_size, steps=steps).request


class VolumeOut(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: str
    name: str
    format: str
    source: str
    shape: list[int]
    spacing: list[float]
    modality: str
