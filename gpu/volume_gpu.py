"""A volume resident on the GPU: the normalised 16-bit value texture, its
block table and per-TF lookup textures.

Texture conventions shared by every pass (see shaders/include/volume.glsl):
- `u_volume`: sampler3D, R16 normalised, t = (v - vmin) / (vmax - vmin),
  linear filtering, clamp to edge; texture coordinate p_tex in [0,1]^3 with
  voxel centres at (i + 0.5) / n.
- `u_tf`: sampler2D of size (N, 1), RGBA32F: rgb colour and a = extinction
  sigma in 1/mm (opacity over d mm is 1 - exp(-sigma d)), indexed by t.
- `u_preint`: sampler2D (n, n) RGBA32F pre-integration table for one sample
  step d, indexed by (front t, back t): premultiplied colour and opacity of
  the segment, (rgb * alpha, alpha) with alpha = 1 - exp(-mean sigma * d)
  (built per TF and step from the TF's mean-sigma table, so the ray caster
  spends no exp or division per sample: 5 % of a frame on llvmpipe).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import moderngl

from ..camera import Framing
from ..volume import Volume
from .blocks import BlockTable, empty_radius, leap_block, leap_radius, main_components, refined

from .memory import texture_bytes
from .shaderlib import COMMON_DEFINES

TF_TABLE_SIZE = COMMON_DEFINES["TF_TABLE_SIZE"]  # the shaders know them as compile-time constants
PREINT_SIZE = COMMON_DEFINES["PREINT_SIZE"]
ALPHA_TABLES_PER_TF = 4  # sample steps in use at once: viewer drags, stills, a bench or two


class TFTextures(NamedTuple):
    """What the GPU needs of one TF for this volume (built once per TF)."""

    lookup: moderngl.Texture
    preintegration: np.ndarray  # (n, n, 4) float32 mean sigma*rgb, mean sigma (CPU; see alpha_table)
    occupancy_texture: moderngl.Texture3D  # R8UI per skip block: distance to the nearest occupied one
    occupancy: np.ndarray  # bool (bz, by, bx) per skip block
    occupied_box: tuple[tuple, tuple]  # texture-space box of the occupied skip blocks
    framing: Framing | None  # a cylinder around their main connected components (Camera fit "visible")
    leap_texture: moderngl.Texture3D  # the same per leap block (the ray caster's; may be occupancy_texture)


def normalised_u16(data: np.ndarray, vmin: float, vmax: float) -> np.ndarray:
    """The value texture's contents: round((v - vmin) * 65535 / (vmax - vmin)), clamped to 0..65535.

    A volume's first frame waits for this (a 512x512x400 CT is 100 M voxels), so 8- and 16-bit
    integer data go through a lookup table of every possible value (the same numbers as the
    formula, in one gather), and other data slab by slab in place (no volume-sized float
    temporaries)."""
    scale = 65535.0 / (vmax - vmin)
    if data.dtype in (np.int8, np.uint8, np.int16, np.uint16):
        values = np.arange(np.iinfo(data.dtype).min, np.iinfo(data.dtype).max + 1, dtype=np.float32)
        lut = np.clip(np.rint((values - np.float32(vmin)) * np.float32(scale)), 0, 65535).astype(np.uint16)
        index = data.view(np.uint8 if data.itemsize == 1 else np.uint16)
        if np.iinfo(data.dtype).min < 0:  # signed: the bit pattern of v indexes v - min
            lut = np.roll(lut, np.iinfo(data.dtype).min)
        return np.ascontiguousarray(lut[index])
    out = np.empty(data.shape, np.uint16)
    slab = max(1, (1 << 22) // max(1, data[0].size))  # about 4 M voxels at a time
    for z in range(0, data.shape[0], slab):
        part = data[z:z + slab].astype(np.float32)
        part -= np.float32(vmin)
        part *= np.float32(scale)
        np.rint(part, out=part)
        np.clip(part, 0, 65535, out=part)
        out[z:z + slab] = part
    return out


class VolumeGPU:
    """`texture`: the value texture already uploaded (gpu/levels.py writes a large volume's a slab
    at a time); else it is made from `volume` here."""

    def __init__(self, ctx: moderngl.Context, volume: Volume, block: int = 16, skip_block: int = 8,
                 texture: moderngl.Texture3D | None = None):
        self.ctx = ctx
        self.volume = volume
        self.vmin, self.vmax = self.normalisation(volume)
        if texture is None:
            tex_data = normalised_u16(volume.data, self.vmin, self.vmax)
            texture = ctx.texture3d(volume.shape, 1, tex_data, dtype="nu2")  # the array itself: no copy
            del tex_data
            linear_clamp(texture)
        self.texture = texture
        # The ray caster skips empty space in finer blocks than illumination is
        # stored in: 8^3 blocks leave fewer samples in air next to tissue, and it leaps in finer
        # ones still (gpu/blocks.py leap_block); the coarser tables are reduced from the finest.
        self.leap_blocks = BlockTable.build(volume.data, min(leap_block(volume.shape), skip_block))
        self.skip_blocks = self.leap_blocks.coarsened(skip_block)
        self.blocks = self.skip_blocks.coarsened(block)
        self._tf_textures: dict[str, tuple] = {}
        self._derived: dict[str, dict[str, moderngl.Texture3D]] = {}  # tf key -> name -> texture
        self._alpha_tables: dict[str, dict[float, moderngl.Texture]] = {}  # tf key -> step -> table

    @staticmethod
    def normalisation(volume: Volume) -> tuple[float, float]:
        """(vmin, vmax) that the value texture's 0 and 1 stand for."""
        vmin, vmax = volume.value_range
        if vmax <= vmin:
            vmax = vmin + 1.0
        return float(vmin), float(vmax)

    # --- geometry -----------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        return self.volume.shape

    @property
    def spacing(self) -> np.ndarray:
        return np.asarray(self.volume.spacing, dtype=np.float64)

    @property
    def extent_mm(self) -> np.ndarray:
        return np.asarray(self.volume.extent_mm, dtype=np.float64)

    @property
    def table_margin(self) -> float:
        """Value range (physical units) over which filtered table lookups spread opacity."""
        return 2.0 * (self.vmax - self.vmin) / (min(PREINT_SIZE, TF_TABLE_SIZE) - 1)

    # --- TF-dependent textures ----------------------------------------
    def tf_textures(self, tf) -> TFTextures:
        """The TF's lookup and pre-integration tables and skip-block occupancy, cached."""
        entry = self._tf_textures.get(tf.key)
        if entry is None:
            table = np.ascontiguousarray(tf.lookup_table(self.vmin, self.vmax, TF_TABLE_SIZE), np.float32)
            lut = self.ctx.texture((TF_TABLE_SIZE, 1), 4, table.tobytes(), dtype="f4")
            linear_clamp(lut)
            preint = np.ascontiguousarray(tf.preintegration_table(self.vmin, self.vmax, PREINT_SIZE), np.float32)
            occ = self.skip_blocks.occupancy(tf, self.table_margin)
            # The ray caster's skip texture holds each block's distance to the
            # nearest occupied block (0 = occupied) so rays leap empty space.
            leap = empty_radius(occ)
            occ_tex = self.ctx.texture3d(self.skip_blocks.grid, 1, leap.tobytes(), dtype="u1")
            occ_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            leap_tex = occ_tex
            if self.leap_blocks is not self.skip_blocks:
                k = self.skip_blocks.block // self.leap_blocks.block
                fine_occ = self.leap_blocks.occupancy(tf, self.table_margin,
                                                      within=refined(occ, k, self.leap_blocks.vmin.shape))
                fine = leap_radius(fine_occ, leap, k)
                leap_tex = self.ctx.texture3d(self.leap_blocks.grid, 1, fine.tobytes(), dtype="u1")
                leap_tex.filter = (moderngl.NEAREST, moderngl.NEAREST)
            entry = TFTextures(lut, preint, occ_tex, occ, self._occupied_box(occ),
                               self._framing(main_components(occ)), leap_tex)
            self._tf_textures[tf.key] = entry
        return entry

    def alpha_table(self, tf, step_mm: float) -> moderngl.Texture:
        """The pre-integration table for one sample step (see the module docstring), cached:
        the last ALPHA_TABLES_PER_TF steps of each TF."""
        tables = self._alpha_tables.setdefault(tf.key, {})
        key = round(float(step_mm), 6)
        tex = tables.pop(key, None)
        if tex is None:
            mean = self.tf_textures(tf).preintegration.astype(np.float64)
            alpha = 1.0 - np.exp(-mean[..., 3] * key)
            rgb = np.where(mean[..., 3:] > 1e-8, mean[..., :3] / np.maximum(mean[..., 3:], 1e-30), 0.0)
            table = np.concatenate([rgb * alpha[..., None], alpha[..., None]], axis=-1).astype(np.float32)
            tex = self.ctx.texture((PREINT_SIZE, PREINT_SIZE), 4, np.ascontiguousarray(table).tobytes(), dtype="f4")
            linear_clamp(tex)
            while len(tables) >= ALPHA_TABLES_PER_TF:
                tables.pop(next(iter(tables))).release()
        tables[key] = tex  # most recently used last
        return tex

    def derived(self, tf_key: str, name: str, build) -> moderngl.Texture3D:
        """A per-TF texture built by a pass (e.g. the pre-classified extinction), cached."""
        textures = self._derived.setdefault(tf_key, {})
        if name not in textures:
            textures[name] = build()
        return textures[name]

    def _occupied_box(self, occ: np.ndarray) -> tuple[tuple, tuple]:
        """Texture-space box of the occupied skip blocks (an empty box when none is)."""
        idx = np.argwhere(occ)  # (z, y, x)
        if len(idx) == 0:
            return (1.0, 1.0, 1.0), (0.0, 0.0, 0.0)
        block = self.skip_blocks.block
        shape = np.asarray(self.shape, float)
        lo = idx.min(axis=0)[::-1] * block / shape
        hi = np.minimum((idx.max(axis=0)[::-1] + 1) * block / shape, 1.0)
        return tuple(float(v) for v in lo), tuple(float(v) for v in hi)

    def _framing(self, blocks: np.ndarray) -> Framing | None:
        """The cylinder about the superior axis around the given skip blocks (world mm)."""
        idx = np.argwhere(blocks)  # (z, y, x)
        if len(idx) == 0:
            return None
        size_mm = self.skip_blocks.block * self.spacing  # (x, y, z)
        lo = np.maximum(idx.min(axis=0)[::-1] * size_mm, 0.0) - 0.5 * self.extent_mm
        hi = np.minimum((idx.max(axis=0)[::-1] + 1) * size_mm, self.extent_mm) - 0.5 * self.extent_mm
        centre = 0.5 * (lo + hi)
        # the farthest block corner from the axis through the centre
        corners = np.array([[dx, dy] for dx in (0, 1) for dy in (0, 1)], np.float64)
        xy = (idx[:, None, [2, 1]] + corners[None]).reshape(-1, 2) * size_mm[:2] - 0.5 * self.extent_mm[:2]
        xy = np.clip(xy, -0.5 * self.extent_mm[:2], 0.5 * self.extent_mm[:2])
        radius = float(np.sqrt(((xy - centre[:2]) ** 2).sum(axis=1)).max())
        return Framing(tuple(float(c) for c in centre), radius, float(0.5 * (hi[2] - lo[2])))

    def drop_tf(self, tf_key: str) -> None:
        entry = self._tf_textures.pop(tf_key, None)
        if entry:
            entry.lookup.release()
            entry.occupancy_texture.release()
            if entry.leap_texture is not entry.occupancy_texture:
                entry.leap_texture.release()
        for tex in self._alpha_tables.pop(tf_key, {}).values():
            tex.release()
        for tex in self._derived.pop(tf_key, {}).values():
            tex.release()

    def tf_keys(self) -> set[str]:
        """The TFs that have textures here."""
        return set(self._tf_textures) | set(self._derived) | set(self._alpha_tables)

    def tf_nbytes(self, tf_key: str) -> int:
        """GPU bytes of one TF's textures: lookup and skip tables, alpha tables, derived volumes."""
        n = 0
        if tf_key in self._tf_textures:
            n = TF_TABLE_SIZE * 16 + int(np.prod(self.skip_blocks.grid))
            if self.leap_blocks is not self.skip_blocks:
                n += int(np.prod(self.leap_blocks.grid))
        n += len(self._alpha_tables.get(tf_key, ())) * PREINT_SIZE * PREINT_SIZE * 16
        for t in self._derived.get(tf_key, {}).values():
            n += texture_bytes(t)
        return n

    @property
    def nbytes(self) -> int:
        """GPU bytes held: the value texture plus TF textures."""
        return int(np.prod(self.shape)) * 2 + sum(self.tf_nbytes(k) for k in self.tf_keys())

    def release(self) -> None:
        for key in set(self._tf_textures) | set(self._derived) | set(self._alpha_tables):
            self.drop_tf(key)
        self.texture.release()


def linear_clamp(tex) -> None:
    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
    tex.repeat_x = False
    tex.repeat_y = False
    if hasattr(tex, "repeat_z"):
        tex.repeat_z = False
