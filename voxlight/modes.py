"""The shading modes: one table that every Python use reads.

The shaders get each mode's number as a named constant (`MODE_LAO_DIFFUSE`
...) that gpu/shaderlib.py writes from this table into every program's
header; what a mode does with its terms is `mode_light()` and `shade()` in
shaders/include/shading.glsl.  Adding a mode that combines existing terms is
a row here, its branch there, and its test (CONTRIBUTING.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

GRADIENT = "gradient"
"""What a mode can sample: the per-volume gradient texture and the cached illumination terms
(LAO `lao`, the shadow volume `shadow`, in-scattering `scatter`: the classes of
gpu/illumination/terms.py, which check every mode's terms when they register, `check_terms`)."""


@dataclass(frozen=True)
class Mode:
    name: str
    number: int
    """SHADING_MODE in the shaders (the constant MODE_<NAME>)."""
    terms: frozenset[str]
    label: str
    description: str
    combined: bool = False
    """While it refines, bake its light into one atlas after each step (one lookup a
    sample instead of one per term; gpu/illumination/combine.py)."""
    prelit: bool = False
    """Once converged, bake its (grey) light per voxel beside the value: the pre-lit volume
    (dense, so also for a mode without the atlas: global's shadow at the volume's resolution)."""
    exposure_from_diffuse: bool = False
    """Its exposure is matched to `diffuse`'s where it would be brighter (a lit opaque surface
    gets the full light, without diffuse's cosine): the renderer measures the gain per
    illumination state (gpu.renderer.Renderer._matched_exposure)."""
    gain_probe: str | None = None
    """The mode whose probe frames measure the gains of its terms (the LAO's `lao_gain`:
    gpu.renderer.Renderer._term_gains); None: its own."""
    composite: str = "dvr"
    """How a ray combines its samples: `dvr` composites shaded segments front to back; `mip`,
    `minip` and `average` project the maximum, minimum or mean value along the ray and show it
    through the TF (shading.glsl projected(); gpu/raycast.py COMPOSITES)."""
    presets: tuple[str, ...] = ()
    """The transfer-function presets made for this mode (GET /presets says so; the viewer
    switches to it with them)."""
    unoccluded_light: Callable[[object], float] | None = None
    """shading.glsl's mode_light() with every term 1, from the frame's `Shading`: the
    light where a baked atlas stores nothing, and the pre-lit volume's scale.  Needed
    by the modes that are combined or pre-lit."""

    def __post_init__(self) -> None:
        if (self.combined or self.prelit) and self.unoccluded_light is None:
            raise ValueError(f"mode {self.name}: a baked mode needs its unoccluded_light")
        if self.composite != "dvr" and (self.terms or self.combined or self.prelit):
            raise ValueError(f"mode {self.name}: a projection ({self.composite}) has no terms to shade with")
        if self.combined and not self.terms & {"lao", "scatter"}:
            raise ValueError(f"mode {self.name}: only light on the LAO/scattering atlas can be combined")

    @property
    def illumination(self) -> frozenset[str]:
        """The cached illumination terms it needs (empty: nothing to refine)."""
        return self.terms - {GRADIENT}

    @property
    def gradient(self) -> bool:
        return GRADIENT in self.terms

    def describe(self) -> dict:
        """What GET /modes lists."""
        return {"name": self.name, "label": self.label, "description": self.description,
                "terms": sorted(self.terms), "refines": bool(self.illumination), "composite": self.composite}


_TABLE = (
    Mode("emission", 0, frozenset(), "emission",
         "emission-absorption: the transfer function's colours, no lighting"),
    Mode("diffuse", 1, frozenset({"gradient"}), "diffuse",
         "gradient Blinn-Phong shading from the light direction"),
    Mode("lao", 2, frozenset({"lao"}), "LAO",
         "local ambient occlusion: light from the neighbourhood's openness",
         combined=True, prelit=True,
         unoccluded_light=lambda s: s.light_intensity * s.lao_gain),
    Mode("lao_diffuse", 3, frozenset({"gradient", "lao"}), "LAO + diffuse",
         "diffuse shading times local ambient occlusion",
         prelit=True, unoccluded_light=lambda s: 1.0),
    Mode("global", 4, frozenset({"shadow"}), "global shadows",
         "ambient light plus the directional light through the shadow volume",
         prelit=True, exposure_from_diffuse=True, unoccluded_light=lambda s: s.ambient + s.light_intensity),
    Mode("scattering", 5, frozenset({"lao", "shadow", "scatter"}), "scattering",
         "shadows, first-order scattering (Henyey-Greenstein) and LAO-weighted ambient light",
         combined=True, prelit=True, exposure_from_diffuse=True, gain_probe="lao_diffuse",
         unoccluded_light=lambda s: ((s.light_intensity + s.scattering + s.ambient * s.lao_gain)
                                     * (s.ambient + s.light_intensity)
                                     / max(s.ambient + s.light_intensity + s.scattering, 1e-6))),
    Mode("mip", 6, frozenset(), "MIP",
         "maximum intensity projection: the largest value along each ray, through the transfer "
         "function (the CT-MIP and MR-MIP presets' ramp is its window)", composite="mip",
         presets=("CT-MIP", "MR-MIP")),
    Mode("minip", 7, frozenset(), "MinIP",
         "minimum intensity projection: the smallest value along each ray inside the crop box "
         "(airways, lung; crop to a slab)", composite="minip"),
    Mode("average", 8, frozenset(), "average",
         "mean value along each ray, through the transfer function (a radiograph-like projection)",
         composite="average"),
)

MODES: dict[str, Mode] = {m.name: m for m in _TABLE}
MODE_NAMES = tuple(MODES)
assert len({m.number for m in _TABLE}) == len(_TABLE), "mode numbers must be unique"
assert all(m.gain_probe in (None, *MODES) for m in _TABLE), "a gain_probe names a mode"


def check_terms(known: frozenset[str], modes=None) -> None:
    """Every mode's illumination terms are among the `known` ones (the terms the GPU code
    registered: the core does not import it); a ValueError names the mode and the term."""
    for m in (modes if modes is not None else _TABLE):
        if not m.illumination <= known:
            raise ValueError(f"mode {m.name}: unknown terms {sorted(m.illumination - known)}; "
                             f"expected {GRADIENT!r} or one of {sorted(known)}")


def mode(name: str) -> Mode:
    try:
        return MODES[name]
    except KeyError:
        raise ValueError(f"unknown mode {name!r}; expected one of {', '.join(MODE_NAMES)}") from None


def mode_for_preset(preset: str) -> str | None:
    """The mode a transfer-function preset is made for (Mode.presets), or None: any."""
    return next((m.name for m in _TABLE if preset in m.presets), None)


def shader_constants() -> dict[str, int]:
    """MODE_<NAME> -> number, the header of every shader program."""
    return {f"MODE_{m.name.upper()}": m.number for m in _TABLE}
