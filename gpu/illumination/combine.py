"""Baked illumination for the ray caster.

In `lao` and `scattering` mode the ray caster would look up LAO and
in-scattering per sample, each through the block index, and combine them
with the frame's intensities.  Both live on the same atlas grid and are
view-independent, so after each refinement step (or a change of
intensities) one pass over the atlas bakes their combination
(atlas_light() of shaders/include/illum_light.glsl, the same code the ray
caster runs otherwise) into a single atlas: camera-only frames then pay one
index and one atlas lookup a sample.  The direct light through the shadow
volume is baked too, i.e. the (coarser) shadow grid is resampled onto the
atlas cells: that changes a few pixels on sharp shadow edges by a few grey
levels (tests/test_baked_illumination.py) and makes the frame ~18 % cheaper
on llvmpipe than keeping the shadow lookup per sample.  A few baked atlases are kept, least recently used first out.

Once a state has converged its light no longer changes and camera frames
are all that is left: for those `prelit` bakes the light densely beside the
value, one RG16 texture over the volume grid (r = value, g = light / scale,
shaders/illum_prelit.comp), so the ray caster reads both with one fetch a
sample and no block index (CT head, 512^2 `scattering` on llvmpipe: 182 ->
145 ms a frame).  It costs 4 bytes a voxel, so it is made only for grey
light (not LAO with emission) and while it fits `prelit_max_bytes`.
"""

from __future__ import annotations

from collections import OrderedDict

import numpy as np

from . import passes
from .layout import dense_layout

BAKED_MODES = {"lao": 2, "scattering": 5}
PRELIT_MODES = {**BAKED_MODES, "lao_diffuse": 3}  # lao_diffuse: LAO pre-lit, diffuse shaded per sample
KEEP = 2
# The pre-lit volume stores light / scale in 16-bit unorm.  No term exceeds
# its unoccluded value; the headroom covers rounding.
PRELIT_HEADROOM = 2.0


class CombinedIllumination:
    def __init__(self, programs, prelit_max_bytes: int = 256 << 20):
        self.programs = programs
        self.prelit_max_bytes = int(prelit_max_bytes)
        self._baked: OrderedDict[tuple, object] = OrderedDict()
        self._prelit: OrderedDict[tuple, tuple] = OrderedDict()  # key -> (RG16 texture, light scale)

    @staticmethod
    def _key(state, mode: str, shading) -> tuple:
        intensities = (shading.ambient, shading.light_intensity, shading.scattering, shading.lao_gain)
        return (id(state.vgpu), state.cache_keys(), state.refinement.step, mode, intensities)

    def drop_volume(self, vgpu) -> None:
        """Release what was baked for a volume (it is being unloaded)."""
        for key in [k for k in self._baked if k[0] == id(vgpu)]:
            self._baked.pop(key).release()
        for key in [k for k in self._prelit if k[0] == id(vgpu)]:
            self._prelit.pop(key)[0].release()

    @staticmethod
    def _bake(prog, state, shading, tex, layout, first_unit: int) -> None:
        """Run a bake program (illum_combine / illum_prelit) over `layout`'s cells into `tex`."""
        state.bind(prog, first_unit)
        for name in ("ambient", "light_intensity", "scattering", "lao_gain"):
            passes.set_uniform(prog, f"u_{name}", float(getattr(shading, name)))
        tex.bind_to_image(0, read=False, write=True)
        passes.dispatch(prog, layout)

    def get(self, state, mode: str, shading):
        """The baked light texture for this state, mode and intensities (None if not applicable)."""
        if mode not in BAKED_MODES or state.layout is None:
            return None
        key = self._key(state, mode, shading)
        tex = self._baked.get(key)
        if tex is not None:
            self._baked.move_to_end(key)
            return tex
        defines = {**state.defines(), "SHADING_MODE": BAKED_MODES[mode]}
        rgb = "LAO_RGB" in defines
        defines["COMBINE_FORMAT"] = "rgba16f" if rgb else "r16f"
        tex = state.layout.texture(self.programs.ctx, 4 if rgb else 1, "f2")
        self._bake(self.programs.compute("illum_combine.comp", defines), state, shading, tex, state.layout, 0)
        passes.fill_aprons(self.programs, state.layout, tex, defines["COMBINE_FORMAT"])  # interior baked above
        self._baked[key] = tex
        while len(self._baked) > KEEP:
            self._baked.popitem(last=False)[1].release()
        return tex

    def prelit(self, state, mode: str, shading):
        """(RG16 texture, light scale) of the pre-lit volume of a converged state, else None."""
        if mode not in PRELIT_MODES or state.layout is None or not state.refinement.converged:
            return None
        defines = {**state.defines(), "SHADING_MODE": PRELIT_MODES[mode]}
        vgpu = state.vgpu
        if "LAO_RGB" in defines or int(np.prod(vgpu.shape)) * 4 > self.prelit_max_bytes:
            return None
        key = self._key(state, mode, shading)
        entry = self._prelit.get(key)
        if entry is None:
            ctx = self.programs.ctx
            unoccluded = 1.0 if mode == "lao_diffuse" else self.unoccluded_light(mode, shading)
            scale = max(unoccluded, 1e-6) * PRELIT_HEADROOM
            layout = dense_layout(ctx, vgpu.shape)
            tex = layout.texture(ctx, 2, "nu2")
            prog = self.programs.compute("illum_prelit.comp", defines)
            vgpu.texture.use(0)
            passes.set_uniform(prog, "u_volume", 0)
            passes.set_uniform(prog, "u_inv_light_scale", 1.0 / scale)
            self._bake(prog, state, shading, tex, layout, 1)
            layout.release()
            entry = self._prelit[key] = (tex, scale)
            while len(self._prelit) > KEEP:
                self._prelit.popitem(last=False)[1][0].release()
        self._prelit.move_to_end(key)
        return entry

    @staticmethod
    def unoccluded_light(mode: str, shading) -> float:
        """The light of unoccluded empty space (LAO, shadow and in-scattering 1), see illum_light.glsl."""
        if mode == "lao":
            return shading.light_intensity * shading.lao_gain
        return shading.light_intensity + shading.scattering + shading.ambient * shading.lao_gain

    @property
    def nbytes(self) -> int:
        textures = list(self._baked.values()) + [tex for tex, _ in self._prelit.values()]
        return sum(t.width * t.height * t.depth * t.components * 2 for t in textures)

    def release(self) -> None:
        for tex in self._baked.values():
            tex.release()
        for tex, _ in self._prelit.values():
            tex.release()
        self._baked.clear()
        self._prelit.clear()
