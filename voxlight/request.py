"""Immutable render requests and their results (plain Python, no GL).

A request has captured all its inputs, so it can cross from an HTTP handler
or the CLI to the render thread safely.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .camera import Camera, Light
from .modes import MODE_NAMES
from .modes import mode as _mode
from .param import param
from .segmentation import LabelView

MAX_IMAGE_SIZE = 4096  # the ray caster's largest frame edge (the service may allow less)
_HEX = re.compile(r"^#?([0-9a-fA-F]{6}|[0-9a-fA-F]{8})$")
_UNIT = r"(0(\.[0-9]*)?|1(\.0*)?|\.[0-9]+)"  # a decimal number within 0..1
COLOUR_PATTERN = rf"^(#?([0-9a-fA-F]{{6}}|[0-9a-fA-F]{{8}})|{_UNIT}(,{_UNIT}){{2,3}})$"
"""What `parse_colour` takes (the HTTP schema's pattern of `background`)."""
_COLOUR = re.compile(COLOUR_PATTERN)


def parse_colour(text: str) -> tuple[float, float, float, float]:
    """'#rrggbb', '#rrggbbaa' or 'r,g,b[,a]' (0..1) -> (r, g, b, a)."""
    text = str(text).strip()
    if _HEX.match(text):
        h = text.lstrip("#")
        h = h if len(h) == 8 else h + "ff"
        return tuple(int(h[i:i + 2], 16) / 255 for i in range(0, 8, 2))  # type: ignore[return-value]
    if not _COLOUR.match(text):
        raise ValueError("must be a colour #rrggbb, #rrggbbaa or r,g,b[,a] with values in 0..1")
    parts = [float(v) for v in text.split(",")]
    return tuple(parts + [1.0] * (4 - len(parts)))  # type: ignore[return-value]


def format_colour(rgba) -> str:
    """(r, g, b, a) in 0..1 -> '#rrggbbaa' (the inverse of parse_colour)."""
    return "#" + "".join(f"{round(float(c) * 255):02x}" for c in rgba)


def parse_shadow_size(v: float) -> int | float:
    """A whole edge length 32..256 (voxels along the longest axis) or a fraction (0, 1] of the volume."""
    v = float(v)
    if v > 1 and not (32 <= v <= 256 and v.is_integer()):
        raise ValueError("must be a whole edge length 32..256 or a fraction of the volume in (0, 1]")
    return int(v) if v > 1 else v


SLICE_FILTERS = ("linear", "cubic", "bspline")
"""RenderRequest.slice_filter's choices; the ray caster's SLICE_FILTER is the index (include/volume.glsl)."""

_UNIT_ITEM = {"type": "number", "minimum": 0, "maximum": 1}


def parse_unit_box(v) -> tuple[float, float, float]:
    v = tuple(float(c) for c in v)
    if len(v) != 3 or not all(0 <= c <= 1 for c in v):
        raise ValueError("clip coordinates must be three numbers within 0..1")
    return v  # type: ignore[return-value]


@dataclass(frozen=True)
class IlluminationParams:
    """View-independent illumination settings; they enter the cache keys (voxlight/cache_keys.py)."""

    lao_directions: int = param(32, "LAO directions (converged after all of them)", ge=1, le=256)
    lao_radius_mm: float | None = param(None, "LAO sphere radius in mm (default: 8 voxels of the finest "
                                              "spacing)", gt=0, le=500, cli=("--lao-radius",))
    shadow_size: int | float = param(1.0, "shadow volume edge in voxels (32..256) or a fraction of the "
                                          "volume's grid (<= 1; default: the volume's own resolution, capped "
                                          "for very large volumes: a coarser grid shades dense bone with "
                                          "rings)", gt=0, le=256, front=1.0, parse=parse_shadow_size,
                                     json_schema={"anyOf": [{"type": "number", "exclusiveMinimum": 0, "maximum": 1},
                                                            {"type": "integer", "minimum": 32, "maximum": 256}]})
    segment_length_mm: float | None = param(None, "local piecewise integration segment in mm (default: about "
                                                  "the square root of the path length)", gt=0, le=1000,
                                            cli=("--segment-length",))
    scatter_directions: int = param(16, "in-scattering directions", ge=1, le=256)
    anisotropy: float = param(0.0, "Henyey-Greenstein g (> 0: forward scattering)", ge=-0.95, le=0.95)
    emission: bool = param(False, "LAO with emission: emissive material lights its neighbourhood")
    emission_strength: float = param(1.0, "strength of the LAO emission", ge=0, le=100)
    crop_illumination: bool = param(False, "the crop box cuts the illumination too: the cut-away matter "
                                           "neither occludes (LAO, shadows) nor scatters, so cut faces are lit "
                                           "(each crop box then has illumination of its own to compute)")


@dataclass(frozen=True)
class Shading:
    """Per-frame intensities: uniforms, not part of any cache key (the baked textures
    are keyed by the ones they hold, gpu/illumination/terms.py BAKED_INTENSITIES)."""

    ambient: float = param(0.35, "ambient light", ge=0, le=10, tf_default="ambient")
    diffuse: float = param(0.75, "diffuse reflection", ge=0, le=10, tf_default="diffuse")
    specular: float = param(0.25, "specular reflection", ge=0, le=10, tf_default="specular")
    shininess: float = param(32.0, "specular exponent", ge=1, le=1024, tf_default="specular_power")
    light_intensity: float = param(1.0, "intensity of the directional light", ge=0, le=100)
    scattering: float = param(1.0, "intensity of the in-scattered light", ge=0, le=100,
                              name="scattering_intensity")
    emission: float = param(0.0, "extra self-emission of the TF colour in the ray caster", ge=0, le=100,
                            name="self_emission")
    lao_gain: float = param(1.0, "LAO multiplier on top of the measured gain that keeps the picture as bright "
                                 "as diffuse", ge=0, le=10)
    """Multiplies the gain the renderer measures per LAO state so that the picture keeps the
    brightness of `diffuse` (gpu.renderer.Renderer._normalised_shading)."""
    exposure: float = param(1.0, "multiplies the rendered light (1: the illuminated modes about as bright "
                                 "as diffuse)", ge=0.05, le=20)
    """Multiplies the rendered colour of every mode, not the background (the ray caster's end)."""


@dataclass(frozen=True)
class Window:
    """Window/level over the transfer function (`TransferFunction.windowed`): applied to the
    TF by `to_request()`, so the request carries the windowed TF and its cache keys follow."""

    tf_shift: float = param(0.0, "window/level: move the transfer function's window centre by this much "
                                 "(the volume's units, HU for CT)", ge=-1e5, le=1e5)
    tf_scale: float = param(1.0, "window/level: multiply the transfer function's window width by this "
                                 "(> 1 widens, < 1 narrows)", ge=0.01, le=100)

    def apply(self, tf):
        return tf.windowed(self.tf_shift, self.tf_scale)


@dataclass(frozen=True)
class Encoding:
    """How a frame is written (front ends only; the renderer returns RGBA)."""

    format: str = param("png", "image format (the CLI takes it from the output name)",
                        choices=("png", "jpeg", "webp"), cli=False)
    quality: int = param(90, "JPEG/WebP quality", ge=1, le=100)


@dataclass(frozen=True)
class RenderRequest:
    tf: object  # voxlight.transfer.TransferFunction (kept loose to avoid an import cycle)
    mode: str = param("diffuse", "shading mode (GET /modes)", choices=MODE_NAMES)
    width: int = param(512, "image width in pixels", ge=16, le=MAX_IMAGE_SIZE)
    height: int = param(512, "image height in pixels", ge=16, le=MAX_IMAGE_SIZE)
    camera: Camera = field(default_factory=Camera)
    light: Light = field(default_factory=Light)
    background: tuple[float, float, float, float] = param(
        (0.0, 0.0, 0.0, 1.0), "background colour #rrggbb[aa] or r,g,b[,a]", front="#000000", parse=parse_colour,
        show=format_colour, pattern=COLOUR_PATTERN)
    clip_min: tuple[float, float, float] = param((0.0, 0.0, 0.0), "crop box near corner x,y,z in normalised "
                                                 "volume coordinates (0..1 per axis; x towards the patient's "
                                                 "left, y posterior, z superior), below clip_max on every axis",
                                                 parse=parse_unit_box,
                                                 json_schema={"prefixItems": [_UNIT_ITEM] * 3})
    clip_max: tuple[float, float, float] = param((1.0, 1.0, 1.0), "crop box far corner x,y,z (0..1 per axis)",
                                                 parse=parse_unit_box, json_schema={"prefixItems": [_UNIT_ITEM] * 3})
    samples_per_voxel: float = param(1.0, "sampling step = finest voxel spacing / samples_per_voxel",
                                     ge=0.25, le=8)
    slice_filter: str = param("linear", "reconstruction along thick slices (the axes whose voxel spacing is over "
                                        "1.2 times the finest, as 2 mm slices of 1 mm pixels), where the linear one "
                                        "has a kink at every slice and draws terraces on curved surfaces: cubic "
                                        "(Catmull-Rom: interpolating, keeps detail) or bspline (cubic B-spline: "
                                        "smoother, also softens the ripple of slices coarser than an edge, blurs "
                                        "along them); no effect on an isotropic volume", choices=SLICE_FILTERS)
    seed: int = param(0, "jitter seed (refinement step N is reproducible)", ge=0, le=2**31 - 1)
    jitter: bool = True
    pixel_offset: tuple[float, float] = (0.0, 0.0)
    """Where in each pixel its ray starts, in pixels from the centre (the passes of an averaged
    frame, gpu/accumulate.py; not a parameter of the front ends)."""
    skip_empty: bool = param(True, "empty-space skipping (off only for comparisons)", cli=("--skip",))
    illumination: IlluminationParams = field(default_factory=IlluminationParams)
    shading: Shading = field(default_factory=Shading)
    labels: LabelView = field(default_factory=LabelView)
    """A segmentation drawn with the volume (voxlight/segmentation.py); none by default."""
    refine_steps: int = param(1, "illumination refinement steps before this frame (0: only cached)",
                              name="steps", ge=0, le=64)
    converge: bool = param(False, "refine the illumination to convergence before this frame")
    interactive: bool = param(False, "a drag frame (the camera moves): while other frames wait, the service "
                                     "may render it at a lower resolution and upsample it to the size asked "
                                     "for, to keep its frame-time target (VOXLIGHT_INTERACTIVE_FRAME_MS); "
                                     "stills (false) are always rendered in full")
    adaptive_tolerance: int = param(0, "image-space adaptive sampling (opt-in): cast every other ray in x and "
                                       "y first, then only where the four around a pixel differ by more than "
                                       "this many 8-bit levels in a channel, interpolating elsewhere "
                                       "(gpu/adaptive.py; it hides features thinner than two pixels); "
                                       "0: every ray cast", ge=0, le=255)

    @property
    def illumination_box(self) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """The crop box (near, far) the illumination's medium is cut to (IlluminationParams
        crop_illumination), or None: the whole volume (the option off, or no crop)."""
        if not self.illumination.crop_illumination:
            return None
        if all(lo <= 0.0 for lo in self.clip_min) and all(hi >= 1.0 for hi in self.clip_max):
            return None
        return tuple(self.clip_min), tuple(self.clip_max)

    def __post_init__(self) -> None:
        _mode(self.mode)  # raises ValueError naming the modes
        if self.slice_filter not in SLICE_FILTERS:
            raise ValueError(f"slice_filter {self.slice_filter!r}: one of {', '.join(SLICE_FILTERS)}")
        if not all(lo < hi for lo, hi in zip(self.clip_min, self.clip_max)):
            raise ValueError(f"crop box: clip_min {list(self.clip_min)} must be below clip_max "
                             f"{list(self.clip_max)} on every axis")
        if not (1 <= self.width <= MAX_IMAGE_SIZE and 1 <= self.height <= MAX_IMAGE_SIZE):
            raise ValueError(f"image size {self.width}x{self.height} outside 1..{MAX_IMAGE_SIZE}")


@dataclass(frozen=True)
class RefinePolicy:
    """How much refinement the caller lets one frame do: the service's policy, passed beside the
    request (`Renderer.render(key, request, policy)`), not part of what the frame shows."""

    limit_ms: float | None = None
    """The most time the refinement of the frame (`converge`, `steps`, the averaged passes) may
    take: no step starts after it (the service's work bound per request, VOXLIGHT_MAX_REFINE_MS);
    None: no limit."""
    step_ms: float | None = None
    """The time one refinement step of the frame may take (its `steps`, and a step of a large
    volume's stored level upload; the service's VOXLIGHT_FRAME_BUDGET_MS); None: each step does
    its default amount."""
    defer: bool = False
    """Refine only a state that has not started yet (its first step: the shadow volume, the first
    LAO directions); one already under way waits.  The service sets this for frames that would
    otherwise hold up a busy queue (service/worker.py)."""


NO_POLICY = RefinePolicy()


@dataclass(frozen=True)
class RefinementState:
    """Where a frame's refinement stands, in work units: the illumination state's (one per LAO or
    in-scattering direction, one for the shadow volume; none for a mode without illumination) and
    then the averaged passes of the still view (RendererConfig.averaged_frames, gpu/accumulate.py),
    which start once the illumination has converged.  `total` is fixed by the state's parameters
    and the averaged frames' count: it never moves while a view refines."""

    step: int
    total: int
    averaged: int = 0
    """Of `step`: the averaged passes (0 while the illumination refines, and in a drag frame)."""
    frames: int = 0
    """Of `total`: the averaged passes of the converged frame."""

    @property
    def converged(self) -> bool:
        return self.step >= self.total

    @property
    def illumination_converged(self) -> bool:
        """The illumination's part is done (the averaged passes may not be)."""
        return self.step - self.averaged >= self.total - self.frames


@dataclass
class Frame:
    rgba: np.ndarray  # (height, width, 4) uint8, row 0 at the top
    refinement: RefinementState
    timings_ms: dict[str, float] = field(default_factory=dict)
    """Stage durations, e.g. {"illumination": .., "raycast": .., "readback": ..}."""
    view: dict | None = None
    """The camera the frame was cast with (Camera.rays(): eye, right, up, forward in world mm,
    the image plane's half sizes, orthographic), so a front end can project a point onto it;
    None from a renderer that does not say."""
