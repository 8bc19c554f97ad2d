"""Where an illumination field lives on the GPU: a dense grid or a packed
block atlas (flat blocking: docs/architecture.md, "Blocks and levels of detail").

Every pass iterates over *targets*: a target is a box of cells with an
origin and a per-axis stride in the voxel-centre coordinates of a grid (voxel
i's centre at i + 0.5) and an offset in the output texture.  The pass
evaluates its integral at `p_tex = (origin + l * stride) / grid` for each
cell l and stores it at `offset + l` (shaders/include/illum_pass.glsl).

- Dense: one target covering the grid, stride 1, origin 0.5.
- Atlas: one target per non-empty block at its level of detail L = 1, 2, 4, 8,
  stored with the per-axis voxel strides s = gpu.blocks.axis_strides(L, spacing)
  (cells about L times the finest spacing on every axis: the CT head's 1 x 1 x 2 mm
  voxels at level 2 are stored at (2, 2, 1), 2 mm cells, not 2 x 2 x 4 mm).  A
  block of B^3 voxels stores (B/s + 2) cells per axis: n = B/s samples at the
  centres of its voxel groups (the *interior*, cells 1..n) plus a one-cell *apron*
  on each side, at the positions just outside the block (cells 0 and n + 1), so
  that trilinear filtering of the atlas is continuous up to the block faces.
  Blocks of one level are packed as boxes in a z-slab of the atlas.  The index
  texture (RGBA16UI, one texel per block) holds the atlas cell offset xyz and the
  stride code sx | sy << 4 | sz << 8 (0 = empty block; shaders/include/lod.glsl);
  `shaders/include/illumination.glsl` maps p_tex to an atlas coordinate with it.

  The passes evaluate their integrals at the interior cells only
  (`dispatch(..., part="interior")`); the apron is then filled by copying
  (shaders/illum_apron.comp, `passes.fill_aprons`).  An apron cell's position
  lies in a face, edge or corner neighbour block (the neighbour along every
  axis where the cell is on the apron).  If that block is stored at the same
  strides, the position is one of its interior cell centres and that cell is
  copied: exact.  If it is stored at other strides (another level of detail),
  it is read there trilinearly from its interior cells (the position clamped to
  them), so that both sides of the face interpolate towards each other's light
  (a copy of the block's own cell drew a seam where two levels met).  Otherwise
  (the neighbour is empty or outside the volume) the block's own nearest
  interior cell is copied (l clamped to 1..n): constant extrapolation over half
  a cell, next to transparent tissue.  (At the volume's faces at stride 1 that
  is what the old clamp of the apron position onto the voxel centres gave
  anyway.)  The apron pass reads interior cells only and
  writes apron cells only, so it is race-free in one dispatch.  The dense
  layout has no apron.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import moderngl
import numpy as np

from ..blocks import LODS, axis_strides, stride_code
from ..context import release_fields

CHUNK = 65535 * 64  # items per dispatch (64 invocations per work group)
TARGET_ROW = 1024  # targets per row of a group's target table (illum_pass.glsl load_target)
MAX_DISPATCH = 65535  # work groups along one dispatch dimension


@dataclass
class TargetGroup:
    """Targets with the same cell box and strides.  On the GPU a table (RGBA32UI texture, one
    texel a target, TARGET_ROW a row: llvmpipe fetches a texel far faster than it loads a
    struct from a storage buffer) holds x = (2 origin.x + 16) | (2 origin.y + 16) << 16,
    y = (2 origin.z + 16) | stride code << 16, z = offset.x | offset.y << 16, w = offset.z
    (origins are multiples of 1/2 voxel; the stride code as in the index texture)."""

    cells: tuple[int, int, int]  # stored cells per target, apron included
    origin: np.ndarray  # (n, 3) float32: voxel-centre position of cell 0
    offset: np.ndarray  # (n, 4) int32
    stride: tuple[int, int, int] = (1, 1, 1)  # voxels per cell along x, y, z
    table: moderngl.Texture | None = None
    apron: int = 0  # 1: each target is a box with a one-cell apron (atlas blocks)

    @property
    def count(self) -> int:
        return len(self.origin)

    @property
    def interior(self) -> tuple[int, int, int]:
        """Cells per target the passes evaluate (the apron excluded)."""
        return tuple(int(c) - 2 * self.apron for c in self.cells)

    @property
    def items(self) -> int:
        """Stored cells, apron included."""
        cx, cy, cz = self.cells
        return self.count * cx * cy * cz

    @property
    def interior_items(self) -> int:
        cx, cy, cz = self.interior
        return self.count * cx * cy * cz

    def packed(self) -> np.ndarray:
        """The table's texels (count, 4) uint32."""
        o2 = np.rint(2.0 * self.origin.astype(np.float64)) + 16
        code = stride_code(self.stride)
        off = self.offset[:, :3].astype(np.int64)
        if (o2.min(initial=0) < 0 or o2.max(initial=0) > 0xFFFF or off.min(initial=0) < 0
                or off.max(initial=0) > 0xFFFF or not all(1 <= v <= 8 for v in self.stride)):
            raise ValueError("illumination targets out of the packed table's range")
        o2 = o2.astype(np.int64)
        out = np.empty((self.count, 4), np.uint32)
        out[:, 0] = o2[:, 0] | (o2[:, 1] << 16)
        out[:, 1] = o2[:, 2] | (code << 16)
        out[:, 2] = off[:, 0] | (off[:, 1] << 16)
        out[:, 3] = off[:, 2]
        return out

    def upload(self, ctx: moderngl.Context) -> None:
        rows = -(-self.count // TARGET_ROW)
        raw = np.zeros((rows * TARGET_ROW, 4), np.uint32)
        raw[: self.count] = self.packed()
        width = TARGET_ROW if rows > 1 else max(1, self.count)
        self.table = ctx.texture((width, rows), 4, raw[: width * rows].tobytes(), dtype="u4")
        self.table.filter = (moderngl.NEAREST, moderngl.NEAREST)

    @property
    def table_bytes(self) -> int:
        return 0 if self.table is None else self.table.width * self.table.height * 16


@dataclass
class Layout:
    kind: str  # "dense" or "atlas"
    grid: tuple[int, int, int]  # (nx, ny, nz): p_tex = pos / grid
    dims: tuple[int, int, int]  # texture size (w, h, d) of a field in this layout
    groups: list[TargetGroup]
    block: int = 0
    lod: np.ndarray | None = None  # (bz, by, bx) level of detail per block, 0 = empty
    index: moderngl.Texture3D | None = None
    stored_voxels: int = 0  # cells excluding aprons (= the cells the passes evaluate)
    released: bool = field(default=False, init=False)

    @property
    def cells(self) -> int:
        return int(np.prod(self.dims))

    @property
    def nbytes(self) -> int:
        """GPU bytes owned by the layout itself (index texture + target tables)."""
        n = sum(g.table_bytes for g in self.groups)
        if self.index is not None:
            n += int(np.prod(self.index.size)) * 8
        return n

    def texture(self, ctx: moderngl.Context, components: int, dtype: str) -> moderngl.Texture3D:
        tex = ctx.texture3d(self.dims, components, dtype=dtype)
        tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        tex.repeat_x = tex.repeat_y = tex.repeat_z = False
        return tex

    def release(self) -> None:
        if self.released:
            return
        for g in self.groups:
            release_fields(g, "table")
        release_fields(self, "index")
        self.released = True


def dense_layout(ctx: moderngl.Context, dims: tuple[int, int, int]) -> Layout:
    dims = tuple(int(d) for d in dims)
    g = TargetGroup(dims, np.array([[0.5, 0.5, 0.5]], np.float32), np.zeros((1, 4), np.int32))
    g.upload(ctx)
    return Layout("dense", dims, dims, [g], stored_voxels=int(np.prod(dims)))


def _pack(counts: dict[int, int], boxes: dict[int, tuple[int, int, int]],
          max_size: int) -> tuple[int, dict[int, int], int]:
    """Square atlas width W and per-level slab z start; returns (W, z0 per level, depth)."""
    cells = sum(counts[lv] * int(np.prod(boxes[lv])) for lv in counts)
    big = max(max(boxes[lv][:2]) for lv in counts)
    w = max(big, int(np.ceil(np.cbrt(cells))))
    while True:
        z0, depth = {}, 0
        for lv in sorted(counts):
            ex, ey, ez = boxes[lv]
            layers = -(-counts[lv] // ((w // ex) * (w // ey)))
            z0[lv] = depth
            depth += layers * ez
        if depth <= max_size or w >= max_size:
            if depth > max_size:
                raise MemoryError(f"illumination atlas of {cells} cells does not fit {max_size}^3")
            return w, z0, depth
        w = min(max_size, int(w * 1.25) + 1)


def atlas_layout(ctx: moderngl.Context, block: int, lod: np.ndarray, grid: tuple[int, int, int],
                 max_size: int = 2048, spacing=None) -> Layout:
    """Pack the non-empty blocks (lod > 0: levels from gpu.blocks.LODS, stored at
    axis_strides(level, spacing)) into an atlas.

    `lod` is indexed (bz, by, bx) like BlockTable arrays; `grid` is the volume's (nx, ny, nz).
    """
    lod = np.asarray(lod, np.int32)
    if any(block % s for s in LODS):
        raise ValueError(f"block size {block} must be a multiple of {max(LODS)}")
    strides = {lv: axis_strides(lv, spacing) for lv in LODS}
    boxes = {lv: tuple(block // s + 2 for s in strides[lv]) for lv in LODS}
    present = {lv: int((lod == lv).sum()) for lv in LODS if (lod == lv).any()}
    bz, by, bx = lod.shape
    index = np.zeros((bz, by, bx, 4), np.uint16)
    groups = []
    stored = 0
    if not present:  # nothing visible: a 1-cell atlas keeps the samplers valid
        w, depth, z0 = 1, 1, {}
    else:
        w, z0, depth = _pack(present, boxes, max_size)
    for lv in sorted(present):
        (ex, ey, ez), st = boxes[lv], strides[lv]
        per_x, per_y = w // ex, w // ey
        kz, ky, kx = np.nonzero(lod == lv)
        n = len(kz)
        slot = np.arange(n)
        ox = (slot % per_x) * ex
        oy = ((slot // per_x) % per_y) * ey
        oz = z0[lv] + (slot // (per_x * per_y)) * ez
        org = np.empty((n, 3), np.float32)
        org[:, 0] = kx * block - 0.5 * st[0]
        org[:, 1] = ky * block - 0.5 * st[1]
        org[:, 2] = kz * block - 0.5 * st[2]
        off = np.zeros((n, 4), np.int32)
        off[:, 0], off[:, 1], off[:, 2] = ox, oy, oz
        index[kz, ky, kx, 0], index[kz, ky, kx, 1], index[kz, ky, kx, 2] = ox, oy, oz
        index[kz, ky, kx, 3] = stride_code(st)
        g = TargetGroup((ex, ey, ez), org, off, st, apron=1)
        g.upload(ctx)
        groups.append(g)
        stored += n * int(np.prod([block // s for s in st]))
    idx_tex = ctx.texture3d((bx, by, bz), 4, index.tobytes(), dtype="u2")
    idx_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
    idx_tex.repeat_x = idx_tex.repeat_y = idx_tex.repeat_z = False
    return Layout("atlas", tuple(int(g) for g in grid), (w, w if present else 1, depth), groups,
                  block=block, lod=lod, index=idx_tex, stored_voxels=stored)
