"""Typed keys of what the renderer caches, built by one function with one rounding rule.

`plan_state()` turns a request's illumination parameters, the light and a
volume's geometry into the keys of the parts an illumination state combines
(block layout, LAO, shadow volume, scattering: each part class of
gpu/illumination/terms.py declares its key and registers its plan here,
`register_part`) and the values they are built with; the illumination cache
(gpu/illumination/cache.py) and the service's test double both key their
states by them, so they cannot disagree on what counts as "the same".
`BakedKey` names a texture baked from a state (the combined atlas, the pre-lit
volume).

Plain Python and numpy: no GL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Callable, Hashable

import numpy as np

KEY_DECIMALS = 6
"""The rounding rule: every float in a key is rounded to 1e-6 (mm, g, intensities) ..."""
LIGHT_DECIMALS = 4
"""... except the light direction's unit vector, rounded to 1e-4 (about 0.006 degrees),
so that returning to a light direction is a hit."""


def _rounded(value, decimals: int):
    if isinstance(value, bool) or value is None:
        return value
    if isinstance(value, float):  # numpy floats too
        return round(float(value), decimals)
    if isinstance(value, tuple):
        return tuple(_rounded(v, decimals) for v in value)
    return value


@dataclass(frozen=True)
class CacheKey:
    """A frozen key whose float fields are rounded on construction (KEY_DECIMALS, or the
    field's own `decimals` metadata): two keys are equal when their values round alike."""

    volume: Hashable
    tf: str

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            object.__setattr__(self, f.name, _rounded(value, f.metadata.get("decimals", KEY_DECIMALS)))


@dataclass(frozen=True)
class BakedKey:
    """A texture baked from a state's parts at one refinement step for one mode and the
    intensities that enter the bake (gpu/illumination/terms.py BAKED_INTENSITIES)."""

    volume: Hashable
    parts: tuple[CacheKey, ...]
    step: int
    mode: str
    intensities: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "intensities", _rounded(tuple(float(v) for v in self.intensities), KEY_DECIMALS))


@dataclass(frozen=True)
class IlluminationConfig:
    """The renderer-wide settings that enter the illumination keys."""

    lod_budget_voxels: int | None = None
    """Illumination voxels kept at full resolution before blocks are coarsened (None: all)."""
    step_mm: float | None = None
    """Integration step of the passes; None: the finest voxel spacing."""
    lao_contribution: str = "boundary"
    """LAO light contribution function: "boundary" or "uniform" (gpu/illumination/passes.py)."""
    emission_threshold: float = 0.75
    """Normalised value above which LAO with emission makes material glow."""
    lao_offset_voxels: float = 1.0
    """LAO rays start this many voxels out (Hernell et al.'s initial offset): otherwise a
    surface voxel occludes itself and dense tissue turns black."""
    shadow_method: str = "sweep"
    """How the shadow volume is built: "sweep" (one fetch of the slice before and the
    extinction along one slice's path per cell, so the grid can have the volume's resolution)
    or "piecewise" (Hernell et al.'s local piecewise integration; gpu/illumination/passes.py)."""
    surface_offset_voxels: float = 3.0
    """The illumination is stored as seen from this far (voxels of the finest spacing) outside
    the surface a point lies in: the passes evaluate LAO and in-scattering, and the shadow
    volume is resampled, at the point moved along the outward normal of the extinction
    (shaders/include/surface.glsl surface_point), as shadow-mapping renderers bias their
    lookups.  Inside an opaque surface the light falls from lit to dark within a cell; a sample
    of the ray caster there read a value that depended on how deep it landed (grain, moire rings)
    and a lit surface shadowed itself.  0: no offset."""
    classify_filter_voxels: float = 1.5
    """The passes' extinction is the TF's mean over the values a box of this many voxels across
    the local gradient covers (shaders/classify.comp): a point classification of an opaque TF is
    a binary voxel field, and the light computed from it had the voxel terraces in it."""
    shadow_max_cells: int = 1 << 23
    """Shadow grids are capped at this many cells (the CT head's 7.4 M voxels fit at full
    resolution; a 512^3 volume gets a 203^3 grid: 16 MB, about 0.3 s to sweep on llvmpipe)."""

    def __post_init__(self) -> None:
        if self.lao_contribution not in ("boundary", "uniform"):
            raise ValueError("lao_contribution must be 'boundary' or 'uniform'")
        if self.shadow_method not in ("sweep", "piecewise"):
            raise ValueError("shadow_method must be 'sweep' or 'piecewise'")
        if self.shadow_max_cells < 1:
            raise ValueError("shadow_max_cells must be positive")


def shadow_grid_dims(volume_dims, extent_mm, size) -> tuple[int, int, int]:
    """Shadow volume dims: an int edge (voxels along the physically longest axis,
    others in proportion to the extent in mm) or a fraction <= 1 of the volume's dims."""
    dims = np.asarray(volume_dims, np.float64)
    ext = np.asarray(extent_mm, np.float64)
    size = float(size)
    if size <= 0:
        raise ValueError("shadow size must be positive")
    if size <= 1.0:
        out = np.maximum(1, np.rint(dims * size))
    else:
        out = np.maximum(1, np.rint(ext / ext.max() * size))
    return tuple(int(v) for v in out)


def capped_shadow_dims(volume_dims, extent_mm, size, max_cells: int) -> tuple[int, int, int]:
    """shadow_grid_dims scaled down, in proportion, to at most max_cells cells."""
    dims = shadow_grid_dims(volume_dims, extent_mm, size)
    cells = float(np.prod(dims))
    if cells > max_cells:
        scale = (max_cells / cells) ** (1.0 / 3.0)
        dims = tuple(max(1, int(d * scale)) for d in dims)
    return dims


def default_segment_mm(extent_mm, step_mm: float) -> float:
    """l = sqrt(L * step) with L the box diagonal: balances l/step (pass 1) against L/l (pass 2)."""
    diag = float(np.linalg.norm(np.asarray(extent_mm, np.float64)))
    return max(step_mm, math.sqrt(diag * step_mm))


@dataclass(frozen=True)
class PlanValues:
    """What a state's keys are made from: the request's illumination parameters, the renderer's
    settings, the volume's geometry and the (unrounded) values derived from them once."""

    volume_key: Hashable
    tf: str
    volume: object  # its geometry: `shape`, `spacing`, `extent_mm`
    params: object  # the request's IlluminationParams
    config: IlluminationConfig
    step_mm: float
    radius_mm: float
    offset_mm: float
    segment_mm: float
    light: np.ndarray  # unit vector towards the light
    surface_offset_mm: float
    classify_filter_mm: float
    medium_box: tuple | None = None
    """The crop box the illumination's medium is cut to ((near, far) corners, 0..1 per axis), or
    None: the whole volume box."""


def medium_key(key_class, cropped_class, v: PlanValues, *args):
    """The key of `key_class`, or of its cropped class with the state's medium box (a part whose
    passes read the medium: gpu/illumination/terms.py)."""
    if v.medium_box is None:
        return key_class(*args)
    return cropped_class(*args, medium_box=v.medium_box)


@dataclass(frozen=True)
class PartPlan:
    """How one part of an illumination state is keyed: `key(values, keys)` makes its key from the
    state's values and the keys of the parts it `uses` (planned with it whenever it is)."""

    name: str
    uses: tuple[str, ...]
    key: Callable[[PlanValues, dict], CacheKey]
    term: bool = True
    """An illumination term a mode can name (voxlight/modes.py); the layout is not one."""


PART_PLANS: dict[str, PartPlan] = {}
"""Every part a state can combine, each after the parts it uses, as the GPU code registers them:
each part class of gpu/illumination/terms.py declares its key and registers its plan when it is
defined (`register_part`), so this module keys states without a line for any one part (and
without importing the GPU code)."""


def register_part(plan: PartPlan) -> None:
    """Add a part's plan to PART_PLANS, after the parts it uses."""
    if plan.name in PART_PLANS:
        raise ValueError(f"illumination part {plan.name!r} is registered twice")
    missing = set(plan.uses) - set(PART_PLANS)
    if missing:
        raise ValueError(f"illumination part {plan.name!r} uses {sorted(missing)}, registered after it")
    PART_PLANS[plan.name] = plan


def illumination_parts() -> frozenset[str]:
    """The registered illumination terms (the parts a mode can name; voxlight/modes.py)."""
    return frozenset(name for name, p in PART_PLANS.items() if p.term)


@dataclass(frozen=True)
class StatePlan:
    """The keys of one illumination state's parts (`keys`, by part name, in PART_PLANS order;
    also as attributes: `plan.lao`, None when the state has no such part) and the (unrounded)
    values they are built with."""

    keys: dict
    step_mm: float
    radius_mm: float
    offset_mm: float
    segment_mm: float
    light: np.ndarray = field(compare=False)  # unit vector towards the light
    surface_offset_mm: float = 0.0
    classify_filter_mm: float = 0.0
    medium_box: tuple | None = None
    """PlanValues.medium_box, rounded as in the keys (what the passes cut the medium to)."""

    def __getattr__(self, name: str):
        if name in PART_PLANS:
            return self.keys.get(name)
        raise AttributeError(name)

    @property
    def parts(self) -> tuple[CacheKey, ...]:
        return tuple(self.keys.values())


def plan_state(volume_key: Hashable, volume, tf_key: str, params, light_dir, needs: frozenset[str],
               config: IlluminationConfig, medium_box=None) -> StatePlan:
    """The keys of the parts a state with `needs` (a subset of illumination_parts()) is made of:
    those terms and the parts they use.

    `volume` gives the geometry (`shape`, `spacing`, `extent_mm`: a Volume or a VolumeGPU);
    `params` is the request's IlluminationParams, `light_dir` the unit vector towards the light
    (`RenderRequest.light.direction`),
    `medium_box` the crop box the medium is cut to ((near, far), 0..1 per axis:
    RenderRequest.illumination_box) or None.
    """
    needs = frozenset(needs)
    known = illumination_parts()
    if not needs <= known:
        raise ValueError(f"unknown illumination needs {sorted(needs - known)}; expected a subset of {sorted(known)}")
    spacing = float(np.min(np.asarray(volume.spacing, np.float64)))
    step = float(config.step_mm or spacing)
    radius = float(params.lao_radius_mm or 8.0 * spacing)
    offset = min(config.lao_offset_voxels * spacing, 0.5 * radius)
    light = np.asarray(light_dir, np.float64)
    extent = np.asarray(volume.extent_mm, np.float64)
    segment = float(params.segment_length_mm or default_segment_mm(extent, step))
    surface = float(config.surface_offset_voxels) * spacing
    filt = float(config.classify_filter_voxels) * spacing
    if medium_box is not None:
        medium_box = tuple(_rounded(tuple(float(c) for c in corner), KEY_DECIMALS) for corner in medium_box)
    values = PlanValues(volume_key, tf_key, volume, params, config, step, radius, offset, segment, light, surface,
                        filt, medium_box)
    wanted = set(needs)
    for name in reversed(PART_PLANS):  # a part after those it uses: so every use is added in time
        if name in wanted:
            wanted.update(PART_PLANS[name].uses)
    keys: dict = {}
    for name, part in PART_PLANS.items():
        if name in wanted:
            keys[name] = part.key(values, keys)
    return StatePlan(keys, step, radius, offset, segment, light, surface, filt, medium_box)
