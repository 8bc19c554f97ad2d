"""Label volumes (segmentations) of a volume: what a label map must be, its labels, and how a
frame asks for it to be drawn.  Plain numpy and the standard library (no GL, no service).

A segmentation is an integer label map on its volume's grid (TotalSegmentator's output beside
its CT: 0 background, 1..117 organs).  A frame draws the labels it shows as coloured surfaces
(gpu/labels.py): each visible label's mask becomes a smoothed field whose 0.5 level is the
surface (`coverage_field`), so an organ is not a stack of voxel cubes, and its colour is the
label's at the nearest labelled voxel (`colour_ids`).

The request side (`LabelView`, in RenderRequest.labels): `segmentation` (its id), `labels`
(per-label colour, opacity and visibility as text: "5:#ff0000:0.5,7:off"), `show_volume`.
"""

from __future__ import annotations

import colorsys
import json
import re
from dataclasses import dataclass

import numpy as np

from .param import param

MAX_LABELS = 255  # distinct non-zero labels of one segmentation: the ray caster's R8UI index
MAX_LABEL_VALUE = 32767  # a label map is held as a Volume holds integers: int16
NAME_MAX = 64
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
GRID_TOLERANCE_MM = 1e-3  # spacing and origin may differ by float rounding, not more (mm, relative)

_VALUE = r"([1-9][0-9]{0,3}|[12][0-9]{4}|3[01][0-9]{3}|32[0-6][0-9]{2}|327[0-5][0-9]|3276[0-7])"  # 1..32767
_STYLE_ITEM = _VALUE + r":(off|on|#?[0-9a-fA-F]{6}(:(0(\.[0-9]*)?|1(\.0*)?|\.[0-9]+))?)"
STYLES_PATTERN = rf"^({_STYLE_ITEM}(,{_STYLE_ITEM})*)?$"
"""`labels` of a frame: comma-separated `value:#rrggbb[:opacity]`, `value:off`, `value:on`."""
_STYLES = re.compile(STYLES_PATTERN)


class SegmentationError(ValueError):
    """A label file that cannot be a segmentation of this volume (the message says why)."""


@dataclass(frozen=True)
class LabelStyle:
    value: int
    rgb: tuple[float, float, float] | None = None  # None: the label's default colour
    opacity: float = 1.0
    visible: bool = True


def parse_label_styles(text) -> tuple[LabelStyle, ...]:
    """'5:#ff0000:0.5,7:off' -> LabelStyle per value (sorted; a value named twice: the last wins)."""
    if isinstance(text, tuple):
        return text
    text = str(text).strip()
    if not _STYLES.match(text):
        raise ValueError("labels: comma-separated value:#rrggbb[:opacity], value:off or value:on "
                         "(e.g. 5:#ff0000:0.5,7:off)")
    styles: dict[int, LabelStyle] = {}
    for item in filter(None, text.split(",")):
        value, _, rest = item.partition(":")
        v = int(value)
        if not 1 <= v <= MAX_LABEL_VALUE:
            raise ValueError(f"labels: label value {v} outside 1..{MAX_LABEL_VALUE}")
        if rest in ("off", "on"):
            styles[v] = LabelStyle(v, visible=rest == "on")
            continue
        colour, _, opacity = rest.partition(":")
        styles[v] = LabelStyle(v, rgb_of(colour), float(opacity) if opacity else 1.0)
    return tuple(styles[v] for v in sorted(styles))


def format_label_styles(styles: tuple[LabelStyle, ...]) -> str:
    """The inverse of parse_label_styles."""
    out = []
    for s in styles:
        if not s.visible:
            out.append(f"{s.value}:off")
        elif s.rgb is None:
            out.append(f"{s.value}:on")
        else:
            out.append(f"{s.value}:{hex_colour(s.rgb)}" + ("" if s.opacity == 1.0 else f":{s.opacity:g}"))
    return ",".join(out)


@dataclass(frozen=True)
class LabelView:
    """Which segmentation a frame draws, and how (RenderRequest.labels)."""

    segmentation: str | None = param(None, "a segmentation of the volume to draw as lit coloured surfaces "
                                           "(GET /volumes/{id}/segmentations lists them)", pattern=ID_PATTERN)
    styles: tuple[LabelStyle, ...] = param(
        (), "the segmentation's labels: comma-separated value:#rrggbb[:opacity] (opacity 0..1 of each surface "
            "crossed), value:off (hidden) or value:on; labels not named are drawn in their default colour, "
            "opaque", name="labels", front="", parse=parse_label_styles, show=format_label_styles,
        pattern=STYLES_PATTERN)
    show_volume: bool = param(True, "with a segmentation: draw the volume too (false: the labels alone)")

    @property
    def active(self) -> bool:
        return self.segmentation is not None


def labels_key(volume_key: str, segmentation: str) -> str:
    """The renderer key a volume's segmentation is added under (Renderer.add_volume): the render
    thread adds the label map beside its volume, and removing the volume removes it too."""
    return f"{volume_key}{LABELS_KEY_SEP}{segmentation}"


LABELS_KEY_SEP = "/labels/"


# --------------------------------------------------------------------------- a label map's labels
def default_colour(value: int) -> tuple[float, float, float]:
    """A distinct, fairly bright colour per label value (golden-angle hues)."""
    hue = (value * 0.618033988749895) % 1.0
    sat = 0.55 + 0.3 * ((value * 7) % 3) / 2
    return tuple(round(c, 4) for c in colorsys.hsv_to_rgb(hue, sat, 0.95))  # type: ignore[return-value]


def hex_colour(rgb) -> str:
    return "#" + "".join(f"{round(float(c) * 255):02x}" for c in rgb)


def rgb_of(hex_text: str) -> tuple[float, float, float]:
    """'#rrggbb' (or 'rrggbb', already checked) -> (r, g, b) in 0..1: the inverse of hex_colour."""
    h = hex_text.lstrip("#")
    return tuple(int(h[i:i + 2], 16) / 255 for i in (0, 2, 4))  # type: ignore[return-value]


def label_values(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values, voxel counts) of the non-zero labels of an integer label map."""
    data = np.asarray(data)
    counts = np.zeros(1, np.int64)
    for z in range(0, data.shape[0], SLAB):  # a slab at a time: no volume-sized int64 copy
        part = np.bincount(data[z:z + SLAB].ravel().astype(np.intp), minlength=len(counts))
        part[:len(counts)] += counts
        counts = part
    values = np.flatnonzero(counts)
    values = values[values > 0]
    return values, counts[values]


def check_labels(data: np.ndarray) -> np.ndarray:
    """The label map as uint8 or uint16 (what the ray caster's index is made from); raises
    SegmentationError for values that are not labels."""
    data = np.asarray(data)
    if data.dtype.kind == "f":
        if not np.isfinite(data).all() or not np.array_equal(data, np.rint(data)):
            raise SegmentationError("a label map holds whole numbers (0 background, 1, 2, ... the labels); "
                                    "this file holds fractional values: is it an image rather than labels?")
    elif data.dtype.kind not in "ui":
        raise SegmentationError(f"a label map holds whole numbers; this file holds {data.dtype}")
    lo, hi = (float(data.min()), float(data.max())) if data.size else (0.0, 0.0)
    if lo < 0 or hi > MAX_LABEL_VALUE:
        raise SegmentationError(f"label values must lie within 0..{MAX_LABEL_VALUE}; this file holds "
                                f"{lo:g}..{hi:g}")
    out = data.astype(np.uint8 if hi <= 255 else np.uint16)
    values, _ = label_values(out)
    if len(values) == 0:
        raise SegmentationError("the label map holds no label (every voxel is 0, the background)")
    if len(values) > MAX_LABELS:
        raise SegmentationError(f"the label map holds {len(values)} distinct labels; at most {MAX_LABELS} "
                                f"are drawn")
    return out


def grid_difference(labels, volume) -> str | None:
    """What differs between the grids of two voxlight.volume.Volume (None: the same grid):
    shape, spacing, origin or direction, as a sentence for the client."""
    if tuple(labels.shape) != tuple(volume.shape):
        return (f"the label map's grid is {'x'.join(map(str, labels.shape))} voxels, the volume's "
                f"{'x'.join(map(str, volume.shape))}: a segmentation must be on the volume's grid")
    tol = GRID_TOLERANCE_MM * max(1.0, float(max(volume.spacing)))
    if not np.allclose(labels.spacing, volume.spacing, rtol=1e-4, atol=1e-4):
        return (f"the label map's voxel spacing is {_mm(labels.spacing)} mm, the volume's {_mm(volume.spacing)} mm")
    if not np.allclose(np.asarray(labels.direction, float), np.asarray(volume.direction, float), atol=1e-3):
        return "the label map's axes are oriented differently from the volume's (direction cosines differ)"
    if not np.allclose(labels.origin, volume.origin, atol=max(tol, 1e-2 * float(min(volume.spacing)))):
        return (f"the label map's first voxel lies at {_mm(labels.origin)} mm (LPS), the volume's at "
                f"{_mm(volume.origin)} mm: the grids are shifted")
    return None


def _mm(v) -> str:
    return "(" + ", ".join(f"{float(c):.4g}" for c in v) + ")"


def parse_label_table(text: str) -> dict[int, dict]:
    """Label names (and colours) from a sidecar: a JSON object {"1": "spleen", "2": {"name":
    "kidney_right", "color": "#ff0000"}}, or a colour table as 3D Slicer and ITK-SNAP write
    ("value name r g b [a]" per line, 0..255, '#' comments).  {value: {"name", "color"?}};
    raises SegmentationError."""
    text = text.strip()
    out: dict[int, dict] = {}
    if text.startswith("{"):
        try:
            table = json.loads(text)
        except ValueError:
            raise SegmentationError("the label table is not valid JSON") from None
        for key, entry in table.items():
            if not str(key).isdigit():
                raise SegmentationError(f"label table: {str(key)[:20]!r} is not a label value")
            entry = {"name": entry} if isinstance(entry, str) else entry
            if not isinstance(entry, dict) or not isinstance(entry.get("name", ""), str):
                raise SegmentationError(f"label table: label {key}: a name, or an object with name and color")
            item = {"name": _clean_name(entry.get("name", ""))}
            if "color" in entry:
                if not isinstance(entry["color"], str) or not re.match(r"^#?[0-9a-fA-F]{6}$", entry["color"]):
                    raise SegmentationError(f"label table: label {key}: color must be #rrggbb")
                item["color"] = rgb_of(entry["color"])
            out[int(key)] = item
        return out
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if not parts[0].isdigit():
            raise SegmentationError(f"label table line {n}: starts with a label value (value name r g b [a])")
        item: dict = {"name": _clean_name(" ".join(p for p in parts[1:2]))}
        if len(parts) >= 5 and all(p.isdigit() and int(p) <= 255 for p in parts[2:5]):
            item["color"] = tuple(int(p) / 255 for p in parts[2:5])
        out[int(parts[0])] = item
    return out


_SEGMENT_KEY = re.compile(r"^Segment([0-9]{1,4})_(Name|LabelValue|Color)$")


def slicer_segments(header: dict) -> dict[int, dict]:
    """The label table a 3D Slicer segmentation file (.seg.nrrd) carries in its NRRD header:
    SegmentN_Name, SegmentN_LabelValue and SegmentN_Color ("r g b", 0..1), as parse_label_table's
    {value: {"name", "color"?}} (a segment without a whole label value is left out)."""
    segments: dict[str, dict] = {}
    for key, value in header.items():
        m = _SEGMENT_KEY.match(str(key))
        if m:
            segments.setdefault(m.group(1), {})[m.group(2)] = str(value)
    out: dict[int, dict] = {}
    for seg in segments.values():
        if not seg.get("LabelValue", "").strip().isdigit():
            continue
        item: dict = {"name": _clean_name(seg.get("Name", ""))}
        try:
            rgb = tuple(float(c) for c in seg.get("Color", "").split())
        except ValueError:
            rgb = ()
        if len(rgb) == 3 and all(0.0 <= c <= 1.0 for c in rgb):
            item["color"] = rgb
        out[int(seg["LabelValue"])] = item
    return out


def _clean_name(name: str) -> str:
    return "".join(c for c in str(name) if c.isprintable())[:NAME_MAX].strip()


def describe_labels(data: np.ndarray, table: dict[int, dict] | None = None) -> list[dict]:
    """The labels of a checked label map: value, name (from the table, else "label <value>"),
    voxel count and default colour (the table's, else default_colour)."""
    table = table or {}
    values, counts = label_values(data)
    out = []
    for v, n in zip(values.tolist(), counts.tolist()):
        entry = table.get(v, {})
        out.append({"value": v, "name": entry.get("name") or f"label {v}", "voxels": int(n),
                    "color": hex_colour(entry.get("color") or default_colour(v))})
    return out


COLOURS_HEADER = "label_colors"  # a label map Volume's header: its table's colours, JSON {value: "#rrggbb"}


def label_colours(header) -> dict[int, tuple[float, float, float]]:
    """The label table's colours a label map Volume carries in its header (COLOURS_HEADER)."""
    try:
        table = json.loads(dict(header).get(COLOURS_HEADER, "{}"))
    except ValueError:
        return {}
    return {int(v): rgb_of(h) for v, h in table.items()}


def label_volume(labels, volume):
    """A label map file's Volume (voxlight.io.load_volume's) checked against `volume` (grid and
    labels) and held as the renderer takes it: int16 on the volume's grid, its modality SEG.
    Raises SegmentationError saying what is wrong."""
    differs = grid_difference(labels, volume)
    if differs:
        raise SegmentationError(differs)
    return on_grid_of(volume, check_labels(labels.data))


def on_grid_of(volume, data: np.ndarray, name: str = "labels", header=None):
    """A checked label map (check_labels: uint8 or uint16, values up to MAX_LABEL_VALUE) as a Volume on
    `volume`'s grid, as the renderer takes it: int16, modality SEG."""
    from .volume import Volume

    return Volume(data=data.astype(np.int16),
                  spacing=volume.spacing, modality="SEG", direction=volume.direction, origin=volume.origin,
                  name=name, header=header or {})


# --------------------------------------------------------------------------- on a slice
SLICE_FILL = 0.35  # a label's fill over a slice, of its opacity; its outline is drawn at full opacity


def slice_labels(labels, origin_mm, column_mm, row_mm, width: int, height: int) -> np.ndarray:
    """The label map's values at a slice's pixel centres, nearest voxel (int (height, width), 0
    outside): origin + c * column + r * row in mm of the centred LPS frame (voxlight/slices.py's
    SliceGeometry); a slab's labels are its middle plane's."""
    data = labels.data
    size = np.array(data.shape[::-1])
    spacing = np.array(labels.spacing, float)
    start = np.asarray(origin_mm, float) / spacing + size / 2 - 0.5
    dc, dr = np.asarray(column_mm, float) / spacing, np.asarray(row_mm, float) / spacing
    cols, rows = np.arange(width)[None, :], np.arange(height)[:, None]
    index, inside = [], np.ones((height, width), bool)
    for a in range(3):
        v = np.rint(start[a] + cols * dc[a] + rows * dr[a]).astype(np.intp)
        inside &= (v >= 0) & (v < size[a])
        index.append(np.clip(v, 0, size[a] - 1))
    return np.where(inside, data[index[2], index[1], index[0]], 0)


def overlay(grey: np.ndarray, values: np.ndarray, table: np.ndarray, index: dict[int, int]) -> np.ndarray:
    """An 8-bit grey slice (height, width) with the labels at `values` drawn over it (RGB uint8): each
    visible label filled at SLICE_FILL of its opacity and outlined (its pixels with a neighbour of
    another label) at its opacity; `table` and `index` as the ray caster's (style_table, label_index)."""
    lut = np.zeros(int(max(values.max(initial=0), max(index, default=0))) + 1, np.intp)
    for v, i in index.items():
        lut[v] = i
    ids = lut[np.clip(values, 0, len(lut) - 1)]
    style = table[ids]  # (h, w, 4)
    edge = np.zeros(ids.shape, bool)
    edge[:, 1:] |= ids[:, 1:] != ids[:, :-1]
    edge[:, :-1] |= ids[:, :-1] != ids[:, 1:]
    edge[1:] |= ids[1:] != ids[:-1]
    edge[:-1] |= ids[:-1] != ids[1:]
    alpha = style[..., 3] * np.where(edge, 1.0, SLICE_FILL)
    rgb = grey[..., None].astype(np.float32) / 255.0
    out = rgb * (1.0 - alpha[..., None]) + style[..., :3] * alpha[..., None]
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- what the ray caster reads
def label_index(values) -> dict[int, int]:
    """Label value -> its index 1..n in the ray caster's style table (0: background)."""
    return {int(v): i + 1 for i, v in enumerate(sorted(int(v) for v in values))}


def index_map(data: np.ndarray, index: dict[int, int]) -> np.ndarray:
    """uint8 (z, y, x): each voxel's label index (0 background)."""
    lut = np.zeros(int(data.max()) + 1, np.uint8)
    for v, i in index.items():
        if v < len(lut):
            lut[v] = i
    return lut[data]


def _grow_ids(ids: np.ndarray) -> np.ndarray:
    """Background voxels next to a label (6-neighbours) take a neighbour's index."""
    out = ids.copy()
    for axis in range(3):
        for shift in (1, -1):
            rolled = np.roll(ids, shift, axis=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1
            rolled[tuple(edge)] = 0
            take = (out == 0) & (rolled != 0)
            out[take] = rolled[take]
    return out


def colour_ids(ids: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """The index the ray caster colours a sample by (nearest voxel): the visible labels' own,
    grown by a voxel into what is not a visible label, so that the smoothed surface, which lies
    up to half a voxel outside a label's voxels, still finds its colour.  `visible`: bool per
    index (0 included, False)."""
    shown = np.where(visible[ids], ids, 0).astype(np.uint8)
    box = occupied_box(shown > 0, 1)
    if box is not None:  # the labels' box only (grown by the voxel the colour reaches)
        shown[box] = _grow_ids(shown[box])
    return shown


SLAB = 16  # slices of a label map smoothed at a time (bounded temporaries: a 512^2 x 300 CT's is 80 M voxels)


def occupied_box(mask: np.ndarray, margin: int) -> tuple[slice, slice, slice] | None:
    """The box of the True voxels grown by `margin` on every side (within the array), or None."""
    box = []
    for axis in range(3):
        hit = np.flatnonzero(mask.any(axis=tuple(a for a in range(3) if a != axis)))
        if len(hit) == 0:
            return None
        box.append(slice(max(0, hit[0] - margin), min(mask.shape[axis], hit[-1] + 1 + margin)))
    return tuple(box)  # type: ignore[return-value]


def coverage_field(ids: np.ndarray, visible: np.ndarray) -> np.ndarray:
    """uint8 (z, y, x), 0..255: the visible labels' mask smoothed by a [1, 2, 1] / 4 filter twice
    along each axis (about a Gaussian of one voxel; the volume's faces replicated), read trilinearly
    by the ray caster, whose surface is its 0.5 level: a smooth surface through the voxel faces of a
    large label instead of a staircase.  A voxel of a visible label never falls below 0.5 + a bit
    (the max with 0.52 of the mask), so a one-voxel vessel keeps its voxels inside rather than fading
    out.  Computed in the box of the visible labels only, SLAB slices at a time (one organ of a
    512^2 x 300 CT in a fraction of a second, all of TotalSegmentator's in about 2 s)."""
    mask = visible[ids]
    out = np.zeros(ids.shape, np.uint8)
    box = occupied_box(mask, 2)
    if box is None:
        return out
    halo = 2  # two passes of a 3-tap filter
    ys, xs = (np.clip(np.arange(b.start - halo, b.stop + halo), 0, n - 1) for b, n in zip(box[1:], ids.shape[1:]))
    for z0 in range(box[0].start, box[0].stop, SLAB):
        z1 = min(z0 + SLAB, box[0].stop)
        zs = np.clip(np.arange(z0 - halo, z1 + halo), 0, ids.shape[0] - 1)
        field = mask[np.ix_(zs, ys, xs)].astype(np.float32)  # the faces replicated, as edge padding
        for axis in (0, 1, 2, 0, 1, 2):  # each pass keeps the inner part ("valid"): 2 voxels less
            a = np.moveaxis(field, axis, 0)
            field = np.moveaxis(0.25 * a[:-2] + 0.5 * a[1:-1] + 0.25 * a[2:], 0, axis)
        inner = mask[z0:z1, box[1], box[2]]
        field = np.maximum(field, 0.52 * inner)
        out[z0:z1, box[1], box[2]] = np.clip(np.rint(field * 255.0), 0, 255).astype(np.uint8)
    return out


def style_table(values, styles: tuple[LabelStyle, ...], table: dict[int, dict] | None = None) -> np.ndarray:
    """(MAX_LABELS + 1, 4) float32: per index rgb and opacity (0 for a hidden label and index 0)."""
    out = np.zeros((MAX_LABELS + 1, 4), np.float32)
    by_value = {s.value: s for s in styles}
    table = table or {}
    for v, i in label_index(values).items():
        s = by_value.get(v, LabelStyle(v))
        if not s.visible:
            continue
        rgb = s.rgb or table.get(v, {}).get("color") or default_colour(v)
        out[i] = (*rgb, min(max(s.opacity, 0.0), 1.0))
    return out
