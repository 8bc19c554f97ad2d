"""Baked illumination for the ray caster.

In `lao` and `scattering` mode the ray caster would look up LAO and
in-scattering per sample, each through the block index, and combine them
with the frame's intensities.  Both live on the same atlas grid and are
view-independent, so after each refinement step (or a change of
intensities) one pass over the atlas bakes their combination
(mode_light() of shaders/include/shading.glsl, the same code the ray
caster runs otherwise) into a single atlas: camera-only frames then pay one
index and one atlas lookup a sample.  The direct light through the shadow
volume is baked too, i.e. the (coarser) shadow grid is resampled onto the
atlas cells: that changes a few pixels on sharp shadow edges by a few grey
levels (tests/test_baked_illumination.py) and makes the frame ~18 % cheaper
on llvmpipe than keeping the shadow lookup per sample.  A state's bake of an earlier step goes when
its next step is baked (it can never be asked for again); the others stay until the renderer's
memory budget (gpu/memory.py) needs their room, least recently used of every kind first.  A bake
the budget has no room for beside what its frame holds (OverBudget) is skipped, and remembered:
the frame is cast from the state's parts, as the probes are, a few grey levels from the baked one.

Once a state has converged its light no longer changes and camera frames
are all that is left: for those `prelit` bakes the light densely beside the
value, one RG16 texture over the volume grid (r = value, g = light / scale,
shaders/illum_prelit.comp), so the ray caster reads both with one fetch a
sample and no block index (CT head, 512^2 `scattering` on llvmpipe: 182 ->
145 ms a frame).  It costs 4 bytes a voxel, so it is made only for grey
light (not LAO with emission) and for a volume whose pre-lit texture takes at most
`prelit_max_bytes`; those baked stay as the bakes do, until the memory budget needs their room.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import replace

import numpy as np

from ...cache_keys import BakedKey
from ...modes import MODES
from ..memory import MemoryBudget, OverBudget, Pool, texture_bytes
from ..shaderlib import set_uniform
from ..variant import variant
from . import passes
from .layout import dense_layout
from .terms import BAKED_INTENSITIES

# The pre-lit volume stores light / scale in 16-bit unorm.  No term exceeds
# its unoccluded value; the headroom covers rounding.
PRELIT_HEADROOM = 2.0
PRELIT_SLICE_ITEMS = 1 << 18  # voxels per dispatch of an idle-time bake (~10 ms on llvmpipe)
REFUSED_KEPT = 64  # the latest bakes the memory budget had no room for (not tried again)


class CombinedIllumination:
    def __init__(self, programs, prelit_max_bytes: int = 256 << 20, budget: MemoryBudget | None = None):
        """`budget`: the renderer's MemoryBudget, which counts and evicts the bakes (None: kept until
        released)."""
        self.programs = programs
        self.prelit_max_bytes = int(prelit_max_bytes)
        if budget is not None:
            budget.add(Pool(lambda: self.nbytes, self._budget_parts))
        self._baked: OrderedDict[BakedKey, object] = OrderedDict()
        self._prelit: OrderedDict[BakedKey, tuple] = OrderedDict()  # key -> (RG16 texture, light scale)
        self._pending: list | None = None  # the bake under way: [key, texture, scale, layout, items done]
        self._refused: OrderedDict[BakedKey, None] = OrderedDict()  # no room beside their frame: cast unbaked
        self.persistence = None
        """Stored pre-lit volumes (gpu/illumination/persist.py StatePersistence), or None."""

    @staticmethod
    def _key(state, mode: str, shading) -> BakedKey:
        return BakedKey(id(state.vgpu), state.cache_keys(), state.refinement.step, mode,
                        tuple(getattr(shading, name) for name in BAKED_INTENSITIES))

    def drop_volume(self, vgpu) -> None:
        """Release what was baked for a volume (it is being unloaded)."""
        for key in [k for k in self._baked if k.volume == id(vgpu)]:
            self._baked.pop(key).release()
        for key in [k for k in self._prelit if k.volume == id(vgpu)]:
            self._prelit.pop(key)[0].release()
        if self._pending is not None and self._pending[0].volume == id(vgpu):
            self._drop_pending()

    @staticmethod
    def _bake(prog, state, shading, tex, layout, first_unit: int, span=None) -> None:
        """Run a bake program (illum_combine / illum_prelit) over `layout`'s cells into `tex`."""
        state.bind(prog, first_unit)
        for name in BAKED_INTENSITIES:
            set_uniform(prog, f"u_{name}", float(getattr(shading, name)))
        tex.bind_to_image(0, read=False, write=True)
        passes.dispatch(prog, layout, span=span)

    def get(self, state, mode: str, shading):
        """The baked light texture for this state, mode and intensities (None if not applicable)."""
        if not MODES[mode].combined or state.layout is None:
            return None
        key = self._key(state, mode, shading)
        tex = self._baked.get(key)
        if tex is not None:
            self._baked.move_to_end(key)
            return tex
        if key in self._refused:
            return None
        defines = variant(mode, state)
        rgb = "LAO_RGB" in defines
        defines["COMBINE_FORMAT"] = "rgba16f" if rgb else "r16f"
        try:
            tex = state.layout.texture(self.programs.ctx, 4 if rgb else 1, "f2")
        except OverBudget:  # no room beside what the frame holds: the ray caster reads the state's parts
            self._refuse(key)
            return None
        self._bake(self.programs.compute("illum_combine.comp", defines), state, shading, tex, state.layout, 0)
        passes.fill_aprons(self.programs, state.layout, tex, defines["COMBINE_FORMAT"])  # interior baked above
        for old in [k for k in self._baked if k.step < key.step and replace(k, step=key.step) == key]:
            self._baked.pop(old).release()  # the same state's earlier step: superseded
        self._baked[key] = tex
        return tex

    def _prelit_applies(self, state, mode: str) -> bool:
        # (a pre-lit volume is dense, so a mode without the atlas -- global -- has one too)
        return (MODES[mode].prelit and state.refinement.converged
                and "LAO_RGB" not in state.defines() and int(np.prod(state.vgpu.shape)) * 4 <= self.prelit_max_bytes)

    def prelit_pending(self, state, mode: str, shading) -> bool:
        """Whether `prelit` would bake (the state qualifies and has none yet)."""
        key = self._key(state, mode, shading) if self._prelit_applies(state, mode) else None
        return key is not None and key not in self._prelit and key not in self._refused

    def prelit(self, state, mode: str, shading):
        """(RG16 texture, light scale) of the pre-lit volume of a converged state, else None
        (baked here if `bake_prelit_slice` has not finished it in idle time)."""
        if not self._prelit_applies(state, mode):
            return None
        key = self._key(state, mode, shading)
        if key not in self._prelit and key not in self._refused and self.persistence is not None:
            try:  # stored by an earlier process?
                stored = self.persistence.restore_prelit(state, key, lambda: self._prelit_texture(state.vgpu))
            except OverBudget:
                self._refuse(key)
                stored = None
            if stored is not None:
                self._prelit[key] = stored
        if key not in self._prelit:
            self.bake_prelit_slice(state, mode, shading, None)  # no budget: finishes it
        if key not in self._prelit:
            return None  # no room for it (bake_prelit_slice): the atlas's light, or the state's parts
        self._prelit.move_to_end(key)
        return self._prelit[key]

    def _prelit_texture(self, vgpu):
        """An empty pre-lit volume of `vgpu`, as a bake makes it (a stored one is installed in it)."""
        layout = dense_layout(self.programs.ctx, vgpu.shape)
        try:
            return layout.texture(self.programs.ctx, 2, "nu2")
        finally:
            layout.release()

    def bake_prelit_slice(self, state, mode: str, shading, budget_ms: float | None) -> bool:
        """Bake part of a state's pre-lit volume, about `budget_ms` of it (None: all of it), so
        idle time can prepare it without holding up a frame; True while some of it is left."""
        if not self._prelit_applies(state, mode):
            return False
        key = self._key(state, mode, shading)
        if key in self._prelit or key in self._refused:
            return False
        if self._pending is None or self._pending[0] != key:
            self._drop_pending()
            ctx, vgpu = self.programs.ctx, state.vgpu
            scale = max(MODES[mode].unoccluded_light(shading), 1e-6) * PRELIT_HEADROOM
            layout = None
            try:
                layout = dense_layout(ctx, vgpu.shape)
                self._pending = [key, layout.texture(ctx, 2, "nu2"), scale, layout, 0]
            except OverBudget:  # no room beside what the frame holds: it goes on without one
                if layout is not None:
                    layout.release()
                self._refuse(key)
                return False
        _, tex, scale, layout, done = self._pending
        total = layout.groups[0].interior_items
        prog = self.programs.compute("illum_prelit.comp", variant(mode, state))
        state.vgpu.texture.use(0)
        set_uniform(prog, "u_volume", 0)
        set_uniform(prog, "u_inv_light_scale", 1.0 / scale)
        t0 = time.perf_counter()
        while done < total:
            span = (done, total) if budget_ms is None else (done, done + PRELIT_SLICE_ITEMS)
            self._bake(prog, state, shading, tex, layout, 1, span)
            done = min(total, span[1])
            if budget_ms is not None:
                self.programs.ctx.finish()
                if (time.perf_counter() - t0) * 1e3 >= budget_ms:
                    break
        self._pending[4] = done
        if done < total:
            return True
        layout.release()
        self._pending = None
        self._prelit[key] = (tex, scale)
        if self.persistence is not None:
            self.persistence.prelit_baked(state, key, tex, scale)
        return False

    def _refuse(self, key: BakedKey) -> None:
        """The budget had no room for this bake beside its frame: frames are cast without it (from
        the atlas's bake or the state's parts), and it is not tried again."""
        self._refused[key] = None
        while len(self._refused) > REFUSED_KEPT:
            self._refused.popitem(last=False)

    def entries(self) -> list[tuple[tuple, int]]:
        """((kind, key), GPU bytes) of every baked texture, the bake under way included."""
        out = [(("baked", k), texture_bytes(t)) for k, t in self._baked.items()]
        out += [(("prelit", k), texture_bytes(t)) for k, (t, _) in self._prelit.items()]
        if self._pending is not None:
            out.append((("pending", self._pending[0]), texture_bytes(self._pending[1])))
        return out

    def _budget_parts(self):
        """(("bake", (kind, key)), bytes, release) of every baked texture for the memory budget."""
        for item, n in self.entries():
            yield ("bake", item), n, lambda i=item: self.evict(i)

    def evict(self, item: tuple) -> None:
        kind, key = item
        if kind == "baked" and key in self._baked:
            self._baked.pop(key).release()
        elif kind == "prelit" and key in self._prelit:
            self._prelit.pop(key)[0].release()
        elif kind == "pending" and self._pending is not None and self._pending[0] == key:
            self._drop_pending()

    @staticmethod
    def key_of(state, mode: str, shading):
        """The key of what `get` / `prelit` bake for this state, mode and intensities."""
        return CombinedIllumination._key(state, mode, shading)

    def _drop_pending(self) -> None:
        if self._pending is not None:
            self._pending[1].release()
            self._pending[3].release()
            self._pending = None

    @property
    def nbytes(self) -> int:
        textures = list(self._baked.values()) + [tex for tex, _ in self._prelit.values()]
        if self._pending is not None:
            textures.append(self._pending[1])
        return sum(texture_bytes(t) for t in textures)

    def release(self) -> None:
        for tex in self._baked.values():
            tex.release()
        for tex, _ in self._prelit.values():
            tex.release()
        self._baked.clear()
        self._prelit.clear()
        self._drop_pending()
