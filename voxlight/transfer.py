"""Transfer functions: piecewise-linear RGBA over physical values (HU for CT).

A `TransferFunction` holds control points ``[value, r, g, b, alpha]``.  Colour
and alpha vary linearly between points and are held constant (clamped)
beyond the first and last point.  **alpha is opacity per millimetre of
path**: a ray crossing 1 mm of material of constant value v accumulates
opacity alpha(v).  The matching extinction coefficient is

    sigma(v) = -ln(1 - min(alpha(v), 0.999))        [1/mm]

so the opacity over d mm is ``1 - exp(-sigma d)``; the clamp keeps sigma
finite (at most ln 1000 ~ 6.9/mm) for alpha = 1.

GPU tables (both float32, RGBA):

* `lookup_table(vmin, vmax, n)`: entry i belongs to the value
  ``v_i = vmin + i/(n-1) * (vmax - vmin)`` (`table_values`).  ``a`` is the
  extinction sigma; ``rgb`` the colour.  Each entry is the **average over
  its bin** ``[v_i - h/2, v_i + h/2]`` (h = the entry spacing): a = mean sigma,
  rgb = mean(sigma*rgb) / mean sigma (extinction-weighted colour; the point
  colour where the bin is transparent).  Where the TF is linear this equals
  the point value; narrow features between entries are not lost, their
  integral is kept.  A shader that wants entry i exactly at texel centre uses
  the texture coordinate ``(t*(n-1) + 0.5)/n`` for t = (v-vmin)/(vmax-vmin).
* `preintegration_table(vmin, vmax, n)`: entry ``[b, f]`` (row = back value
  bin, column = front value bin, same value mapping) holds the averages over
  the value segment between v_f and v_b of ``(sigma r, sigma g, sigma b,
  sigma)``; on the diagonal the point value.  A ray segment of length
  Delta mm then has tau = Delta * a, alpha = 1 - exp(-tau) and premultiplied
  colour (rgb_avg / a) * alpha (0 where a == 0).

Both tables come from exact cumulative integrals: between adjacent nodes
(control points, table values and the points where alpha crosses 0.999) the
TF is linear, and sigma and sigma*rgb are integrated in closed form.

**Gradient opacity** (3D Slicer's second transfer function, optional): points
``[magnitude, opacity]``, the gradient magnitude in the volume's units per mm (HU/mm for CT)
and a factor 0..1, piecewise linear and clamped at the ends like the TF.  It scales the
extinction of a sample by its factor at the local gradient magnitude: 0 removes matter where
the values are flat (the homogeneous inside of an organ), 1 keeps it; for a thin sample this
is Slicer's multiplication of the opacity.  The ray caster and the illumination passes both
apply it (so shadows and LAO see the matter that is shown), and it enters `key`.

Presets are 3D Slicer's volume rendering presets (see
`presets/convert_slicer.py`), stored in the package's `presets/slicer.json`.
"""

from __future__ import annotations

import hashlib
import json
import math
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ALPHA_CLAMP",
    "TransferFunction",
    "TransferFunctionError",
    "default_for",
    "extinction",
    "load_tf",
    "preset",
    "preset_names",
    "table_values",
]

ALPHA_CLAMP = 0.999
"""alpha per mm is clamped to this before the extinction (sigma <= ln 1000)."""

_SIGMA_MAX = -math.log1p(-ALPHA_CLAMP)

_SHADING_DEFAULTS = {"ambient": 0.2, "diffuse": 0.8, "specular": 0.2, "specular_power": 10.0}
# "shade" is 3D Slicer's on/off flag for shading; here the mode decides, so it is accepted
# (Slicer's exports carry it) and ignored.
_IGNORED_JSON_KEYS = {"shade"}
_JSON_KEYS = {"name", "points", "gradient_opacity", *_IGNORED_JSON_KEYS, *_SHADING_DEFAULTS}


class TransferFunctionError(ValueError):
    """A transfer function (inline, file or preset name) that cannot be used."""


def extinction(alpha_per_mm: Any) -> np.ndarray:
    """sigma = -ln(1 - min(alpha, 0.999)) in 1/mm, elementwise (float64)."""
    a = np.clip(np.asarray(alpha_per_mm, dtype=np.float64), 0.0, ALPHA_CLAMP)
    return -np.log1p(-a)


def table_values(vmin: float, vmax: float, n: int) -> np.ndarray:
    """The physical value of each table entry: vmin + i/(n-1) * (vmax - vmin)."""
    vmin, vmax, n = _check_range(vmin, vmax, n)
    if n == 1:
        return np.array([vmin])
    return vmin + (vmax - vmin) * (np.arange(n, dtype=np.float64) / (n - 1))


def _check_range(vmin: float, vmax: float, n: int) -> tuple[float, float, int]:
    vmin, vmax = float(vmin), float(vmax)
    if not (math.isfinite(vmin) and math.isfinite(vmax)) or vmax < vmin:
        raise TransferFunctionError(f"bad table value range [{vmin}, {vmax}]")
    if int(n) != n or n < 1:
        raise TransferFunctionError(f"table size must be a positive integer, got {n}")
    return vmin, vmax, int(n)


def _fmt(row) -> str:
    try:
        return "[" + ", ".join(f"{float(v):g}" for v in row) + "]"
    except (TypeError, ValueError):
        return repr(row)


class TransferFunction:
    """Immutable piecewise-linear RGBA transfer function (alpha per mm)."""

    __slots__ = ("points", "name", "ambient", "diffuse", "specular", "specular_power", "gradient_opacity",
                 "_key", "_sparse")

    def __init__(self, points, *, name: str | None = None, ambient: float = 0.2,
                 diffuse: float = 0.8, specular: float = 0.2, specular_power: float = 10.0,
                 gradient_opacity=None, _max_abs: float | None = None) -> None:
        pts = _validate_points(points, MAX_ABS_VALUE if _max_abs is None else _max_abs)
        gop = None if gradient_opacity is None else _validate_gradient_opacity(gradient_opacity)
        set_ = object.__setattr__
        set_(self, "points", pts)
        set_(self, "gradient_opacity", gop)
        if name is not None and not isinstance(name, str):
            raise TransferFunctionError(f"name must be a string, got {type(name).__name__}")
        set_(self, "name", name)
        for field, value in (("ambient", ambient), ("diffuse", diffuse), ("specular", specular),
                             ("specular_power", specular_power)):
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                    or not math.isfinite(float(value)) or float(value) < 0:
                raise TransferFunctionError(f"{field} must be a finite number >= 0, got {value!r}")
            set_(self, field, float(value))
        rounded = np.round(pts, 6) + 0.0  # + 0.0 turns -0.0 into 0.0
        digest = hashlib.sha1(np.ascontiguousarray(rounded, dtype="<f8").tobytes())
        if gop is not None:  # a TF without it keeps its key (and its stored illumination)
            digest.update(b"gradient_opacity")
            digest.update(np.ascontiguousarray(np.round(gop, 6) + 0.0, dtype="<f8").tobytes())
        digest = digest.hexdigest()
        set_(self, "_key", digest[:16])
        set_(self, "_sparse", None)

    def __reduce__(self):  # immutable: rebuilt from its points and shading (e.g. for a render process)
        return (_rebuild, (self.points, self.name, self.ambient, self.diffuse, self.specular, self.specular_power,
                           self.gradient_opacity))

    def __setattr__(self, name, value):
        raise AttributeError("TransferFunction is immutable")

    __delattr__ = __setattr__

    # --- identity -------------------------------------------------------
    @property
    def key(self) -> str:
        """Stable short hash of the control points (rounded to 1e-6)."""
        return self._key

    def _identity(self) -> tuple:
        return (self._key, self.name, self.ambient, self.diffuse, self.specular, self.specular_power)

    def __eq__(self, other) -> bool:
        if not isinstance(other, TransferFunction):
            return NotImplemented
        return self._identity() == other._identity()

    def __hash__(self) -> int:
        return hash(self._identity())

    def __repr__(self) -> str:
        label = self.name if self.name is not None else "inline"
        lo, hi = self.points[0, 0], self.points[-1, 0]
        gop = "" if self.gradient_opacity is None else f", gradient opacity of {len(self.gradient_opacity)} points"
        return (f"TransferFunction({label!r}, {len(self.points)} points over [{lo:g}, {hi:g}]{gop}, "
                f"key={self._key})")

    # --- JSON -------------------------------------------------------------
    @classmethod
    def from_json(cls, obj: dict) -> "TransferFunction":
        """From ``{"points": [[value, r, g, b, alpha], ...]}`` plus optional "gradient_opacity"
        ``[[magnitude per mm, opacity], ...]``, "name", "ambient", "diffuse", "specular",
        "specular_power" (and Slicer's "shade", ignored)."""
        if not isinstance(obj, dict):
            raise TransferFunctionError(
                f'a transfer function must be a JSON object with "points", got {type(obj).__name__}')
        unknown = sorted(set(obj) - _JSON_KEYS)
        if unknown:
            raise TransferFunctionError(
                f"unknown transfer function field(s) {', '.join(map(repr, unknown))}; "
                f"allowed: {', '.join(sorted(_JSON_KEYS))}")
        if "points" not in obj:
            raise TransferFunctionError('a transfer function needs "points": [[value, r, g, b, alpha], ...]')
        kwargs = {k: obj[k] for k in (*_SHADING_DEFAULTS, "name", "gradient_opacity") if k in obj}
        return cls(obj["points"], **kwargs)

    def to_json(self) -> dict:
        out: dict[str, Any] = {}
        if self.name is not None:
            out["name"] = self.name
        out["points"] = [[float(v) for v in row] for row in self.points]
        if self.gradient_opacity is not None:
            out["gradient_opacity"] = [[float(v) for v in row] for row in self.gradient_opacity]
        out.update(ambient=self.ambient, diffuse=self.diffuse, specular=self.specular,
                   specular_power=self.specular_power)
        return out

    # --- evaluation -------------------------------------------------------
    @property
    def value_range(self) -> tuple[float, float]:
        """First and last control point values."""
        return float(self.points[0, 0]), float(self.points[-1, 0])

    def evaluate(self, values) -> np.ndarray:
        """(..., 4) float64: rgb and alpha per mm at physical values (clamped ends)."""
        v = np.asarray(values, dtype=np.float64)
        xs = self.points[:, 0]
        flat = v.ravel()
        out = np.empty((flat.size, 4))
        for c in range(4):
            out[:, c] = np.interp(flat, xs, self.points[:, c + 1])
        return out.reshape(v.shape + (4,))

    def alpha(self, values) -> np.ndarray:
        """alpha per mm at physical values."""
        return np.interp(np.asarray(values, dtype=np.float64), self.points[:, 0], self.points[:, 4])

    def sigma(self, values) -> np.ndarray:
        """Extinction coefficient (1/mm) at physical values."""
        return extinction(self.alpha(values))

    def gradient_factor(self, magnitudes) -> np.ndarray:
        """The gradient opacity's factor at gradient magnitudes (the volume's units per mm; 1
        everywhere without one): what a sample's extinction is multiplied by."""
        m = np.asarray(magnitudes, dtype=np.float64)
        if self.gradient_opacity is None:
            return np.ones_like(m)
        return np.interp(m, self.gradient_opacity[:, 0], self.gradient_opacity[:, 1])

    def gradient_opacity_table(self, max_magnitude: float, n: int = 256) -> np.ndarray:
        """(n,) float32: `gradient_factor` at magnitudes i/(n-1) * max_magnitude (the GPU's table,
        read at a gradient magnitude clamped to max_magnitude: gpu/gradient_opacity.py)."""
        if not (math.isfinite(max_magnitude) and max_magnitude > 0):
            raise TransferFunctionError(f"bad gradient magnitude range {max_magnitude!r}")
        return self.gradient_factor(table_values(0.0, float(max_magnitude), n)).astype(np.float32)

    @staticmethod
    def extinction(alpha_per_mm) -> np.ndarray:
        """sigma = -ln(1 - min(alpha, 0.999)) in 1/mm."""
        return extinction(alpha_per_mm)

    def is_transparent(self) -> bool:
        return bool(np.all(self.points[:, 4] == 0))

    # --- window / level ---------------------------------------------------
    def window(self) -> tuple[float, float]:
        """(level, width): the span of the inner control points, where a preset shapes its
        opacity.  The first and last points of a Slicer preset only mark the value range
        (-3024 / 3071 HU), so they are left out; a TF of fewer than four points, or
        whose inner points coincide, spans all its points."""
        xs = self.points[:, 0]
        lo, hi = (xs[1], xs[-2]) if len(xs) >= 4 else (xs[0], xs[-1])
        if hi <= lo:
            lo, hi = xs[0], xs[-1]
        return float(0.5 * (lo + hi)), float(hi - lo)

    def windowed(self, shift: float = 0.0, scale: float = 1.0) -> "TransferFunction":
        """Window/level: every value v becomes ``level + shift + (v - level) * scale`` (level
        from `window()`), so the window's centre moves by `shift` and its width is multiplied
        by `scale`; colours, opacities, name, shading and the gradient opacity are kept."""
        shift, scale = float(shift), float(scale)
        if not (math.isfinite(shift) and math.isfinite(scale) and scale > 0):
            raise TransferFunctionError(f"window shift {shift:g} / scale {scale:g}: the scale must be > 0 "
                                        "and both finite")
        if shift == 0.0 and scale == 1.0:
            return self
        level = self.window()[0]
        pts = self.points.copy()
        pts[:, 0] = level + shift + (pts[:, 0] - level) * scale
        # a window of a TF at the bound reaches beyond it (tf_scale up to 100): MAX_ABS_VALUE
        # bounds what a client sends, not what it derives
        return TransferFunction(pts, name=self.name, ambient=self.ambient, diffuse=self.diffuse,
                                specular=self.specular, specular_power=self.specular_power,
                                gradient_opacity=self.gradient_opacity, _max_abs=math.inf)

    # --- exact integrals --------------------------------------------------
    def _cumulative(self, queries: np.ndarray) -> np.ndarray:
        """(len(queries), 4): integral from queries[0] to each query of
        (sigma r, sigma g, sigma b, sigma) dv, exact.  `queries` ascending."""
        q = np.asarray(queries, dtype=np.float64)
        lo, hi = q[0], q[-1]
        xs, al = self.points[:, 0], self.points[:, 4]
        extra = [xs[(xs > lo) & (xs < hi)]]
        # Where alpha crosses the clamp, sigma has a kink: make it a node too.
        a0, a1 = al[:-1], al[1:]
        cross = (a0 - ALPHA_CLAMP) * (a1 - ALPHA_CLAMP) < 0
        if np.any(cross):
            s = (ALPHA_CLAMP - a0[cross]) / (a1[cross] - a0[cross])
            xc = xs[:-1][cross] + s * (xs[1:][cross] - xs[:-1][cross])
            extra.append(xc[(xc > lo) & (xc < hi)])
        nodes = np.unique(np.concatenate([q, *extra]))
        ev = self.evaluate(nodes)
        seg = _segment_integrals(nodes[1:] - nodes[:-1], ev[:-1], ev[1:])
        cum = np.zeros((len(nodes), 4))
        np.cumsum(seg, axis=0, out=cum[1:])
        idx = np.searchsorted(nodes, q)
        return cum[idx]

    # --- GPU tables -------------------------------------------------------
    def lookup_table(self, vmin: float, vmax: float, n: int = 1024) -> np.ndarray:
        """(n, 4) float32 1D TF texture: rgb and a = sigma (1/mm), bin-averaged.

        Entry i is the value v_i = vmin + i/(n-1)*(vmax-vmin); see the module
        docstring for the averaging and the texture coordinate."""
        vmin, vmax, n = _check_range(vmin, vmax, n)
        v = table_values(vmin, vmax, n)
        point = self.evaluate(v)
        out = np.empty((n, 4))
        out[:, :3] = point[:, :3]
        out[:, 3] = extinction(point[:, 3])
        if n > 1 and vmax > vmin:
            h = (vmax - vmin) / (n - 1)
            edges = np.concatenate([v - 0.5 * h, [v[-1] + 0.5 * h]])
            cum = self._cumulative(edges)
            mean = (cum[1:] - cum[:-1]) / h
            sig = mean[:, 3]
            pos = sig > 0
            out[:, 3] = sig
            out[pos, :3] = np.clip(mean[pos, :3] / sig[pos, None], 0.0, 1.0)
        return out.astype(np.float32)

    def cumulative_extinction_table(self, vmin: float, vmax: float, n: int = 4096) -> np.ndarray:
        """(n,) float32: C(t_i) = integral of sigma over the normalised value t from 0 to t_i =
        i/(n-1), exact (sigma in 1/mm; t = (v - vmin) / (vmax - vmin)).  (C(b) - C(a)) / (b - a)
        is the mean extinction over a value interval: the anti-aliased classification of the
        illumination passes (shaders/classify.comp)."""
        vmin, vmax, n = _check_range(vmin, vmax, n)
        v = table_values(vmin, vmax, n)
        if n == 1 or vmax == vmin:
            return np.zeros(n, np.float32)
        return (self._cumulative(v)[:, 3] / (vmax - vmin)).astype(np.float32)

    def preintegration_table(self, vmin: float, vmax: float, n: int = 256) -> np.ndarray:
        """(n, n, 4) float32; entry [back, front] = segment averages of
        (sigma r, sigma g, sigma b, sigma); the diagonal holds point values."""
        vmin, vmax, n = _check_range(vmin, vmax, n)
        v = table_values(vmin, vmax, n)
        point = self.evaluate(v)
        sig = extinction(point[:, 3])
        diag = np.concatenate([point[:, :3] * sig[:, None], sig[:, None]], axis=1)
        if n == 1 or vmax == vmin:
            return np.broadcast_to(diag[0], (n, n, 4)).astype(np.float32)  # every value the same
        cum = self._cumulative(v)
        dv = v[:, None] - v[None, :]  # [b, f] = v_b - v_f
        same = dv == 0
        dv[same] = 1.0
        table = (cum[:, None, :] - cum[None, :, :]) / dv[..., None]
        idx = np.arange(n)
        table[idx, idx] = diag
        # Rounding cannot make an average of non-negative terms negative.
        np.maximum(table, 0.0, out=table)
        return table.astype(np.float32)

    # --- block emptiness --------------------------------------------------
    def max_alpha_in(self, lo, hi, pad: float = 0.0) -> np.ndarray:
        """Exact maximum of alpha (per mm) over each interval [lo_i, hi_i].

        Piecewise linear, so the maximum is at an end point or at a control
        point inside.  Intervals given reversed are swapped; NaN bounds give
        the TF's global maximum (conservative).  `pad` widens every interval
        by that much on both sides: the GPU reads sigma from the bin-averaged,
        linearly filtered `lookup_table`, which is non-zero up to about 1.5
        entry spacings ((vmax - vmin) / (n - 1)) outside the TF's opaque
        range, so a caller that wants block emptiness to agree exactly with
        the table passes pad = 1.5 * spacing (plus one texture quantum)."""
        lo = np.asarray(lo, dtype=np.float64)
        hi = np.asarray(hi, dtype=np.float64)
        lo, hi = np.broadcast_arrays(lo, hi)
        shape = lo.shape
        pad = abs(float(pad))
        a, b = np.minimum(lo, hi).ravel() - pad, np.maximum(lo, hi).ravel() + pad
        xs = self.points[:, 0]
        bad = np.isnan(a) | np.isnan(b)
        a = np.where(bad, -np.inf, a)
        b = np.where(bad, np.inf, b)
        out = np.maximum(self.alpha(a), self.alpha(b))
        # control points strictly inside: index range [i0, i1)
        i0 = np.searchsorted(xs, a, side="right")
        i1 = np.searchsorted(xs, b, side="left")
        has = i1 > i0
        if np.any(has):
            inner = _range_max(self._sparse_table(), i0[has], i1[has])
            out[has] = np.maximum(out[has], inner)
        return out.reshape(shape)

    def _sparse_table(self) -> list[np.ndarray]:
        if self._sparse is None:
            levels = [self.points[:, 4].copy()]
            k = 1
            while 2 * k <= len(levels[0]):
                prev = levels[-1]
                levels.append(np.maximum(prev[:-k], prev[k:]))
                k *= 2
            object.__setattr__(self, "_sparse", levels)
        return self._sparse


def _range_max(levels: list[np.ndarray], i0: np.ndarray, i1: np.ndarray) -> np.ndarray:
    """max(arr[i0:i1]) per query from a sparse table (i1 > i0)."""
    length = i1 - i0
    k = np.floor(np.log2(length)).astype(np.int64)
    # guard against log2 rounding
    k = np.where((1 << (k + 1)) <= length, k + 1, k)
    k = np.where((1 << k) > length, k - 1, k)
    out = np.empty(len(i0))
    for lev in np.unique(k):
        m = k == lev
        tab = levels[lev]
        out[m] = np.maximum(tab[i0[m]], tab[i1[m] - (1 << lev)])
    return out


def _segment_integrals(length: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Exact integrals of (sigma r, sigma g, sigma b, sigma) over segments on
    which rgb and alpha are linear and alpha does not cross the clamp.

    With s in [0, 1] along the segment, u = 1 - alpha linear from u0 to u1:
    I0 = int sigma ds, I1 = int s sigma ds, and int sigma c ds = c0 I0 + (c1-c0) I1.
    """
    u0 = 1.0 - np.minimum(p0[:, 3], ALPHA_CLAMP)
    u1 = 1.0 - np.minimum(p1[:, 3], ALPHA_CLAMP)
    d = u1 - u0
    um = 0.5 * (u0 + u1)
    r = d / um
    small = np.abs(r) < 1e-3
    with np.errstate(divide="ignore", invalid="ignore"):
        # antiderivatives of -ln u and of -u ln u
        F = lambda u: u - u * np.log(u)  # noqa: E731
        G = lambda u: 0.25 * u * u - 0.5 * u * u * np.log(u)  # noqa: E731
        I0 = (F(u1) - F(u0)) / d
        I1 = ((G(u1) - u0 * F(u1)) - (G(u0) - u0 * F(u0))) / (d * d)
    lnm = np.log(um)
    I0s = -lnm + r * r / 24.0
    I1s = -0.5 * lnm - r / 12.0 + r * r / 48.0
    I0 = np.where(small, I0s, I0)
    I1 = np.where(small, I1s, I1)
    out = np.empty((len(length), 4))
    for c in range(3):
        out[:, c] = p0[:, c] * I0 + (p1[:, c] - p0[:, c]) * I1
    out[:, 3] = I0
    return np.maximum(out, 0.0) * length[:, None]


MAX_POINTS = 1024
"""Control points a transfer function may have (Slicer's presets have at most a few dozen);
with the service's body limit this bounds the work of parsing one."""
MAX_ABS_VALUE = 1e9
"""Largest magnitude of a control point's value (far beyond any CT or MR unit)."""
POINT_COLUMNS = ("value", "r", "g", "b", "alpha")
"""A control point's numbers, as its errors name them."""
MAX_GRADIENT_POINTS = 64
"""Points a gradient opacity may have (Slicer's presets have two to four)."""


def json_schema() -> dict:
    """The JSON Schema of an inline transfer function (the OpenAPI description's `tf`)."""
    unit = {"type": "number", "minimum": 0, "maximum": 1}
    row = {"type": "array", "minItems": 5, "maxItems": 5,
           "prefixItems": [{"type": "number", "minimum": -MAX_ABS_VALUE, "maximum": MAX_ABS_VALUE}, unit, unit,
                           unit, unit],
           "items": False, "description": "[value, r, g, b, alpha per mm]"}
    props = {"points": {"type": "array", "minItems": 1, "maxItems": MAX_POINTS, "items": row,
                        "description": "control points in any order; two at the same value make a step (the "
                                       "one given later applies from that value up)"},
             "gradient_opacity": {
                 "type": "array", "minItems": 1, "maxItems": MAX_GRADIENT_POINTS,
                 "items": {"type": "array", "minItems": 2, "maxItems": 2,
                           "prefixItems": [{"type": "number", "minimum": 0, "maximum": MAX_ABS_VALUE}, unit],
                           "items": False, "description": "[gradient magnitude per mm, opacity factor]"},
                 "description": "gradient opacity (3D Slicer's second transfer function): the factor 0..1 of the "
                                "extinction at a gradient magnitude in the volume's units per mm (HU/mm for CT), "
                                "linear between points, clamped beyond them; 0 at low magnitudes removes the "
                                "homogeneous inside of matter and keeps its boundaries"},
             "name": {"type": ["string", "null"]}, **{k: {"type": "number", "minimum": 0} for k in _SHADING_DEFAULTS},
             **{k: {"description": "accepted and ignored (3D Slicer's)"} for k in _IGNORED_JSON_KEYS}}
    return {"type": "object", "required": ["points"], "properties": props, "additionalProperties": False}


def _rebuild(points, name, ambient, diffuse, specular, specular_power, gradient_opacity=None) -> "TransferFunction":
    # validated when first made (a step at the bound sits just above it, a window beyond it)
    return TransferFunction(points, name=name, ambient=ambient, diffuse=diffuse, specular=specular,
                            specular_power=specular_power, gradient_opacity=gradient_opacity, _max_abs=math.inf)


def _listed(value) -> list | None:
    """`value` as a list, or None where it is no list of things (a string, a mapping, a number)."""
    if isinstance(value, (str, bytes, dict)):
        return None
    try:
        return list(value)
    except TypeError:
        return None


def _number_rows(points, columns: tuple[str, ...], *, what: str, point: str, empty: str, too_many: str,
                 most: int, bound) -> np.ndarray:
    """A TF's table of numbers (its control points, its gradient opacity) as an (n, len(columns))
    float64 array: a list of 1..`most` rows, each of len(columns) finite real numbers, and
    `bound(j, x)` says what is wrong with a value x of column j (None: nothing).  Each error names
    the table (`what` a list of ..., `empty`, `too_many`) or the point (`point` i)."""
    rows = _listed(points)
    if rows is None:
        raise TransferFunctionError(f"{what}, got {type(points).__name__}")
    if not rows:
        raise TransferFunctionError(empty)
    if len(rows) > most:
        raise TransferFunctionError(f"{too_many}, got {len(rows)}")
    expected = f"[{', '.join(columns)}]"
    out = np.empty((len(rows), len(columns)))
    for i, row in enumerate(rows):
        items = _listed(row)
        if items is None:
            raise TransferFunctionError(f"{point} {i} {row!r}: expected {expected}")
        if len(items) != len(columns):
            raise TransferFunctionError(f"{point} {i} {_fmt(items)}: expected {expected}, got {len(items)} numbers")
        for j, item in enumerate(items):
            if isinstance(item, (bool, np.bool_)) or not isinstance(item, (int, float, np.integer, np.floating)):
                raise TransferFunctionError(f"{point} {i} {_fmt(items)}: {columns[j]} {item!r} is not a number")
            x = float(item)
            if not math.isfinite(x):
                raise TransferFunctionError(f"{point} {i} {_fmt(items)}: {columns[j]} is {x} (must be finite)")
            wrong = bound(j, x)
            if wrong:
                raise TransferFunctionError(f"{point} {i} {_fmt(items)}: {wrong}")
            out[i, j] = x
    return out


def _validate_gradient_opacity(points) -> np.ndarray:
    """[[magnitude >= 0, opacity 0..1], ...] -> (n, 2) float64 sorted by magnitude (read-only)."""
    def bound(j: int, x: float) -> str | None:
        if j == 0 and not 0.0 <= x <= MAX_ABS_VALUE:
            return f"the magnitude {x:g} must be within 0..{MAX_ABS_VALUE:g} (the volume's units per mm)"
        if j == 1 and not 0.0 <= x <= 1.0:
            return f"the opacity {x:g} is outside 0..1"
        return None

    out = _number_rows(points, ("magnitude", "opacity"), point="gradient_opacity point", bound=bound,
                       what="gradient_opacity must be a list of [gradient magnitude per mm, opacity]",
                       empty="gradient_opacity needs at least one point (or leave it out)",
                       too_many=f"gradient_opacity has at most {MAX_GRADIENT_POINTS} points",
                       most=MAX_GRADIENT_POINTS)
    out = out[np.argsort(out[:, 0], kind="stable")]
    out.setflags(write=False)
    return out


def _validate_points(points, max_abs: float = MAX_ABS_VALUE) -> np.ndarray:
    def bound(j: int, x: float) -> str | None:
        if j == 0 and abs(x) > max_abs:
            return f"value {x:g} is beyond +-{MAX_ABS_VALUE:g}"
        if j > 0 and not 0.0 <= x <= 1.0:
            return f"{POINT_COLUMNS[j]} {x:g} is outside 0..1"
        return None

    out = _number_rows(points, POINT_COLUMNS, point="point", bound=bound,
                       what="points must be a list of [value, r, g, b, alpha]",
                       empty="a transfer function needs at least one control point",
                       too_many=f"a transfer function has at most {MAX_POINTS} control points", most=MAX_POINTS)
    order = np.argsort(out[:, 0], kind="stable")
    sorted_pts = out[order]
    # Points at the same value make a step: the later one starts just above the earlier.
    for k in range(1, len(sorted_pts)):
        if sorted_pts[k, 0] <= sorted_pts[k - 1, 0]:
            sorted_pts[k, 0] = np.nextafter(sorted_pts[k - 1, 0], np.inf)
    sorted_pts.setflags(write=False)
    return sorted_pts


# --- presets ---------------------------------------------------------------

_PRESETS: dict[str, TransferFunction] | None = None
_PRESET_SOURCE: str | None = None


def _load_presets() -> dict[str, TransferFunction]:
    global _PRESETS, _PRESET_SOURCE
    if _PRESETS is None:
        text = resources.files("voxlight").joinpath("presets/slicer.json").read_text(encoding="utf-8")
        doc = json.loads(text)
        loaded = {}
        for name, entry in doc["presets"].items():
            loaded[name] = TransferFunction.from_json({"name": name, **entry})
        _PRESET_SOURCE = doc.get("source")
        _PRESETS = loaded
    return _PRESETS


def __getattr__(name: str):
    # PRESETS is loaded on first access (PEP 562), not at import time.
    if name == "PRESETS":
        return _load_presets()
    if name == "PRESET_SOURCE":
        _load_presets()
        return _PRESET_SOURCE
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def preset_names() -> list[str]:
    return list(_load_presets())


def preset(name: str) -> TransferFunction:
    """A preset by name, case-insensitive (e.g. "ct-bone")."""
    presets = _load_presets()
    if isinstance(name, str):
        wanted = name.strip().casefold()
        for key, tf in presets.items():
            if key.casefold() == wanted:
                return tf
    raise TransferFunctionError(
        f"unknown transfer function preset {name!r}; available: {', '.join(presets)}")


def default_for(modality: str | None) -> TransferFunction:
    """CT-Bone for CT, MR-Default for MR and anything else."""
    if isinstance(modality, str) and modality.strip().upper() == "CT":
        return preset("CT-Bone")
    return preset("MR-Default")


def load_tf(arg: str | Path) -> TransferFunction:
    """A preset name, a path to a JSON file holding one transfer function, or
    an inline JSON object (a string starting with "{")."""
    if isinstance(arg, str):
        text = arg.strip()
        if text.startswith("{"):
            try:
                obj = json.loads(text)
            except json.JSONDecodeError as e:
                raise TransferFunctionError(f"inline transfer function is not valid JSON: {e}") from None
            return TransferFunction.from_json(obj)
        presets = _load_presets()
        if any(k.casefold() == text.casefold() for k in presets):
            return preset(text)
    path = Path(arg)
    if not path.is_file():
        raise TransferFunctionError(
            f"{str(arg)!r} is neither a transfer function preset nor a JSON file; "
            f"presets: {', '.join(preset_names())}")
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TransferFunctionError(f"cannot read transfer function file {str(path)!r}: {e}") from None
    try:
        return TransferFunction.from_json(obj)
    except TransferFunctionError as e:
        raise TransferFunctionError(f"{path}: {e}") from None


def choose(tf: "TransferFunction | dict | None" = None, preset_name: str | None = None,
           modality: str | None = None) -> TransferFunction:
    """A frame's TF, the same for every front end: an inline one (or its JSON), else a
    preset by name, else the modality's default."""
    named = preset(preset_name) if preset_name else None  # a wrong name is an error, also beside a TF
    if isinstance(tf, TransferFunction):
        return tf
    if tf is not None:
        return TransferFunction.from_json(tf)
    return named or default_for(modality)
