"""How a request field appears in the front ends: `param(...)` declares a dataclass field of
`voxlight/request.py` or `camera.py` together with its help, bounds and front-end spelling.

This is the vocabulary the request model is written in; the front ends generated from the fields
(the HTTP model, the CLI flags, `to_request()`) are in `voxlight/params.py`, which imports the
request model, so the model itself imports only this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

UNSET = type('Unset', (), {'__repr__': lambda self: 'UNSET'})()


@dataclass(frozen=True)
class Param:
    """How a request field appears in the front ends (dataclass field metadata)."""

    help: str
    ge: float | None = None
    gt: float | None = None
    le: float | None = None
    choices: tuple | None = None
    name: str | None = None
    """Its flat name (HTTP query / JSON, CLI --flag), when not the field's own."""
    split: tuple[str, ...] | None = None
    """A tuple field offered as one flat scalar parameter per component (pan_x, pan_y)."""
    tf_default: str | None = None
    """Left out by a front end: the transfer function's attribute of this name, not the field default."""
    front: Any = UNSET
    """The value a front end offers (str) for a field held as another type; `parse` converts it."""
    parse: Callable[[Any], Any] | None = None
    """Front-end value -> field value; raises ValueError with the reason."""
    show: Callable[[Any], Any] | None = None
    """Field value -> front-end value (the inverse of `parse`, for `request_values`)."""
    cli: bool | tuple[str, ...] = True
    """False: not a CLI flag (`format` comes from the output name); a tuple: extra flag spellings."""
    pattern: str | None = None
    """A front-end string's regular expression (the HTTP schema's `pattern`; `parse` agrees)."""
    json_schema: dict | None = None
    """Keys that replace or add to the field's generated JSON Schema, where the bounds above
    cannot say it (one of two ranges, per-item bounds)."""


def param(default, help: str, **spec) -> Any:
    """A dataclass field that is also a front-end parameter."""
    kw = {"default_factory": default} if callable(default) else {"default": default}
    return field(**kw, metadata={"param": Param(help=help, **spec)})
