"""The one list of a frame's parameters, and the front ends generated from it.

A parameter is declared once, on its field of the request dataclasses
(`RenderRequest`, `Camera`, `IlluminationParams`, `Shading`, `Encoding`),
with `param(default, help=..., ge=..., le=...)` (`voxlight/param.py`).  From that field list come:

- `frame_model()`: the pydantic model of the HTTP query / JSON body (and the
  validation of the CLI's values), with the bounds and help of each field;
- `add_cli_arguments()`: the `voxlight render` flags (`--lao-directions` ...);
- `resolve()`: the one mapping from those flat values to what a frame is made
  of, once a frame: the `RenderRequest` the renderer gets (the window applied
  to its TF, the light a vector) and the `Window` and `Encoding` beside it
  (`to_request()`: only the request); `request_values()` is its inverse (what a
  frame was rendered with: the viewer's frame status, the metadata of a
  written PNG).

Besides the request's own fields, two small dataclasses hold front-end
parameters that are not part of what the renderer gets: `Encoding` (format,
quality) and `Window` (window/level, applied to the transfer function).

So a new per-frame parameter is one field here and the shader that reads
it; tests/test_params.py fails when a front end misses one.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import math
import typing
from dataclasses import dataclass
from typing import Any, Literal

from .param import UNSET, Param
from .request import Encoding, RenderRequest, Window

MISSING = dataclasses.MISSING


@dataclass(frozen=True)
class FlatParam:
    """One flat front-end parameter: where it lands in the request and how it is offered."""

    name: str
    path: tuple[str, ...]  # e.g. ("shading", "ambient"); ("encoding", "quality") for the image options
    index: int | None  # component of a split tuple field
    type: Any  # the front-end type (float, int, bool, str, Literal[...], tuple[...], X | None)
    default: Any  # the front-end default (None for tf_default fields)
    spec: Param

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")


def _walk(cls, path: tuple[str, ...], out: list[FlatParam]) -> None:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        spec: Param | None = f.metadata.get("param")
        if spec is None:
            if dataclasses.is_dataclass(hints[f.name]):
                _walk(hints[f.name], path + (f.name,), out)
            continue
        default = f.default if f.default is not MISSING else f.default_factory()
        typ = hints[f.name]
        if spec.tf_default is not None:
            typ, default = typ | None, None
        elif spec.front is not UNSET:
            typ, default = type(spec.front), spec.front
        if spec.choices is not None:
            typ = Literal[spec.choices]
        if spec.split:
            (elem,) = set(typing.get_args(typ))
            for i, name in enumerate(spec.split):
                out.append(FlatParam(name, path + (f.name,), i, elem, default[i], spec))
        else:
            out.append(FlatParam(spec.name or f.name, path + (f.name,), None, typ, default, spec))


# Front-end parameters outside RenderRequest: path head -> dataclass (voxlight/request.py).
_FRONT_ONLY = ("window", "encoding")


@functools.cache  # the field list is fixed: walked once, not for every frame (it took 0.8 ms a walk)
def flat_params() -> tuple[FlatParam, ...]:
    """Every front-end parameter, in the request's field order."""
    out: list[FlatParam] = []
    _walk(RenderRequest, (), out)
    _walk(Window, ("window",), out)
    _walk(Encoding, ("encoding",), out)
    names = [p.name for p in out]
    assert len(set(names)) == len(names), "flat parameter names must be unique"
    return tuple(out)


# --------------------------------------------------------------------------- pydantic (HTTP, and the CLI's checks)
def frame_model(model_name: str, base=None, *, doc: str | None = None, json: bool = False):
    """A pydantic model with one field per flat parameter (a tuple may come comma-separated,
    as a query string carries it).  `json`: for a JSON body, which says true, 32 and [0, 0, 1]:
    not "true", "32" or "0,0,1" (a query string's coercions are not for JSON)."""
    from pydantic import Field, create_model, field_validator

    fields: dict[str, tuple] = {}
    validators = {}
    for p in flat_params():
        s = p.spec
        kw = {k: getattr(s, k) for k in ("ge", "gt", "le", "pattern") if getattr(s, k) is not None}
        if s.json_schema:
            kw["json_schema_extra"] = s.json_schema
        if _is_float(p.type):
            kw["allow_inf_nan"] = False
        if json and _scalar(p.type) is bool:
            kw["strict"] = True  # JSON says true: "true" or 1 for a flag is wrong there
        elif json and _scalar(p.type) in (int, float):
            validators[f"_number_{p.name}"] = field_validator(p.name, mode="before")(_json_number)
        fields[p.name] = (p.type, Field(p.default, description=_describe(p), **kw))
        if s.parse is not None:
            validators[f"_parse_{p.name}"] = field_validator(p.name)(_checker(s.parse))
        if typing.get_origin(p.type) is tuple:
            validators[f"_split_{p.name}"] = field_validator(p.name, mode="before")(
                _json_numbers if json else _split_tuple)
            validators[f"_finite_{p.name}"] = field_validator(p.name)(_finite_tuple)
    model = create_model(model_name, __base__=base, __validators__=validators, **fields)
    if doc:
        model.__doc__ = doc
    return model


def _scalar(t):
    """The type of a field, or of its non-None alternative (int | None -> int)."""
    args = [a for a in typing.get_args(t) if a is not type(None)]
    return args[0] if typing.get_origin(t) in (typing.Union, getattr(__import__("types"), "UnionType")) \
        and len(args) == 1 else t


def _is_float(t) -> bool:
    return t is float or (typing.get_origin(t) in (typing.Union, getattr(__import__("types"), "UnionType"))
                          and float in typing.get_args(t))


def _describe(p: FlatParam) -> str:
    extra = f"; default: the transfer function's {p.spec.tf_default}" if p.spec.tf_default else ""
    return p.spec.help + extra


def _checker(parse):
    def check(cls, v):
        if v is not None:
            parse(v)  # raises ValueError with the reason
        return v
    return check


def _split_tuple(cls, v):
    """A tuple may come as one comma-separated text (a query string: clip_min=0,0,0.5)."""
    if isinstance(v, (list, tuple)) and len(v) == 1 and isinstance(v[0], str):
        v = v[0]
    return v.split(",") if isinstance(v, str) else v


def _json_number(cls, v):
    """A JSON number, not "32" (the query string's coercion is not for JSON)."""
    if isinstance(v, (str, bool)):
        raise ValueError("must be a JSON number")
    return v


def _json_numbers(cls, v):
    """A JSON array of numbers: not "1" or true for an item (the strict scalars' rule)."""
    if isinstance(v, (list, tuple)) and not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v):
        raise ValueError("must be an array of numbers")
    return v


def _finite_tuple(cls, v):
    if not all(math.isfinite(c) for c in v):
        raise ValueError("must be finite numbers")
    return v


# --------------------------------------------------------------------------- the flat values -> RenderRequest
@dataclass(frozen=True)
class Resolved:
    """A frame's flat values resolved once (`resolve`): what the renderer gets and what the front
    ends keep beside it; the frame's path carries these, it does not read the values again."""

    request: RenderRequest
    """The window already applied to its TF; the light's vector worked out (camera.Light)."""
    window: Window
    encoding: Encoding


def resolve(values, tf, **fixed) -> Resolved:
    """A frame's flat parameter values (a frame_model instance or a mapping; names left out take
    their defaults) resolved into its RenderRequest, Window and Encoding.  `fixed`: RenderRequest
    fields that are not front-end parameters (jitter, pixel_offset).  Raises ValueError."""
    window = window_of(values)
    return Resolved(_request(values, window.apply(tf), fixed), window, encoding_of(values))


def to_request(values, tf, **fixed) -> RenderRequest:
    """Only the RenderRequest of `resolve(values, tf, **fixed)`."""
    return resolve(values, tf, **fixed).request


def _request(values, tf, fixed: dict) -> RenderRequest:
    get = _getter(values)
    nested: dict[tuple[str, ...], dict[str, Any]] = {}
    splits: dict[tuple[str, ...], list] = {}
    for p in flat_params():
        if p.path[0] in _FRONT_ONLY:
            continue
        v = get(p.name, p.default)
        if v is None and p.spec.tf_default is not None:
            v = getattr(tf, p.spec.tf_default)
        elif v is not None and p.spec.parse is not None:
            v = p.spec.parse(v)
        elif isinstance(v, list):
            v = tuple(v)
        if p.index is not None:
            splits.setdefault(p.path, [None] * len(p.spec.split))[p.index] = v
            continue
        nested.setdefault(p.path[:-1], {})[p.path[-1]] = v
    for path, parts in splits.items():
        nested.setdefault(path[:-1], {})[path[-1]] = tuple(parts)
    return _build(RenderRequest, (), nested, {"tf": tf, **fixed})


def _build(cls, path, nested, extra):
    hints = typing.get_type_hints(cls)
    kw = dict(nested.get(path, {}))
    for f in dataclasses.fields(cls):
        sub = path + (f.name,)
        if f.name not in kw and dataclasses.is_dataclass(hints[f.name]) and any(k[:len(sub)] == sub for k in nested):
            kw[f.name] = _build(hints[f.name], sub, nested, {})
    return cls(**kw, **extra)


def _getter(values):
    return values.get if isinstance(values, dict) else (lambda n, d=None: getattr(values, n, d))


def _front_only(cls, head: str, values):
    get = _getter(values)
    return cls(**{p.path[-1]: get(p.name, p.default) for p in flat_params() if p.path[0] == head})


def encoding_of(values):
    return _front_only(Encoding, "encoding", values)


def window_of(values):
    return _front_only(Window, "window", values)


def request_values(request, window=None, encoding=None) -> dict[str, Any]:
    """The flat parameter values of a RenderRequest (and of the Window / Encoding it was made
    with): the inverse of `to_request`, JSON-ready (tuples as lists, the background as
    #rrggbbaa).  The TF is not among them (it is `request.tf`, already windowed)."""
    roots = {"window": window or Window(), "encoding": encoding or Encoding()}
    out: dict[str, Any] = {}
    for p in flat_params():
        obj = roots.get(p.path[0], request)
        for name in (p.path[1:] if p.path[0] in roots else p.path):
            obj = getattr(obj, name)
        if p.index is not None:
            obj = obj[p.index]
        if p.spec.show is not None:
            obj = p.spec.show(obj)
        out[p.name] = list(obj) if isinstance(obj, tuple) else obj
    return out


# --------------------------------------------------------------------------- the CLI
def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    """One flag per flat parameter; a flag not given stays out of the namespace
    (argparse.SUPPRESS), so the defaults are the field list's."""
    for p in flat_params():
        if p.spec.cli is False:
            continue
        flags = [p.flag, *(p.spec.cli if isinstance(p.spec.cli, tuple) else ())]
        kw: dict[str, Any] = {"dest": p.name, "default": argparse.SUPPRESS,
                              "help": f"{_describe(p)} (default: {_shown(p)})"}
        t = p.type
        if t is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(t) is Literal:
            kw["choices"] = typing.get_args(t)
        elif typing.get_origin(t) is tuple:
            kw.update(nargs=len(typing.get_args(t)), type=typing.get_args(t)[0], metavar="V")
        else:
            kw["type"] = next(a for a in typing.get_args(t) if a is not type(None)) if typing.get_args(t) else t
        parser.add_argument(*flags, **kw)


def _shown(p: FlatParam) -> str:
    if p.spec.tf_default:
        return f"the TF's {p.spec.tf_default}"
    return "automatic" if p.default is None else str(p.default).replace("%", "%%")


def cli_values(args: argparse.Namespace) -> dict:
    """The flat parameters given on the command line."""
    return {p.name: getattr(args, p.name) for p in flat_params() if hasattr(args, p.name)}
