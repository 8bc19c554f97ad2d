"""Levels of a large volume (issue 20): the level its dense textures are stored at within the GPU
memory budget, a coarse first level that the first frames after an open are cast from, and the
stored level built and uploaded a slab at a time behind those frames.

A level is a box-filtered copy of the volume with power-of-two strides per axis, the same extent
and the same value normalisation as the volume (so TFs and the picture's framing are the same at
every level).  Everything per volume on the GPU (value texture, skip blocks, gradient, per-TF
volumes, illumination) is made from the level's `Volume`, so nothing downstream knows levels.

Memory (docs/settings.md "Memory", BENCHMARKS.md "Large volumes"): the dense textures of a stored
voxel cost DENSE_BYTES_PER_VOXEL; they get DENSE_SHARE of the budget (the illumination cache keeps
its parts within the other half), so a volume is stored at the finest level with at most
budget * DENSE_SHARE / DENSE_BYTES_PER_VOXEL voxels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import moderngl
import numpy as np

from ..illumination_store import LEVEL_OF
from ..volume import Volume

# value R16 (2) + gradient (4) + one TF's pre-classified extinction R16F (2).  The gradient is
# RGBA16F (8) since BENCHMARKS.md "Normals: hatching and rings in diffuse", but the level is still
# sized for 4: at 12 a 512x512x400 CT would be stored halved under the default 2 GiB.  The
# budget counts the gradient's real bytes (gpu/renderer.py) and evicts other parts for it.
DENSE_BYTES_PER_VOXEL = 8
DENSE_SHARE = 0.5
# A volume stored with more voxels than this opens with a first level of at most this many: its
# texture is uploaded and its frames cast in well under a second on llvmpipe, while the stored
# level follows a slab at a time (the CT head, 7.4 M voxels, has no first level).
FIRST_LEVEL_VOXELS = 1 << 23
UPLOAD_SLAB_VOXELS = 1 << 21  # stored-level voxels a step of the upload converts and writes (~10-30 ms)


def probe_sampling(shape) -> float:
    """The factor on samples_per_voxel of a level's exposure probes (Renderer._probe_luminance): a
    level over FIRST_LEVEL_VOXELS is probed about as densely as a first level is (the probes
    compare mean luminance, which a coarser step hardly moves), so that their cost does not grow
    with the volume; 1 for the others."""
    voxels = float(np.prod(shape, dtype=np.float64))
    return min(1.0, (FIRST_LEVEL_VOXELS / voxels) ** (1.0 / 3.0))


def stored_voxels(budget_bytes: int) -> int:
    """The most voxels a volume is stored with under a GPU memory budget of `budget_bytes`."""
    return max(1, int(budget_bytes * DENSE_SHARE) // DENSE_BYTES_PER_VOXEL)


def level_shape(shape, strides) -> tuple[int, int, int]:
    """(nx, ny, nz) of a level: the volume's voxels over the strides, the last cell partial."""
    return tuple(-(-int(n) // int(s)) for n, s in zip(shape, strides))


def level_strides(shape, spacing, max_voxels: int) -> tuple[int, int, int]:
    """Per-axis strides (x, y, z; powers of two) of the finest level with at most `max_voxels`:
    the axis with the finest cells (spacing x stride; a tie: the axis with more cells, then z
    before y before x) is halved first, so that cells stay as near cubic as the data allows."""
    strides = [1, 1, 1]
    while np.prod(level_shape(shape, strides), dtype=np.int64) > max_voxels:
        cells = level_shape(shape, strides)
        axes = [a for a in range(3) if cells[a] > 1]
        if not axes:
            break
        a = min(axes, key=lambda a: (float(spacing[a]) * strides[a], -cells[a], -a))
        strides[a] *= 2
    return tuple(strides)


def _reduce_slab(slab: np.ndarray, strides) -> np.ndarray:
    """The box-filtered (mean) cells of a z-slab of whole cells (a last partial cell's missing
    voxels repeat its edge), float32 (z, y, x): sums of strided views one axis at a time, z first
    (whole planes, and each axis leaves less for the next), in int32 for integer data."""
    acc = slab
    for axis, stride in ((0, strides[2]), (1, strides[1]), (2, strides[0])):
        if stride == 1:
            continue
        n = acc.shape[axis]
        m = -(-n // stride)
        total = None
        for k in range(stride):
            # voxel k of every cell; a cell past the axis's end repeats its last voxel
            index = np.minimum(np.arange(m) * stride + k, n - 1)
            part = acc[(slice(None),) * axis + (slice(k, None, stride),)] if (m - 1) * stride + k < n else \
                np.take(acc, index, axis=axis)
            part = part.astype(np.int32 if acc.dtype.kind in "iu" else np.float32, copy=False)
            total = part.copy() if total is None else np.add(total, part, out=total)
        acc = total
    return acc.astype(np.float32, copy=False) / np.float32(int(np.prod(strides)))


def _as_dtype(cells: np.ndarray, dtype) -> np.ndarray:
    return np.rint(cells).astype(dtype) if np.dtype(dtype).kind == "i" else cells.astype(dtype, copy=False)


def _level_volume(volume: Volume, strides, data: np.ndarray) -> Volume:
    """The level's Volume around its `data`: the volume's extent and value range."""
    shape = level_shape(volume.shape, strides)
    extent = volume.extent_mm
    level = Volume(data=data, spacing=tuple(float(e) / n for e, n in zip(extent, shape)), modality=volume.modality,
                   direction=volume.direction, origin=volume.origin, source_orientation=volume.source_orientation,
                   name=volume.name, header=volume.header)
    object.__setattr__(level, "_range", volume.value_range)  # the volume's normalisation at every level
    object.__setattr__(level, LEVEL_OF, (volume, tuple(strides)))  # its fingerprint follows from the volume's
    return level


def downsampled(volume: Volume, strides) -> Volume:
    """The level of `volume` at `strides` (the volume itself at strides 1), a slab at a time (no
    volume-sized float temporaries)."""
    strides = tuple(int(s) for s in strides)
    if strides == (1, 1, 1):
        return volume
    nx, ny, nz = level_shape(volume.shape, strides)
    out = np.empty((nz, ny, nx), volume.data.dtype)
    sz = strides[2]
    per = max(1, UPLOAD_SLAB_VOXELS // max(1, nx * ny))  # level slices a slab
    for z in range(0, nz, per):
        out[z:z + per] = _as_dtype(_reduce_slab(volume.data[z * sz:(z + per) * sz], strides), out.dtype)
    return _level_volume(volume, strides, out)


@dataclass
class LevelUpload:
    """The stored level of a volume, converted and written into its value texture a slab at a time
    (`step`); `finish()` then gives its VolumeGPU (block tables from the level's voxels)."""

    ctx: moderngl.Context
    volume: Volume
    strides: tuple[int, int, int]

    def __post_init__(self) -> None:
        from .volume_gpu import VolumeGPU, linear_clamp

        self.shape = level_shape(self.volume.shape, self.strides)
        nx, ny, nz = self.shape
        full = tuple(self.strides) == (1, 1, 1)
        self.data = self.volume.data if full else np.empty((nz, ny, nx), self.volume.data.dtype)
        self.vmin, self.vmax = VolumeGPU.normalisation(self.volume)
        self.texture = self.ctx.texture3d(self.shape, 1, dtype="nu2")
        linear_clamp(self.texture)
        self.done = 0  # level slices written
        self._per = max(1, UPLOAD_SLAB_VOXELS // max(1, nx * ny))

    @property
    def complete(self) -> bool:
        return self.done >= self.shape[2]

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * 2

    def step(self, budget_ms: float | None) -> bool:
        """Slabs until `budget_ms` is spent (at least one; None: all); True once every slice is in."""
        from .volume_gpu import normalised_u16

        deadline = None if budget_ms is None else time.perf_counter() + budget_ms / 1e3
        nx, ny, nz = self.shape
        sz = self.strides[2]
        while not self.complete:
            z0, z1 = self.done, min(nz, self.done + self._per)
            if tuple(self.strides) != (1, 1, 1):
                self.data[z0:z1] = _as_dtype(_reduce_slab(self.volume.data[z0 * sz:z1 * sz], self.strides),
                                             self.data.dtype)
            self.texture.write(normalised_u16(self.data[z0:z1], self.vmin, self.vmax),
                               viewport=(0, 0, z0, nx, ny, z1 - z0))
            self.done = z1
            if deadline is not None and time.perf_counter() >= deadline:
                break
        return self.complete

    def finish(self):
        """The stored level's VolumeGPU, around the uploaded texture (call once complete)."""
        from .volume_gpu import VolumeGPU

        level = self.volume if tuple(self.strides) == (1, 1, 1) else _level_volume(self.volume, self.strides,
                                                                                    self.data)
        texture, self.texture = self.texture, None
        return VolumeGPU(self.ctx, level, texture=texture)

    def release(self) -> None:
        if self.texture is not None:
            self.texture.release()
            self.texture = None


def open_levels(ctx: moderngl.Context, volume: Volume, budget_bytes: int):
    """(the VolumeGPU the first frames are cast from, the LevelUpload that follows it or None).

    A volume whose stored level (the finest within the budget) has at most FIRST_LEVEL_VOXELS is
    uploaded at once at that level; a larger one opens with a first level of at most
    FIRST_LEVEL_VOXELS, and its stored level is uploaded behind it."""
    from .volume_gpu import VolumeGPU

    stored = level_strides(volume.shape, volume.spacing, stored_voxels(budget_bytes))
    if np.prod(level_shape(volume.shape, stored), dtype=np.int64) <= FIRST_LEVEL_VOXELS:
        return VolumeGPU(ctx, downsampled(volume, stored)), None
    first = level_strides(volume.shape, volume.spacing, FIRST_LEVEL_VOXELS)
    return VolumeGPU(ctx, downsampled(volume, first)), LevelUpload(ctx, volume, stored)
