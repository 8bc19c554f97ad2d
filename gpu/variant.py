"""A program's variant: the `#define`s the ray caster and the bakes are compiled with, worked out
in one place from the mode, the request, the illumination state and the baked light a program
reads, so the bakes and the ray caster cannot disagree on what a mode or a term compiles to.

Everything per request that is not a `#define` here is a uniform; the defines each shader takes
are listed at its top (shaders/README.md).  What a program writes (a bake's output format) and
how it is dispatched (work-group size, a pixel list) are its own, beside this.
"""

from __future__ import annotations

from ..modes import MODES
from ..request import SLICE_FILTERS
from . import gradient_opacity
from .labels import LabelledTF

COMPOSITES = {"dvr": 0, "mip": 1, "average": 2, "minip": 3}  # raycast.comp COMPOSITE; a mode's: Mode.composite
COARSE_AXIS_RATIO = 1.2  # an axis whose spacing is over this times the finest has thick slices


def slice_defines(spacing, slice_filter: str) -> dict[str, int]:
    """SLICE_FILTER and SLICE_AXES (shaders/include/volume.glsl) for a volume of `spacing`
    (x, y, z mm) and the frame's `slice_filter`: its number in SLICE_FILTERS and the bits of the
    coarse axes it applies to (bit 0 x, 1 y, 2 z); none for linear or an isotropic volume."""
    finest = min(float(s) for s in spacing)
    axes = sum(1 << axis for axis, s in enumerate(spacing) if float(s) > COARSE_AXIS_RATIO * finest)
    number = SLICE_FILTERS.index(slice_filter)
    return {"SLICE_FILTER": number, "SLICE_AXES": axes} if number and axes else {}


def variant(mode: str, state=None, request=None, *, vgpu=None, composite: str = "dvr", preintegrate: bool = True,
            prelit=None, combined: bool = False, exact_shadows: bool = False) -> dict:
    """The `#define`s of a program that shades `mode` with `state`'s terms.

    - `SHADING_MODE`; each term's defines (IlluminationState.defines(): HAS_LAO, LAO_RGB, ...);
      `SHADOW_EXACT` with `exact_shadows` where the state has a shadow (reference renders);
    - the baked light the program reads instead of the terms: a pre-lit volume (`prelit`,
      gpu/illumination/combine.py: `PRELIT`) or else
      the combined atlas (`combined`: `HAS_COMBINED`);
    - with the frame's `request` (the ray caster; `vgpu` for its spacing): `COMPOSITE` (the
      mode's own unless `composite` asks for a projection), `SKIP_EMPTY`, `PREINTEGRATE`,
      `JITTER`, the thick-slice filter's `SLICE_FILTER` / `SLICE_AXES`, `GRADIENT_OPACITY` for a TF
      with a gradient opacity (gpu/gradient_opacity.py)."""
    defines = {"SHADING_MODE": MODES[mode].number}
    if request is not None:
        composite = MODES[mode].composite if composite == "dvr" else composite
        defines.update({"COMPOSITE": COMPOSITES[composite], "SKIP_EMPTY": int(bool(request.skip_empty)),
                        "PREINTEGRATE": int(bool(preintegrate)), "JITTER": int(bool(request.jitter)),
                        **slice_defines(vgpu.spacing, request.slice_filter)})
        if gradient_opacity.applies(request.tf, composite):
            defines["GRADIENT_OPACITY"] = gradient_opacity.TABLE_SIZE
        if isinstance(request.tf, LabelledTF):  # a segmentation's surfaces (gpu/labels.py)
            defines["LABELS"] = 1
    if state is not None:
        defines.update(state.defines())
        if exact_shadows and "HAS_SHADOW" in defines:
            defines["SHADOW_EXACT"] = 1
    if prelit is not None:
        defines["PRELIT"] = 1
    elif combined:
        defines["HAS_COMBINED"] = 1
    return defines
