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
"""

from __future__ import annotations

from collections import OrderedDict

from . import passes

BAKED_MODES = {"lao": 2, "scattering": 5}
KEEP = 2


class CombinedIllumination:
    def __init__(self, programs):
        self.programs = programs
        self._baked: OrderedDict[tuple, object] = OrderedDict()

    def get(self, state, mode: str, shading):
        """The baked light texture for this state, mode and intensities (None if not applicable)."""
        if mode not in BAKED_MODES or state.layout is None:
            return None
        intensities = (shading.ambient, shading.light_intensity, shading.scattering, shading.lao_gain)
        key = (state.cache_keys(), state.refinement.step, mode, intensities)
        tex = self._baked.get(key)
        if tex is not None:
            self._baked.move_to_end(key)
            return tex
        defines = {**state.defines(), "SHADING_MODE": BAKED_MODES[mode]}
        rgb = "LAO_RGB" in defines
        defines["COMBINE_FORMAT"] = "rgba16f" if rgb else "r16f"
        tex = state.layout.texture(self.programs.ctx, 4 if rgb else 1, "f2")
        prog = self.programs.compute("illum_combine.comp", defines)
        state.bind(prog, 0)
        for name, value in zip(("u_ambient", "u_light_intensity", "u_scattering", "u_lao_gain"), intensities):
            passes.set_uniform(prog, name, float(value))
        tex.bind_to_image(0, read=False, write=True)
        passes.dispatch(prog, state.layout)  # interior cells; the aprons are copied
        passes.fill_aprons(self.programs, state.layout, tex, defines["COMBINE_FORMAT"])
        self._baked[key] = tex
        while len(self._baked) > KEEP:
            self._baked.popitem(last=False)[1].release()
        return tex

    @staticmethod
    def unoccluded_light(mode: str, shading) -> float:
        """The light of unoccluded empty space (LAO, shadow and in-scattering 1), see illum_light.glsl."""
        if mode == "lao":
            return shading.light_intensity * shading.lao_gain
        return shading.light_intensity + shading.scattering + shading.ambient * shading.lao_gain

    @property
    def nbytes(self) -> int:
        return sum(t.width * t.height * t.depth * t.components * 2 for t in self._baked.values())

    def release(self) -> None:
        for tex in self._baked.values():
            tex.release()
        self._baked.clear()
