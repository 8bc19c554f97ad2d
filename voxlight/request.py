"""Immutable render requests and their results (plain Python, no GL).

A request has captured all its inputs, so it can cross from an HTTP handler
or the CLI to the render thread safely.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .camera import Camera
from .modes import mode as _mode


@dataclass(frozen=True)
class IlluminationParams:
    """View-independent illumination settings; part of the cache key."""

    lao_directions: int = 32
    lao_radius_mm: float | None = None  # None: 8 voxels of the finest spacing
    shadow_size: int | float = 64  # edge in voxels (32..256) or a fraction of the volume (<= 1)
    segment_length_mm: float | None = None  # None: automatic (about sqrt of the path length)
    scatter_directions: int = 16
    anisotropy: float = 0.0  # Henyey-Greenstein g in (-1, 1)
    emission: bool = False  # LAO with emission (emissive material lights its neighbourhood)
    emission_strength: float = 1.0


@dataclass(frozen=True)
class Shading:
    """Per-frame intensities: uniforms, not part of any cache key."""

    ambient: float = 0.35
    diffuse: float = 0.75
    specular: float = 0.25
    shininess: float = 32.0
    light_intensity: float = 1.0
    scattering: float = 1.0
    emission: float = 0.0  # extra self-emission of the TF colour in the ray caster
    lao_gain: float = 2.0
    """LAO multiplier: a flat, otherwise unoccluded surface has half its sphere
    inside the material (LAO ~0.5); a gain of 2 shows it at full brightness."""


@dataclass(frozen=True)
class RenderRequest:
    tf: object  # voxlight.transfer.TransferFunction (kept loose to avoid an import cycle)
    mode: str = "diffuse"
    width: int = 512
    height: int = 512
    camera: Camera = field(default_factory=Camera)
    light_azimuth: float = 0.0
    light_elevation: float = 0.0
    background: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    clip_min: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Clip box corner in normalised volume coordinates (0..1 per axis)."""
    clip_max: tuple[float, float, float] = (1.0, 1.0, 1.0)
    samples_per_voxel: float = 1.0
    """Sampling step = finest voxel spacing / samples_per_voxel."""
    seed: int = 0
    jitter: bool = True
    skip_empty: bool = True
    illumination: IlluminationParams = field(default_factory=IlluminationParams)
    shading: Shading = field(default_factory=Shading)
    refine_steps: int = 1
    """Illumination refinement steps to run before this frame (0: only cached)."""
    converge: bool = False
    """Run refinement until converged before this frame."""
    time_budget_ms: float | None = None
    """Per-frame refinement budget; None lets each step do its default amount."""
    defer_refinement: bool = False
    """Refine only a state that has not started yet (its first step: the shadow volume,
    the first LAO directions); one already under way waits.  The service sets this
    for frames that would otherwise hold up a busy queue (service/worker.py)."""

    def __post_init__(self) -> None:
        _mode(self.mode)  # raises ValueError naming the modes
        if not (1 <= self.width <= 4096 and 1 <= self.height <= 4096):
            raise ValueError(f"image size {self.width}x{self.height} outside 1..4096")


@dataclass(frozen=True)
class RefinementState:
    step: int
    total: int

    @property
    def converged(self) -> bool:
        return self.step >= self.total


@dataclass
class Frame:
    rgba: np.ndarray  # (height, width, 4) uint8, row 0 at the top
    refinement: RefinementState
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Stage durations, e.g. {"illumination": .., "raycast": .., "readback": ..}."""
