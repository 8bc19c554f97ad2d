"""What a renderer is set up with: one object, passed in.

The GPU code reads no environment variables: the service builds a
`RendererConfig` from its `Settings` (service/settings.py, `VOXLIGHT_*`;
docs/settings.md lists them), and so does `voxlight render`; tests and
benchmarks pass their own.  Plain Python.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from .cache_keys import IlluminationConfig

MAX_AVERAGED_FRAMES = 256
"""The most passes an averaged frame holds (their exact uint16 sum: 256 * 255 + 128 < 2^16)."""


@dataclass(frozen=True)
class RendererConfig:
    memory_budget_bytes: int = 2 << 30
    """GPU bytes for volumes, illumination states and baked light: beyond it the least recently
    used of any kind are released (gpu/memory.py)."""
    gl_backend: str = "egl"
    """moderngl/glcontext backend ("egl": Mesa llvmpipe without a GPU, the NVIDIA driver with one)."""
    egl_device: int | None = None
    """EGL device index (None: the default device)."""
    illumination_voxels: int | None = None
    """Illumination voxels stored at full resolution before blocks are coarsened; None: by the
    GL renderer (2^19 on a software rasteriser, 2^28 on a GPU; gpu/renderer.py)."""
    bake_illumination: bool = True
    """Bake a mode's light into one atlas / a pre-lit volume (off: per-sample lookups, for comparisons)."""
    prelit_max_bytes: int = 256 << 20
    """GPU bytes of the largest pre-lit volume baked (a larger volume's frames read the terms);
    those baked are released by the memory budget as everything else."""
    raycast_local_size: tuple[int, int] = (8, 8)
    """Ray caster work-group shape (8x8 measured best on llvmpipe; 4x4 is twice as slow)."""
    dispatch_band_rows: int = 64
    """A frame is dispatched in bands of this many rows, letting go of the GIL between them."""
    lao_directions_per_step: int = 4
    """LAO directions of a refinement step without a time budget."""
    scatter_directions_per_step: int = 1
    """In-scattering directions of a refinement step."""
    averaged_frames: int = 8
    """Jittered passes (each with its own seed and sub-pixel offset) whose mean is a still view's
    converged frame, cast once its illumination has converged (gpu/accumulate.py); 1: one pass."""
    illumination_store_dir: str | None = None
    """Where converged illumination parts are stored and read back on a miss
    (voxlight/illumination_store.py; the service: its data directory's .illumination/); None: nowhere."""
    illumination_store_bytes: int = 2 << 30
    """Disk bytes of the stored parts at most (least recently used removed first)."""
    illumination: IlluminationConfig = field(default_factory=IlluminationConfig)
    """The settings that enter the illumination cache keys (lod_budget_voxels is set from
    illumination_voxels once the GL renderer is known)."""

    def __post_init__(self) -> None:
        if self.memory_budget_bytes <= 0:
            raise ValueError("memory_budget_bytes must be positive")
        if len(self.raycast_local_size) != 2 or min(self.raycast_local_size) < 1:
            raise ValueError("raycast_local_size must be two positive integers")
        if self.dispatch_band_rows < 1 or self.lao_directions_per_step < 1 or self.scatter_directions_per_step < 1:
            raise ValueError("dispatch_band_rows and the directions per step must be positive")
        if not 1 <= self.averaged_frames <= MAX_AVERAGED_FRAMES:
            raise ValueError(f"averaged_frames must be within 1..{MAX_AVERAGED_FRAMES}")

    def with_(self, **changes) -> "RendererConfig":
        return replace(self, **changes)
