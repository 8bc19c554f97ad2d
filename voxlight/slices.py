"""Planar slices of a volume (plain numpy): axial, coronal, sagittal and oblique, thin or a
thick slab (MIP, MinIP, average), windowed to 8-bit grey.  GET /volumes/{id}/slice serves them.

Coordinates are the renderer's `_world` frame (docs/architecture.md, "Conventions"): mm in
LPS with the volume's box centred, so a point picked in a slice is a point of the 3D view.
Pictures are in the radiological orientation:

- axial: seen from the feet, the patient's right on the image's left, anterior at the top
  (image column along +x, row along +y: ``data[k]`` itself);
- coronal: seen from the front, superior at the top (column +x, row -z: ``data[::-1, j, :]``);
- sagittal: seen from the patient's left, anterior on the left, superior at the top
  (column +y, row -z: ``data[::-1, :, i]``);
- oblique: a plane through a point with a normal; its row runs along the projection of the
  row of the axis plane it is nearest (posterior for a plane nearer axial, inferior otherwise),
  its column is row x normal, so the normals of the three planes above give their pictures and
  a tilted plane keeps its neighbour's orientation (`plane_axes`).

Axis planes at the volume's own in-plane spacing are numpy slices of the voxels (nearest
slice, no interpolation); other planes are sampled trilinearly on a grid of the finest spacing.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from .volume import Volume

PLANES = ("axial", "coronal", "sagittal", "oblique")
SLABS = ("mip", "minip", "average")
# (image column, image row) directions in LPS of the three planes; their normal is column x row
AXIS_PLANES = {"axial": ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
               "coronal": ((1.0, 0.0, 0.0), (0.0, 0.0, -1.0)),
               "sagittal": ((0.0, 1.0, 0.0), (0.0, 0.0, -1.0))}
MAX_SLAB_MM = 500.0
CT_WINDOW = (40.0, 400.0)  # level, width: the soft-tissue window a CT slice opens with


class SliceError(ValueError):
    """A slice that cannot be made from the volume (the plane misses it); the message says why."""


@dataclass(frozen=True)
class SliceGeometry:
    """Where the picture lies: pixel (c, r)'s centre is origin + c * column + r * row (mm, the
    centred LPS frame); `normal` = column x row, unit."""

    origin_mm: tuple[float, float, float]
    column_mm: tuple[float, float, float]
    row_mm: tuple[float, float, float]
    normal: tuple[float, float, float]
    width: int
    height: int
    thickness_mm: float
    planes: int
    """Planes reduced into the picture (1: a thin slice)."""

    def describe(self) -> dict:
        return {"origin_mm": list(self.origin_mm), "column_mm": list(self.column_mm),
                "row_mm": list(self.row_mm), "normal": list(self.normal), "width": self.width,
                "height": self.height, "thickness_mm": self.thickness_mm, "planes": self.planes}


def parse_vector(text: str | None, what: str) -> np.ndarray | None:
    """'x,y,z' -> a float vector (None passes through); ValueError naming `what`."""
    if text is None:
        return None
    try:
        v = np.array([float(c) for c in str(text).split(",")])
    except ValueError:
        raise ValueError(f"{what} must be numbers separated by commas, got {text!r}") from None
    if len(v) not in (1, 3) or not np.isfinite(v).all():
        raise ValueError(f"{what} must be one number (mm along the normal) or three, x,y,z in mm, got {text!r}")
    return v


def plane_axes(normal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(column, row, normal) unit vectors of an oblique plane (the module's docstring)."""
    n = np.asarray(normal, float)
    largest = float(np.abs(n).max())
    if not largest > 0:
        raise ValueError("normal must be a non-zero vector x,y,z")
    n = n / largest  # no overflow in the norm of 1e308,0,0
    n /= np.linalg.norm(n)
    nearer_axial = abs(n[2]) >= max(abs(n[0]), abs(n[1]))
    down = np.array([0.0, 1.0, 0.0]) if nearer_axial else np.array([0.0, 0.0, -1.0])
    row = down - n * float(down @ n)
    row /= np.linalg.norm(row)
    column = np.cross(row, n)
    return column, row, n


def _axis_of(direction) -> int:
    return int(np.argmax(np.abs(direction)))


def make_slice(volume: Volume, plane: str, position=None, normal=None, thickness_mm: float = 0.0,
               slab: str = "mip", max_size: int = 2048) -> tuple[np.ndarray, SliceGeometry]:
    """The slice's values (float32 (height, width), NaN outside the volume) and where it lies.

    `position`: a point (3 numbers, mm) the plane passes through, or one number, mm along the
    normal from the volume's centre; default the centre.  `normal` only for `oblique`.
    `thickness_mm` > 0: a slab of that thickness centred on the plane, reduced by `slab`."""
    if plane not in PLANES:
        raise ValueError(f"plane must be one of {', '.join(PLANES)}, got {plane!r}")
    if slab not in SLABS:
        raise ValueError(f"slab must be one of {', '.join(SLABS)}, got {slab!r}")
    if not 0 <= thickness_mm <= MAX_SLAB_MM:
        raise ValueError(f"thickness must be within 0..{MAX_SLAB_MM:g} mm")
    if plane == "oblique":
        if normal is None:
            raise ValueError("an oblique plane needs its normal=x,y,z")
        column, row, n = plane_axes(normal)
    else:
        if normal is not None:
            raise ValueError(f"normal is for plane=oblique; the {plane} plane has its own")
        column, row = (np.array(v) for v in AXIS_PLANES[plane])
        n = np.cross(column, row)
    extent = np.array(volume.extent_mm)
    spacing = np.array(volume.spacing, float)
    pos = np.zeros(3) if position is None else np.asarray(position, float)
    point = n * float(pos[0]) if pos.size == 1 else pos
    depth = float(point @ n)  # the plane's offset from the centre along n
    reach = float(np.abs(n) @ extent) / 2  # the box's half depth along n
    if abs(depth) > reach + 1e-6:
        raise SliceError(f"position {depth:.1f} mm along the normal lies outside the volume "
                         f"(-{reach:.1f}..{reach:.1f} mm)")
    reduce = {"mip": np.max, "minip": np.min, "average": np.mean}[slab]

    c_axis, r_axis = _axis_of(column), _axis_of(row)
    if plane != "oblique" and np.isclose(spacing[c_axis], spacing[r_axis]) and \
            max(volume.shape[c_axis], volume.shape[r_axis]) <= max_size:
        return _voxel_slice(volume, plane, depth, thickness_mm, reduce, column, row, n)

    # a grid of the finest in-plane spacing (of the finest overall for an oblique plane) over the
    # plane's section of the box, coarser if it would exceed max_size pixels a side
    step = float(min(spacing[c_axis], spacing[r_axis]) if plane != "oblique" else spacing.min())
    centre = n * depth
    section = box_section(extent, n, depth) - centre
    cu, rv = section @ column, section @ row
    span = max(cu.max() - cu.min(), rv.max() - rv.min())
    step = max(step, span / max_size)
    width = max(1, int(np.ceil((cu.max() - cu.min()) / step)))
    height = max(1, int(np.ceil((rv.max() - rv.min()) / step)))
    origin = (centre + column * (cu.min() + cu.max() - (width - 1) * step) / 2
              + row * (rv.min() + rv.max() - (height - 1) * step) / 2)
    depth_step = float(spacing.min())
    planes = max(1, int(round(thickness_mm / depth_step)))
    offsets = (np.arange(planes) - (planes - 1) / 2) * depth_step
    stack = [sample(volume, origin + n * o, column * step, row * step, width, height) for o in offsets]
    with np.errstate(all="ignore"):
        values = stack[0] if planes == 1 else _reduce_nan(np.stack(stack), reduce)
    geometry = SliceGeometry(tuple(origin.tolist()), tuple((column * step).tolist()),
                             tuple((row * step).tolist()), tuple(n.tolist()), width, height,
                             planes * depth_step if thickness_mm else 0.0, planes)
    return values.astype(np.float32), geometry


def box_section(extent, n, depth: float) -> np.ndarray:
    """The corners of the polygon where the plane n . p = depth cuts the box of `extent` (mm,
    centred): where it crosses the box's 12 edges (both ends of an edge that lies in it)."""
    corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T * np.asarray(extent) / 2
    found = []
    for a in range(8):
        for b in range(a + 1, 8):
            if np.count_nonzero(corners[a] != corners[b]) != 1:
                continue  # not an edge
            d0, d1 = corners[a] @ n - depth, corners[b] @ n - depth
            if d0 == d1 == 0:
                found += [corners[a], corners[b]]
            elif d0 * d1 <= 0 and d0 != d1:
                found.append(corners[a] + d0 / (d0 - d1) * (corners[b] - corners[a]))
    return np.array(found) if found else np.zeros((1, 3)) + n * depth


def _reduce_nan(stack: np.ndarray, reduce) -> np.ndarray:
    """`reduce` over the planes, ignoring samples outside the volume (NaN where all are)."""
    nan_reduce = {np.max: np.nanmax, np.min: np.nanmin, np.mean: np.nanmean}[reduce]
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN pixel stays NaN
        return nan_reduce(stack, axis=0)


def _voxel_slice(volume: Volume, plane: str, depth: float, thickness_mm: float, reduce, column, row, n):
    """An axis plane as numpy slices of the voxels: the nearest slice, or the slab's slices."""
    data = volume.data  # [z, y, x]
    spacing = np.array(volume.spacing, float)
    extent = np.array(volume.extent_mm)
    axis = _axis_of(n)  # x 0, y 1, z 2
    sign = float(np.sign(n[axis]))
    count = volume.shape[axis]
    along = sign * depth + extent[axis] / 2  # mm from the box's low face along the axis
    k0 = int(np.clip(np.floor(along / spacing[axis]), 0, count - 1))
    planes = max(1, int(round(thickness_mm / spacing[axis]))) if thickness_mm else 1
    lo = max(0, k0 - (planes - 1) // 2)
    hi = min(count, lo + planes)
    taken = {2: data[lo:hi], 1: data[:, lo:hi, :], 0: data[:, :, lo:hi]}[axis]
    values = reduce(taken, axis=2 - axis) if hi - lo > 1 else np.take(taken, 0, axis=2 - axis)
    if plane != "axial":
        values = values[::-1]  # rows run inferior
    values = np.asarray(values, np.float32)
    c_axis, r_axis = _axis_of(column), _axis_of(row)
    origin = np.zeros(3)
    for a, d in ((c_axis, column), (r_axis, row)):
        origin[a] = float(np.sign(d[a])) * (spacing[a] / 2 - extent[a] / 2)
    origin[axis] = (lo + hi) / 2 * spacing[axis] - extent[axis] / 2
    geometry = SliceGeometry(tuple(origin.tolist()), tuple((column * spacing[c_axis]).tolist()),
                             tuple((row * spacing[r_axis]).tolist()), tuple(n.tolist()),
                             values.shape[1], values.shape[0],
                             (hi - lo) * float(spacing[axis]) if thickness_mm else 0.0, hi - lo)
    return values, geometry


def sample(volume: Volume, origin_mm, column_mm, row_mm, width: int, height: int) -> np.ndarray:
    """Trilinear values (float32 (height, width)) at origin + c * column + r * row (mm, the
    centred LPS frame) for pixel (c, r); NaN outside the volume."""
    data = volume.data
    nz, ny, nx = data.shape
    size = (nx, ny, nz)
    spacing = np.array(volume.spacing, float)
    # per axis, the voxel coordinate (voxel i's centre at i) is linear in c and r
    start = np.asarray(origin_mm, float) / spacing + np.array(size) / 2 - 0.5
    dc, dr = np.asarray(column_mm, float) / spacing, np.asarray(row_mm, float) / spacing
    cols = np.arange(width, dtype=np.float32)[None, :]
    rows = np.arange(height, dtype=np.float32)[:, None]
    flat = data.reshape(-1)
    index = np.zeros((height, width), np.intp)
    inside = np.ones((height, width), bool)
    fractions, offsets = [], []
    stride = 1
    for a in range(3):
        v = np.float32(start[a]) + cols * np.float32(dc[a]) + rows * np.float32(dr[a])
        inside &= (v >= -0.5) & (v <= size[a] - 0.5)
        v = np.clip(v, 0, size[a] - 1)
        i0 = np.minimum(v.astype(np.intp), max(size[a] - 2, 0))  # v >= 0: truncation is floor
        fractions.append(np.clip(v - i0, 0, 1).astype(np.float32))
        index = index + i0 * stride
        offsets.append(stride if size[a] > 1 else 0)
        stride *= size[a]
    fx, fy, fz = fractions
    ox, oy, oz = offsets

    def lerp_x(i):
        a = flat[i].astype(np.float32)
        return a + fx * (flat[i + ox] - a)

    def lerp_xy(i):
        a = lerp_x(i)
        return a + fy * (lerp_x(i + oy) - a)

    low = lerp_xy(index)
    out = low + fz * (lerp_xy(index + oz) - low)
    out[~inside] = np.nan
    return out


_default_windows: "weakref.WeakKeyDictionary[Volume, tuple[float, float]]" = weakref.WeakKeyDictionary()


def default_window(volume: Volume) -> tuple[float, float]:
    """(level, width) a slice opens with: CT's soft-tissue window; otherwise the 1st to 99.5th
    percentile of the voxels (a sample of them; kept per volume)."""
    if volume.modality == "CT":
        return CT_WINDOW
    found = _default_windows.get(volume)
    if found is None:
        step = max(1, round((volume.data.size / 2_000_000) ** (1 / 3)))
        lo, hi = (float(v) for v in np.percentile(volume.data[::step, ::step, ::step], (1.0, 99.5)))
        found = ((lo + hi) / 2, max(hi - lo, 1e-3))
        _default_windows[volume] = found
    return found


def windowed(values: np.ndarray, level: float, width: float) -> np.ndarray:
    """8-bit grey: level - width/2 black, level + width/2 white, linear between; outside the
    volume (NaN) black."""
    grey = (values - (level - width / 2)) * (255.0 / width)
    grey = np.nan_to_num(grey, nan=0.0)
    return np.clip(np.rint(grey), 0, 255).astype(np.uint8)
