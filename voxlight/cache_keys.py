"""Typed keys of what the renderer caches, built by one function with one rounding rule.

`plan_state()` turns a request's illumination parameters, the light and a
volume's geometry into the keys of the parts an illumination state combines
(block layout, LAO, shadow volume, scattering) and the values they are built
with; the illumination cache (gpu/illumination/cache.py) and the service's
test double both key their states by them, so they cannot disagree on what
counts as "the same".  `BakedKey` names a texture baked from a state (the
combined atlas, the pre-lit volume).

Plain Python and numpy: no GL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Hashable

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
class LayoutKey(CacheKey):
    lod_budget_voxels: int | None


@dataclass(frozen=True)
class LAOKey(CacheKey):
    directions: int
    radius_mm: float
    emission: bool
    emission_strength: float  # 0 without emission: it changes nothing then
    contribution: str
    emission_threshold: float  # 0 without emission
    step_mm: float
    offset_mm: float
    surface_offset_mm: float = 0.0
    classify_filter_mm: float = 0.0


@dataclass(frozen=True)
class ShadowKey(CacheKey):
    dims: tuple[int, int, int]
    method: str
    segment_mm: float
    light: tuple[float, float, float] = field(metadata={"decimals": LIGHT_DECIMALS})
    step_mm: float
    surface_offset_mm: float = 0.0
    classify_filter_mm: float = 0.0


@dataclass(frozen=True)
class ScatterKey(CacheKey):
    directions: int
    anisotropy: float
    radius_mm: float
    step_mm: float
    shadow: ShadowKey
    surface_offset_mm: float = 0.0


@dataclass(frozen=True)
class BakedKey:
    """A texture baked from a state's parts at one refinement step for one mode and the
    intensities that enter the bake (gpu/illumination/combine.py BAKED_INTENSITIES)."""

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


ILLUMINATION_PARTS = frozenset({"lao", "shadow", "scatter"})


@dataclass(frozen=True)
class StatePlan:
    """The keys of one illumination state's parts and the (unrounded) values they are built with."""

    layout: LayoutKey | None
    lao: LAOKey | None
    shadow: ShadowKey | None
    scatter: ScatterKey | None
    step_mm: float
    radius_mm: float
    offset_mm: float
    segment_mm: float
    light: np.ndarray = field(compare=False)  # unit vector towards the light
    surface_offset_mm: float = 0.0
    classify_filter_mm: float = 0.0

    @property
    def parts(self) -> tuple[CacheKey, ...]:
        return tuple(k for k in (self.layout, self.lao, self.shadow, self.scatter) if k is not None)


def plan_state(volume_key: Hashable, volume, tf_key: str, params, light_dir, needs: frozenset[str],
               config: IlluminationConfig) -> StatePlan:
    """The keys of the parts a state with `needs` (a subset of lao, shadow, scatter) is made of.

    `volume` gives the geometry (`shape`, `spacing`, `extent_mm`: a Volume or a VolumeGPU);
    `params` is the request's IlluminationParams, `light_dir` the direction towards the light.
    """
    needs = frozenset(needs)
    if not needs <= ILLUMINATION_PARTS:
        raise ValueError(f"unknown illumination needs {sorted(needs - ILLUMINATION_PARTS)}; "
                         f"expected a subset of {sorted(ILLUMINATION_PARTS)}")
    spacing = float(np.min(np.asarray(volume.spacing, np.float64)))
    step = float(config.step_mm or spacing)
    radius = float(params.lao_radius_mm or 8.0 * spacing)
    offset = min(config.lao_offset_voxels * spacing, 0.5 * radius)
    light = np.asarray(light_dir, np.float64)
    light = light / np.linalg.norm(light)
    extent = np.asarray(volume.extent_mm, np.float64)
    segment = float(params.segment_length_mm or default_segment_mm(extent, step))
    surface = float(config.surface_offset_voxels) * spacing
    filt = float(config.classify_filter_voxels) * spacing
    v, tf = volume_key, tf_key
    layout = lao = shadow = scatter = None
    if needs & {"lao", "scatter"}:
        layout = LayoutKey(v, tf, config.lod_budget_voxels)
    if "lao" in needs:
        emission = bool(params.emission)
        lao = LAOKey(v, tf, int(params.lao_directions), radius, emission,
                     float(params.emission_strength) if emission else 0.0, config.lao_contribution,
                     float(config.emission_threshold) if emission else 0.0, step, offset, surface, filt)
    if needs & {"shadow", "scatter"}:
        dims = capped_shadow_dims(volume.shape, extent, params.shadow_size, config.shadow_max_cells)
        shadow = ShadowKey(v, tf, dims, config.shadow_method, segment, tuple(float(c) for c in light), step,
                           surface, filt)
    if "scatter" in needs:
        scatter = ScatterKey(v, tf, int(params.scatter_directions), float(params.anisotropy), radius, step, shadow,
                             surface)
    return StatePlan(layout, lao, shadow, scatter, step, radius, offset, segment, light, surface, filt)
