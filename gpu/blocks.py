"""Flat blocking (docs/architecture.md, "Blocks and levels of detail"): blocks of B^3 voxels with min/max,
TF-dependent empty flags and a per-block level of detail.

Plain numpy; `VolumeGPU` uploads the tables as small textures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK = 16
LODS = (1, 2, 4, 8)  # levels of detail of a block's illumination storage: full, 1/2, 1/4, 1/8


def axis_strides(level: int, spacing=None) -> tuple[int, int, int]:
    """The voxel stride along x, y, z of a block stored at `level` (1, 2, 4, 8): its cells are
    about `level` times the finest voxel spacing on every axis, so no axis is stored coarser
    than the others need.  CT head (1 x 1 x 2 mm): level 2 is (2, 2, 1) = 2 mm cells, where an
    isotropic stride 2 would make them 2 x 2 x 4 mm.  Strides are powers of two from 1 to 8."""
    if spacing is None:
        return (level,) * 3
    sp = np.asarray(spacing, np.float64)
    ratio = level * float(sp.min()) / sp
    return tuple(int(min(8, max(1, 2 ** round(float(np.log2(r)))))) for r in ratio)


def stride_code(stride) -> int:
    """A per-axis stride packed as x | y << 4 | z << 8 (shaders/include/lod.glsl decodes it)."""
    sx, sy, sz = (int(v) for v in stride)
    return sx | (sy << 4) | (sz << 8)


def _block_reduce(data: np.ndarray, block: int, fn, pair) -> np.ndarray:
    """Per-block reduction with a one-voxel apron on every side, one axis at a
    time (min/max over a box is separable): trilinear samples near a block
    face read the neighbouring block's first voxel."""
    out = data
    for axis in range(3):
        a = np.moveaxis(out, axis, 0)
        n = a.shape[0]
        nb = -(-n // block)
        if nb * block > n:
            a_pad = np.concatenate([a, np.repeat(a[-1:], nb * block - n, axis=0)])
        else:
            a_pad = a
        red = fn(a_pad.reshape((nb, block) + a.shape[1:]), axis=1)
        before = a[np.maximum(np.arange(nb) * block - 1, 0)]      # voxel B*b - 1
        after = a[np.minimum((np.arange(nb) + 1) * block, n - 1)]  # voxel B*(b+1)
        out = np.moveaxis(pair(pair(red, before), after), 0, axis)
    return out


def _group_reduce(table: np.ndarray, k: int, pair) -> np.ndarray:
    """Reduce groups of k entries along every axis (the last group may be shorter)."""
    out = table
    for axis in range(3):
        a = np.moveaxis(out, axis, 0)
        n = a.shape[0]
        starts = np.arange(0, n, k)
        out = np.moveaxis(pair.reduceat(a, starts, axis=0), 0, axis)
    return out


MAX_EMPTY_RADIUS = 255  # stored as R8UI


def dilated(mask: np.ndarray) -> np.ndarray:
    """A boolean block grid grown by one block in every direction (the 3^3 neighbourhood,
    separable: one axis at a time)."""
    grown = np.asarray(mask, bool)
    for axis in range(grown.ndim):
        lo = tuple(slice(None, -1) if i == axis else slice(None) for i in range(grown.ndim))
        hi = tuple(slice(1, None) if i == axis else slice(None) for i in range(grown.ndim))
        b = grown.copy()
        b[hi] |= grown[lo]
        b[lo] |= grown[hi]
        grown = b
    return grown


def empty_radius(occupied: np.ndarray) -> np.ndarray:
    """uint8 per block: its Chebyshev distance to the nearest occupied block
    (0 where occupied, capped at 255).  A block at distance r has only empty
    blocks within distance r - 1, the cube of (2r - 1)^3 blocks centred on
    it, so a ray may leap to that cube's exit in one step."""
    reached = np.asarray(occupied, bool).copy()
    radius = np.full(reached.shape, MAX_EMPTY_RADIUS, np.uint8)
    radius[reached] = 0
    if not reached.any():
        return radius
    for r in range(1, MAX_EMPTY_RADIUS):
        if reached.all():
            break
        grown = dilated(reached)
        radius[grown & ~reached] = r
        reached = grown
    return radius


# The ray caster leaps over blocks finer than the skip blocks the other passes use: most of the
# samples it fetched in occupied 8^3 blocks were transparent (CT head, CT-Bone: 68 %); 2^3 blocks
# leave 40 % fewer samples to fetch (BENCHMARKS.md, "Speed against VTK, round 3").  The finest
# edge whose grid stays within LEAP_MAX_BLOCKS (a TF change builds its table: 20-45 ms for the
# CT head's 0.9 M blocks), for volumes up to LEAP_MAX_VOXELS: the finer table's build at open
# costs about 10 ms a million voxels more than the 8^3 one (a 512x512x400 CT: 0.9 -> 3.0 s at
# 4^3), so larger volumes (gpu/levels.py's) leap in the 8^3 skip blocks as before.
LEAP_BLOCKS = (2, 4, 8)
LEAP_MAX_BLOCKS = 1 << 21
LEAP_MAX_VOXELS = 1 << 25


def leap_block(shape) -> int:
    """The edge of the ray caster's leap blocks for a volume of `shape` (any axis order)."""
    if int(np.prod([int(n) for n in shape])) > LEAP_MAX_VOXELS:
        return LEAP_BLOCKS[-1]
    for b in LEAP_BLOCKS:
        if int(np.prod([-(-int(n) // b) for n in shape])) <= LEAP_MAX_BLOCKS:
            return b
    return LEAP_BLOCKS[-1]


def visible_spans(tf) -> tuple[np.ndarray, np.ndarray]:
    """Closed value intervals (starts, ends; sorted, disjoint) whose union holds every value the
    TF gives opacity: its linear pieces with an opaque end, and beyond the end points when those
    are opaque (np.interp holds them)."""
    xs, a = tf.points[:, 0].astype(np.float64), tf.points[:, 4]
    spans = [[-np.inf, xs[0]]] if a[0] > 0 else []
    spans += [[xs[i], xs[i + 1]] for i in range(len(xs) - 1) if a[i] > 0 or a[i + 1] > 0]
    spans += [[xs[-1], np.inf]] if a[-1] > 0 else []
    merged: list[list[float]] = []
    for lo, hi in spans:
        if merged and lo <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], hi)
        else:
            merged.append([lo, hi])
    starts, ends = (np.array([m[i] for m in merged], np.float64) for i in (0, 1))
    return starts, ends


def touches_visible(tf, lo: np.ndarray, hi: np.ndarray, pad: float) -> np.ndarray:
    """bool: [lo - pad, hi + pad] meets one of the TF's visible spans.  Never False where
    tf.max_alpha_in(lo, hi, pad) > 0 (it may be True where the interval only touches a span's
    transparent end); two searches a block, where the exact maximum took 60 ms a million."""
    starts, ends = visible_spans(tf)
    lo = np.asarray(lo, np.float64) - pad
    hi = np.asarray(hi, np.float64) + pad
    if len(starts) == 0:
        return np.zeros(lo.shape, bool)
    j = np.minimum(np.searchsorted(ends, lo, side="left"), len(ends) - 1)  # the first span ending at or after lo
    return (ends[j] >= lo) & (starts[j] <= hi) | np.isnan(lo) | np.isnan(hi)


def refined(coarse: np.ndarray, k: int, shape) -> np.ndarray:
    """A coarse block grid's values on the grid of blocks k times finer, of `shape` (z, y, x)."""
    fine = np.repeat(np.repeat(np.repeat(coarse, k, 0), k, 1), k, 2)
    return fine[: shape[0], : shape[1], : shape[2]]


def leap_radius(occupied: np.ndarray, coarse_radius: np.ndarray, k: int) -> np.ndarray:
    """`empty_radius(occupied)` where it is at most k, a lower bound of it elsewhere, for a fine
    block grid whose k^3 blocks make the blocks of `coarse_radius` (= empty_radius of the coarse
    occupancy).  Exact dilation over the whole fine grid took 0.17 s a TF on the CT head's 2^3
    blocks; k steps and the coarse bound take a fraction of that.  A fine block not reached in k
    steps is more than k blocks from any occupied one, and every occupied fine block lies in an
    occupied coarse block, R >= 1 coarse blocks away, so at least (R - 1) k + 1 fine ones away:
    a lower bound only shortens a leap, it never leaps over anything occupied."""
    bound = np.clip((coarse_radius.astype(np.int32) - 1) * k + 1, k + 1, MAX_EMPTY_RADIUS).astype(np.uint8)
    radius = refined(bound, k, occupied.shape).copy()
    reached = np.asarray(occupied, bool)
    radius[reached] = 0
    for r in range(1, k + 1):
        grown = dilated(reached)
        radius[grown & ~reached] = r
        reached = grown
    return radius


def main_components(mask: np.ndarray, share: float = 0.05) -> np.ndarray:
    """The 26-connected components of a boolean block grid with at least `share` of the
    largest one's blocks (all False if none); labelled by SimpleITK (a speckled 64^3 grid in
    20 ms, where a numpy flood fill took seconds).

    Framing uses it (VolumeGPU.tf_textures): a CT table or a stray bright voxel the TF makes
    visible is a small component of its own and does not widen the box of the anatomy, while
    bones apart from each other (a femur and a tibia) all count."""
    import SimpleITK as sitk

    mask = np.asarray(mask, bool)
    if not mask.any():
        return np.zeros_like(mask)
    labels = sitk.GetArrayFromImage(sitk.ConnectedComponent(sitk.GetImageFromArray(mask.astype(np.uint8)), True))
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return (sizes >= share * sizes.max())[labels] & mask


@dataclass(frozen=True)
class BlockTable:
    block: int
    vmin: np.ndarray  # (bz, by, bx) physical min over the block and its apron
    vmax: np.ndarray

    @classmethod
    def build(cls, data: np.ndarray, block: int = BLOCK) -> "BlockTable":
        lo = _block_reduce(data, block, np.min, np.minimum)
        hi = _block_reduce(data, block, np.max, np.maximum)
        # C order: a TF's occupancy reads them flat (ravel() of the reduction's strided result copied)
        return cls(block, np.ascontiguousarray(lo, np.float32), np.ascontiguousarray(hi, np.float32))

    def coarsened(self, block: int) -> "BlockTable":
        """The table for blocks `block` = k * self.block, from this one: a coarse block with its
        apron is exactly the union of its k^3 fine blocks with theirs (voxels kB*b - 1 ..
        kB*(b+1) along each axis), so this equals build(data, block) at a fraction of the cost."""
        k, rem = divmod(block, self.block)
        if rem or k < 1:
            raise ValueError(f"block {block} is not a multiple of {self.block}")
        if k == 1:
            return self
        return BlockTable(block, _group_reduce(self.vmin, k, np.minimum), _group_reduce(self.vmax, k, np.maximum))

    @property
    def grid(self) -> tuple[int, int, int]:
        """(bx, by, bz): block counts along x, y, z."""
        bz, by, bx = self.vmin.shape
        return (bx, by, bz)

    def occupancy(self, tf, margin: float = 0.0, within: np.ndarray | None = None) -> np.ndarray:
        """bool (bz, by, bx): True where the TF gives the block any opacity.

        `margin` widens each block's value range: the GPU's tables are sampled
        with linear filtering, which spreads opacity by up to a table bin.  `within`: a bool grid
        of the blocks that may be occupied (those in a coarser table's occupied blocks, whose
        ranges hold theirs; the leap table's 2^3 blocks: a third of the CT head's under
        CT-Bone); the others are not looked at, and these by `touches_visible` (3-5x faster, as
        occupied or more: a TF change waits for the finest table)."""
        extra = getattr(tf, "occupied_blocks", None)  # blocks a TF occupies besides its values' (gpu/labels.py)
        if within is None:
            occupied = tf.max_alpha_in(self.vmin.ravel(), self.vmax.ravel(), pad=margin) > 0
        else:
            idx = np.flatnonzero(within)
            occupied = np.zeros(self.vmin.size, bool)
            occupied[idx] = touches_visible(tf, self.vmin.ravel()[idx], self.vmax.ravel()[idx], margin)
        occupied = occupied.reshape(self.vmin.shape)
        return occupied | extra(self.block) if extra is not None else occupied

    def levels_of_detail(self, tf, budget_voxels: int | None = None, margin: float = 0.0,
                         spacing=None) -> np.ndarray:
        """Per-block level of detail (1, 2, 4, 8; 0 = empty) for illumination storage; a level's
        per-axis voxel strides are `axis_strides(level, spacing)`.

        Blocks start at full resolution; when the non-empty blocks do not fit the budget (stored
        cells), blocks are coarsened one level at a time: the interior ones first (those with no
        empty neighbour: the rays reach them through the anatomy's outer surface), each group
        least significant (lowest peak opacity) first, and never to more than twice a
        neighbour's stride (a block next to one two levels finer drew a seam: the MR head's
        scalp had bright streaks where level-4 blocks met level-1 ones).  The coarsening sweeps the
        order once a level, so while it coarsens to level L every other non-empty block is at L or
        L / 2: the neighbour rule holds by construction.  Vectorised (a Python loop over the blocks
        took ~1 s per TF for 128k blocks): a sweep stops at the first block before which the total
        is within the budget, found on the running sum of the cells each block gives up.
        """
        occ = self.occupancy(tf, margin)
        lod = np.where(occ, 1, 0).astype(np.int32)
        if budget_voxels is None:
            return lod
        cells = {lv: int(np.prod([self.block // s for s in axis_strides(lv, spacing)])) for lv in LODS}
        significance = tf.max_alpha_in(self.vmin.ravel(), self.vmax.ravel()).reshape(occ.shape)
        # occupied blocks with an empty neighbour or on the grid's faces (rays enter there)
        outer = occ & dilated(np.pad(~occ, 1, constant_values=True))[1:-1, 1:-1, 1:-1]
        # interior before outer, each least significant first
        order = np.lexsort((significance[occ], outer[occ]))
        idx = np.flatnonzero(occ.ravel())[order]
        flat = lod.ravel()
        total = len(idx) * cells[1]
        cost = np.array([cells.get(lv, 0) for lv in range(max(LODS) + 1)], np.int64)  # cells of a level
        for level in LODS[1:]:
            if total <= budget_voxels or len(idx) == 0:
                break
            current = flat[idx]
            saved = np.where(current < level, cost[current] - cells[level], 0)  # >= 0: coarser is smaller
            before = total - np.concatenate([[0], np.cumsum(saved)[:-1]])  # the total before each block
            within = np.flatnonzero(before <= budget_voxels)
            n = within[0] if len(within) else len(idx)  # blocks coarsened in this sweep
            flat[idx[:n]] = np.maximum(current[:n], level)
            total -= int(saved[:n].sum())
        return flat.reshape(lod.shape)
