"""Flat blocking (DESIGN.md section 2): blocks of B^3 voxels with min/max,
TF-dependent empty flags and a per-block level of detail.

Plain numpy; `VolumeGPU` uploads the tables as small textures.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BLOCK = 16
LODS = (1, 2, 4, 8)  # voxel stride of a block's illumination storage: full, 1/2, 1/4, 1/8


def _block_reduce(data: np.ndarray, block: int, fn) -> np.ndarray:
    nz, ny, nx = data.shape
    bz, by, bx = (-(-n // block) for n in (nz, ny, nx))
    pad = ((0, bz * block - nz), (0, by * block - ny), (0, bx * block - nx))
    padded = np.pad(data, pad, mode="edge")
    v = padded.reshape(bz, block, by, block, bx, block)
    return fn(fn(fn(v, axis=5), axis=3), axis=1)


def _dilate(a: np.ndarray, fn) -> np.ndarray:
    """3x3x3 neighbourhood min/max: trilinear samples near a block face read the neighbour."""
    p = np.pad(a, 1, mode="edge")
    out = a.copy()
    for dz in range(3):
        for dy in range(3):
            for dx in range(3):
                out = fn(out, p[dz:dz + a.shape[0], dy:dy + a.shape[1], dx:dx + a.shape[2]])
    return out


@dataclass(frozen=True)
class BlockTable:
    block: int
    vmin: np.ndarray  # (bz, by, bx) physical min over the block and its apron
    vmax: np.ndarray

    @classmethod
    def build(cls, data: np.ndarray, block: int = BLOCK) -> "BlockTable":
        lo = _dilate(_block_reduce(data, block, np.min), np.minimum)
        hi = _dilate(_block_reduce(data, block, np.max), np.maximum)
        return cls(block, lo.astype(np.float32), hi.astype(np.float32))

    @property
    def grid(self) -> tuple[int, int, int]:
        """(bx, by, bz): block counts along x, y, z."""
        bz, by, bx = self.vmin.shape
        return (bx, by, bz)

    def occupancy(self, tf) -> np.ndarray:
        """bool (bz, by, bx): True where the TF gives the block any opacity."""
        return tf.max_alpha_in(self.vmin.ravel(), self.vmax.ravel()).reshape(self.vmin.shape) > 0

    def levels_of_detail(self, tf, budget_voxels: int | None = None) -> np.ndarray:
        """Per-block voxel stride (1, 2, 4, 8; 0 = empty) for illumination storage.

        Blocks start at full resolution; when the non-empty blocks do not fit
        the budget, the least significant blocks (lowest peak opacity) are
        coarsened first, one level at a time.
        """
        occ = self.occupancy(tf)
        lod = np.where(occ, 1, 0).astype(np.int32)
        if budget_voxels is None:
            return lod
        significance = tf.max_alpha_in(self.vmin.ravel(), self.vmax.ravel()).reshape(occ.shape)
        order = np.argsort(significance[occ], kind="stable")  # least significant first
        idx = np.flatnonzero(occ.ravel())[order]
        flat = lod.ravel()
        total = len(idx) * self.block**3
        for stride in LODS[1:]:
            for i in idx:
                if total <= budget_voxels:
                    return flat.reshape(lod.shape)
                total += (self.block // stride) ** 3 - (self.block // flat[i]) ** 3
                flat[i] = stride
        return flat.reshape(lod.shape)
