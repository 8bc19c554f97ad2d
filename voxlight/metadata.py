"""What a frame was rendered with, as PNG text chunks (tEXt).

The service writes them into every PNG frame and `voxlight render` into every
PNG it writes, so a saved picture says what it shows (a curl user gets them
too) and can be rendered again.  Every value is JSON in ASCII:

    Software             "voxlight <version>"  (plain text)
    voxlight:volume      {"id": ..., "name": ...}  (`voxlight render`: id null, the header's label)
    voxlight:mode        "lao_diffuse"
    voxlight:preset      the transfer function's name (a preset's), null for an unnamed inline TF
    voxlight:camera      {"azimuth", "elevation", "zoom", "pan_x", "pan_y", "projection"}
    voxlight:light       {"light_azimuth", "light_elevation"}
    voxlight:window      {"tf_shift", "tf_scale"}
    voxlight:crop        {"clip_min", "clip_max"}
    voxlight:tf          the transfer function as rendered (the window applied)
    voxlight:refinement  {"step", "total", "converged"}
    voxlight:request     every frame parameter with that TF inline: the JSON body of
                         POST /volumes/{id}/render that renders this frame again

The groups are picked from `params.request_values()`, the one inverse of the
request model, so they name parameters exactly as the HTTP API and the CLI do.
`FrameValues` works that inverse and the TF's JSON out once a frame, for the text
chunks and for the service's frame status alike.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from . import __version__
from . import params as frame_params

PREFIX = "voxlight:"
_GROUPS = {
    "camera": lambda p: p.path[0] == "camera",
    "light": lambda p: p.path[0] == "light",
    "window": lambda p: p.path[0] == "window",
    "crop": lambda p: p.name in ("clip_min", "clip_max"),
}


def _json(value) -> str:
    return json.dumps(value, ensure_ascii=True, separators=(",", ":"))


@dataclass(frozen=True)
class FrameValues:
    """What a frame is rendered with, worked out once a frame (`of`): the request, its flat
    parameter values (params.request_values) and its TF as JSON (the window applied)."""

    request: object  # voxlight.request.RenderRequest
    values: dict
    tf: dict

    @classmethod
    def of(cls, request, window=None, encoding=None) -> "FrameValues":
        """Of `request` (its TF windowed) made with `window` and `encoding` (voxlight.request
        Window / Encoding; None: their defaults)."""
        return cls(request, frame_params.request_values(request, window, encoding), request.tf.to_json())


def frame_text(frame: FrameValues, refinement, *, volume_id: str | None,
               volume_name: str | None = None) -> dict[str, str]:
    """The text chunks of a frame rendered with `frame` (FrameValues)."""
    request, values, tf = frame.request, frame.values, frame.tf
    groups = {g: [p.name for p in frame_params.flat_params() if member(p)] for g, member in _GROUPS.items()}
    # the TF is inline with its window applied, so the replay leaves the window out
    replay = {k: v for k, v in values.items() if k not in groups["window"]}
    out = {
        "Software": f"voxlight {__version__}",
        PREFIX + "volume": _json({"id": volume_id, "name": volume_name}),
        PREFIX + "mode": _json(request.mode),
        PREFIX + "preset": _json(request.tf.name),
    }
    for group, names in groups.items():
        out[PREFIX + group] = _json({n: values[n] for n in names})
    out[PREFIX + "tf"] = _json(tf)
    out[PREFIX + "refinement"] = _json({"step": refinement.step, "total": refinement.total,
                                        "converged": refinement.converged})
    out[PREFIX + "request"] = _json({**replay, "tf": tf})
    return out


def parse(text: dict[str, str]) -> dict:
    """The voxlight:* chunks of `text` (e.g. voxlight.encode.read_text) decoded, without the prefix."""
    return {k[len(PREFIX):]: json.loads(v) for k, v in text.items() if k.startswith(PREFIX)}
