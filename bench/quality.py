"""Image quality of the default frames against reference renders: FLIP and SSIM.

The views: every 3D Slicer preset (voxlight/presets/slicer.json) on the real volumes of its
modality (CT presets on the CT head and the CT abdomen, MR presets on the MR head), each in
`diffuse` and every illuminated mode, with the issue's grazing light; the presets in three
groups (`preset_group`):

- *mip*: Slicer's MIP presets (CT-MIP, MR-MIP).  The service has no MIP mode (its modes all
  composite front to back); the renderer's MIP composite (gpu/raycast.py COMPOSITES, not a
  public parameter, and it ignores the TF: the grey maximum of the normalised value) renders
  them here, mode "mip"; the full run also renders them as the service does (DVR with their TF);
- *opaque*: the TF turns the data from transparent to half its largest opacity per mm within
  one voxel (`ramp_width_mm`: the value span of that ramp over the median gradient magnitude of
  the voxels whose values lie on it; a step is 0): the classified field is nearly binary at the
  voxel scale, where rings, grain and self-shadowing were (CT-AAA, CT-Bones, the coronary TFs...);
- *soft*: the others (CT-Bone, MR-Default, CT-Muscle...).

The volume's own preset (`VOLUMES`) is also seen under a front and a side light in the full run.

For each view a *reference* is rendered with everything at its most accurate (illumination at
full resolution, half the sampling step in the illumination passes, 8 samples a voxel in the
ray caster, many LAO and scattering directions, a shadow volume of 1 mm cells, the direct
light marched per sample, and 16 jittered passes averaged, each with its own seed and
sub-pixel offset: the product's averaged refinement frames, twice as many at four times the
samples), and the *default* frame -- what the service answers for the same view with its
default parameters once the illumination has converged -- is compared with it using NVIDIA's
FLIP (flip-evaluator; LDR, 67 pixels per degree) and SSIM (scikit-image, Gaussian window sigma
1.5, per colour channel).  Both are averaged over the pixels the anatomy covers (reference or
default coverage > 2 %), not the background; a preset that shows less than 0.5 % of the frame
on a volume is listed as not visible and not judged.

Also measured:
- how the error of the default frame falls as refinement steps progress (the frames a viewer
  sees one after the other; the converged frame must be the closest), for a soft and an opaque
  preset of each volume (`PROGRESSION_PRESETS`);
- the interactive frame (what the viewer shows while dragging: 0.4 of the still's size, half
  the samples, JPEG 70, scaled up as the browser does) against the converged still of the same
  view (full run);
- the analytic phantoms (bench/artifacts.py, voxlight/phantoms.py), where the right picture is
  known: grain (seed-to-seed difference of converged frames) and rings (high-pass energy
  against diffuse's) on the lit face of a smooth sphere at 1 mm and 1 x 1 x 2 mm voxels and of
  a thin shell, and a flat wall's self-shadowing and its occluder's shadow, for every
  illuminated mode.

The worst view of each group is written side by side (reference | default | FLIP error map) to
docs/quality_worst_<group>[_quick].png (with --out NAME: docs/NAME_worst_<group>.png).
References are cached under bench/.cache/quality/ keyed by every input (volume file, view,
composite, reference settings and a hash of the rendering code), so a rerun only renders the
default frames.  The results file is rewritten after each
view ("complete": false until the end), so a long run can be read while it runs.

    .venv/bin/python bench/quality.py            # every preset (first run: the references take hours on 2 cores)
    .venv/bin/python bench/quality.py --quick    # CT head and MR head, a few presets of each group, lighter references
    .venv/bin/python bench/quality.py --presets CT-AAA CT-Bones --volumes ct_head
    .venv/bin/python bench/quality.py --volumes --out quality_phantoms   # the phantoms alone
    .venv/bin/python bench/quality.py --table bench/results/quality_cpu.json   # its markdown tables
    .venv/bin/python bench/quality.py --ablate [NAME ...] [--volumes ...] [--modes ...] [--lights ...]
        # the converged frame with one setting at a time taken from the reference (ABLATIONS):
        # which setting makes the default's error

Prints JSON and writes bench/results/quality_cpu[_quick].json.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import ROOT, SHARED_DATA, emit, machine  # noqa: E402

import artifacts  # noqa: E402
from voxlight.modes import MODE_NAMES as MODES, MODES as MODE_TABLE  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402

ILLUMINATED = tuple(m.name for m in MODE_TABLE.values() if m.illumination)  # the modes with cached light
PRESET_MODES = ("diffuse", *ILLUMINATED)  # diffuse (no cached light) is the floor the others are read against

CACHE = HERE / ".cache" / "quality"
DOCS = ROOT / "docs"
SIZE = 256
COVERAGE = 0.02  # alpha above which a pixel belongs to the anatomy
MIN_VISIBLE = 0.005  # a view whose anatomy covers less of the frame is not judged (the preset shows nothing here)
LIGHT_MODES = ("diffuse", "lao_diffuse", "global", "scattering")  # the modes the light direction changes
PROGRESSION_SLACK = 0.002  # a refinement step may raise the mean FLIP by this much and still count as falling


@dataclass(frozen=True)
class VolumeView:
    path: str  # relative to the shared data folder
    preset: str
    azimuth: float
    elevation: float = 0.0


# The CT head's camera and grazing light are the view of the report
# (CT-Bone, camera azimuth 64, light azimuth 105 / elevation 60).
VOLUMES = {
    "ct_head": VolumeView("ct_head_cthead/cthead.nii.gz", "CT-Bone", 64.0),
    "mr_head": VolumeView("mr_head_seg3d/MR.nii.gz", "MR-Default", 30.0, 10.0),
    "ct_abdomen": VolumeView("ct_abdomen_totalseg/example_ct.nii.gz", "CT-AAA", 30.0, 10.0),
}


def lights(camera_azimuth: float) -> dict[str, tuple[float, float]]:
    """Three light directions relative to the camera: from the front-left above, grazing from
    above on the camera's right (105 / 60 for the CT head's camera at 64) and from the side."""
    return {"front": (camera_azimuth - 30.0, 30.0), "grazing": (camera_azimuth + 41.0, 60.0),
            "side": (camera_azimuth + 90.0, 0.0)}


@dataclass(frozen=True)
class ReferenceSettings:
    """What "most accurate" means for the reference renderer."""

    illumination_voxels: int = 1 << 31  # every block at full resolution
    step_fraction: float = 0.5  # illumination passes: step = this * the finest voxel spacing
    samples_per_voxel: float = 8.0  # ray caster
    lao_directions: int = 128
    scatter_directions: int = 64
    shadow_size: int = 256  # shadow cells along the longest axis (1 mm on the CT head): in-scattering
    # The direct light marched to the light per sample (no shadow volume) was the reference's until
    # issue 18; off: that march starts inside the opaque layer a sample lies in, without the passes'
    # surface offset, so it is the self-shadowing the product no longer has (global on the CT head with
    # CT-Bone: mean light 0.080 against the product's 0.114), and at 8 samples a voxel llvmpipe drops
    # whole tiles of it (alpha 0.331 against 0.342).  The shadow volume at 1 mm cells stands in.
    exact_shadows: bool = False
    passes: int = 16  # jittered passes averaged, each its own seed and sub-pixel offset (gpu/accumulate.py)


REFERENCE = ReferenceSettings()
QUICK_REFERENCE = ReferenceSettings(lao_directions=64, scatter_directions=32, passes=4)


# ---------------------------------------------------------------- the presets' groups
GROUPS = ("soft", "opaque", "mip")
MIP_PRESETS = ("CT-MIP", "MR-MIP")  # Slicer's presets for maximum intensity projection
NOT_MEASURED = {"DTI-FA-Brain": "a TF for a fractional-anisotropy map (values 0..1); the shared data has none"}
OPAQUE_RAMP_VOXELS = 1.0  # opaque: the TF's ramp is crossed within this many voxels (the finest spacing)


def gradient_magnitude(volume) -> np.ndarray:
    """|grad v| per voxel in the volume's units per mm (central differences)."""
    data = np.asarray(volume.data, np.float32)
    sx, sy, sz = volume.spacing
    gz, gy, gx = np.gradient(data, sz, sy, sx)
    return np.sqrt(gx * gx + gy * gy + gz * gz)


def ramp_width_mm(tf, volume, gradient: np.ndarray | None = None) -> float:
    """How many mm the volume's data take to cross the TF's ramp: the value span from where its
    opacity per mm leaves 0 to where it first reaches half its largest (over the volume's value
    range), over the median gradient magnitude of the voxels whose values lie in that span.  A
    step, or a ramp no voxel lies on, is 0 mm."""
    points = np.asarray(tf.points, np.float64)
    lo, hi = float(np.min(volume.data)), float(np.max(volume.data))
    values = np.linspace(max(lo, points[0, 0]), min(hi, points[-1, 0]), 20001)
    alpha = np.interp(values, points[:, 0], points[:, 4])
    if alpha.max() <= 0:
        return float("inf")  # nothing visible on this volume
    onset = values[max(0, int(np.argmax(alpha > 0)) - 1)]
    half = values[int(np.argmax(alpha >= 0.5 * alpha.max()))]
    grad = gradient_magnitude(volume) if gradient is None else gradient
    data = np.asarray(volume.data)
    on_ramp = (data >= onset) & (data <= half)
    if on_ramp.sum() < 100:
        return 0.0
    return float((half - onset) / max(float(np.median(grad[on_ramp])), 1e-6))


def preset_group(name: str, volume, gradient: np.ndarray | None = None) -> str:
    """"mip", "opaque" or "soft" (module docstring): the MIP presets by name, the others by how
    sharp an iso-surface their TF makes on this volume."""
    from voxlight.transfer import preset

    if name in MIP_PRESETS:
        return "mip"
    width = ramp_width_mm(preset(name), volume, gradient)
    return "opaque" if width <= OPAQUE_RAMP_VOXELS * float(min(volume.spacing)) else "soft"


def presets_for(volume) -> list[str]:
    """Slicer's presets made for the volume's modality (CT-* on CT, MR-* on MR)."""
    from voxlight.transfer import preset_names

    return [n for n in preset_names() if n not in NOT_MEASURED and n.split("-")[0] == volume.modality]


# The views of --quick: per volume, a few presets of each group.
QUICK_PRESETS = {"ct_head": ("CT-Bone", "CT-AAA", "CT-MIP"), "mr_head": ("MR-Default", "MR-Angio")}
# The presets whose refinement is followed step by step: the volume's own and an opaque one.
PROGRESSION_PRESETS = {"ct_head": ("CT-Bone", "CT-AAA"), "mr_head": ("MR-Default", "MR-Angio"),
                       "ct_abdomen": ("CT-AAA",)}


# ---------------------------------------------------------------- metrics
def metrics(reference: np.ndarray, test: np.ndarray, mask: np.ndarray | None = None) -> dict:
    """Mean FLIP and SSIM of two (h, w, 3|4) images (uint8 or float in [0, 1]) over `mask`
    (default: every pixel), plus the FLIP error map (h, w)."""
    import flip_evaluator
    from skimage.metrics import structural_similarity

    ref, tst = _float_rgb(reference), _float_rgb(test)
    flip_map, _, _ = flip_evaluator.evaluate(ref, tst, "LDR", inputsRGB=True, applyMagma=False,
                                             computeMeanError=False)
    flip_map = np.asarray(flip_map, np.float32).reshape(ref.shape[:2])
    _, ssim_map = structural_similarity(ref, tst, data_range=1.0, channel_axis=2, gaussian_weights=True,
                                        sigma=1.5, use_sample_covariance=False, full=True)
    ssim_map = ssim_map.mean(axis=2)
    m = np.ones(ref.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    if not m.any():
        raise ValueError("the comparison mask is empty: nothing visible")
    return {"flip": float(flip_map[m].mean()), "ssim": float(ssim_map[m].mean()), "flip_map": flip_map}


def coverage_mask(*images: np.ndarray) -> np.ndarray:
    """Pixels where any of the RGBA images (rendered over a transparent background) is covered."""
    return np.logical_or.reduce([_float_alpha(im) > COVERAGE for im in images])


def _float_rgb(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return np.ascontiguousarray(np.clip(a[..., :3], 0.0, 1.0))


def _float_alpha(image: np.ndarray) -> np.ndarray:
    a = np.asarray(image)
    a = a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)
    return a[..., 3]


def flip_picture(reference: np.ndarray, test: np.ndarray) -> np.ndarray:
    """FLIP's error map in its own magma colour map, uint8 RGB."""
    import flip_evaluator

    coloured, _, _ = flip_evaluator.evaluate(_float_rgb(reference), _float_rgb(test), "LDR", applyMagma=True,
                                             computeMeanError=False)
    return (np.clip(np.asarray(coloured, np.float32), 0, 1) * 255 + 0.5).astype(np.uint8)


# ---------------------------------------------------------------- requests
def default_request(volume, view: VolumeView, mode: str, light: tuple[float, float], size: int = SIZE,
                    **params) -> RenderRequest:
    """The request the service builds for this view with its defaults (over a transparent
    background, so that the frame's alpha tells the anatomy from the background)."""
    from voxlight.service.schemas import RenderParams, to_request

    query = dict(mode=mode, preset=view.preset, width=size, height=size, azimuth=view.azimuth,
                 elevation=view.elevation, light_azimuth=light[0], light_elevation=light[1],
                 background="#00000000")
    query.update(params)
    return to_request(RenderParams(**query), volume, max_image_size=4096)


REFERENCE_SEED = 1000  # the reference's passes are jittered independently of the default frame's


def reference_request(request: RenderRequest, ref: ReferenceSettings) -> RenderRequest:
    ill = dataclasses.replace(request.illumination, lao_directions=ref.lao_directions,
                              scatter_directions=ref.scatter_directions, shadow_size=ref.shadow_size)
    return dataclasses.replace(request, illumination=ill, samples_per_voxel=ref.samples_per_voxel,
                               seed=REFERENCE_SEED, converge=True, refine_steps=0,
                               adaptive_tolerance=0)  # every ray cast


class ReferenceRenderer:
    """A Renderer with every block at full resolution, the illumination passes at a finer step
    and no baked shortcuts (the light is looked up per sample); its converged frame averages
    `settings.passes` jittered passes."""

    def __init__(self, settings: ReferenceSettings, ctx=None):
        from voxlight.gpu.renderer import Renderer

        self.settings = settings
        # One thread, one current context: share the default renderer's.
        self.renderer = Renderer(memory_budget_bytes=16 << 30, illumination_voxels=settings.illumination_voxels,
                                 ctx=ctx, exact_shadows=settings.exact_shadows, averaged_frames=settings.passes)
        self.renderer.bake_illumination = False
        self._volume_key = None

    def render(self, key: str, volume, request: RenderRequest, composite: str = "dvr") -> np.ndarray:
        r = self.renderer
        if self._volume_key != key:
            for old in list(r._volumes):
                r.remove_volume(old)
            r.add_volume(key, volume)
            self._volume_key = key
        cache = r.illumination  # the passes' step enters the cache keys
        cache.config = dataclasses.replace(cache.config, step_mm=self.settings.step_fraction * float(min(volume.spacing)))
        frame = r.render(key, reference_request(request, self.settings), composite=composite)
        return frame.rgba.astype(np.float32) / 255.0

    def close(self) -> None:
        self.renderer.close()


def code_hash() -> str:
    """Hash of everything that decides a frame's pixels (shaders, GPU code, camera, TF, requests)."""
    h = hashlib.sha256()
    files = sorted((ROOT / "shaders").rglob("*.comp")) + sorted((ROOT / "shaders").rglob("*.glsl"))
    files += sorted((ROOT / "gpu").rglob("*.py"))
    files += [ROOT / "voxlight" / n for n in ("camera.py", "request.py", "transfer.py", "volume.py")]
    files += [ROOT / "voxlight" / "presets" / "slicer.json", ROOT / "service" / "schemas.py"]
    for f in files:
        h.update(f.relative_to(ROOT).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()[:16]


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


class References:
    """Reference frames, cached on disk by every input."""

    def __init__(self, settings: ReferenceSettings, code: str, ctx, use_cache: bool = True):
        self.settings = settings
        self.ctx = ctx
        self.code = code
        self.use_cache = use_cache
        self._renderer: ReferenceRenderer | None = None
        self.rendered = self.cached = 0
        self.seconds = 0.0

    def get(self, key: str, volume, volume_hash: str, request: RenderRequest, composite: str = "dvr") -> np.ndarray:
        ident = json.dumps({"volume": volume_hash, "request": _request_ident(request), "composite": composite,
                            "settings": dataclasses.asdict(self.settings), "code": self.code}, sort_keys=True)
        path = CACHE / (hashlib.sha256(ident.encode()).hexdigest()[:24] + ".npy")
        if self.use_cache and path.exists():
            self.cached += 1
            return np.load(path).astype(np.float32)
        if self._renderer is None:
            self._renderer = ReferenceRenderer(self.settings, self.ctx)
        t = time.perf_counter()
        image = self._renderer.render(key, volume, request, composite)
        self.seconds += time.perf_counter() - t
        self.rendered += 1
        CACHE.mkdir(parents=True, exist_ok=True)
        np.save(path, image.astype(np.float16))
        return image

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()


def _request_ident(request: RenderRequest) -> dict:
    d = {f.name: getattr(request, f.name) for f in dataclasses.fields(request)}
    d["tf"] = request.tf.key
    return json.loads(json.dumps(d, default=lambda o: dataclasses.asdict(o) if dataclasses.is_dataclass(o)
                                 else list(o) if isinstance(o, tuple) else str(o)))


# ---------------------------------------------------------------- default frames
def converged_frame(renderer, key: str, request: RenderRequest, composite: str = "dvr") -> np.ndarray:
    return renderer.render(key, dataclasses.replace(request, converge=True), composite=composite).rgba


def refinement_frames(renderer, key: str, request: RenderRequest) -> list[tuple[int, int, np.ndarray]]:
    """(step, total, frame) for every frame of a fresh refinement, one step a frame (the
    service's frames each refine a step: an illumination step, then an averaged pass), the
    last one converged."""
    renderer.illumination.clear()
    renderer.averages.clear()  # the view's average starts again with its light
    out = []
    while True:
        frame = renderer.render(key, dataclasses.replace(request, converge=False, refine_steps=1))
        out.append((frame.refinement.step, frame.refinement.total, frame.rgba))
        if frame.refinement.converged:
            return out


def interactive_frame(renderer, key: str, request: RenderRequest) -> np.ndarray:
    """What the viewer shows while the user drags (service/static/viewer.js): a frame of 0.4 of the
    still's size at half the samples, from the cached illumination (no refinement step), as a
    JPEG of quality 70, scaled up to the still's size (bilinear, as the browser draws it)."""
    from skimage.transform import resize

    from voxlight.encode import read_image, write_image

    small = max(64, round(request.width * 0.4))
    req = dataclasses.replace(request, width=small, height=small, samples_per_voxel=0.5, converge=False,
                              refine_steps=0)
    rgba = renderer.render(key, req).rgba
    path = CACHE / "interactive.jpg"
    CACHE.mkdir(parents=True, exist_ok=True)
    write_image(str(path), rgba, "jpeg", quality=70)
    rgb = read_image(str(path))[..., :3]
    up = resize(rgb.astype(np.float32) / 255.0, (request.height, request.width, 3), order=1, anti_aliasing=False)
    alpha = resize(rgba[..., 3].astype(np.float32) / 255.0, (request.height, request.width), order=1)
    return np.dstack([up, alpha]).astype(np.float32)


# ---------------------------------------------------------------- ablations
# Each moves one setting of the default frame to the reference's value (ReferenceSettings), so
# the drop in error says how much of the default's error that setting makes.
ABLATIONS = {
    "default": {},
    "passes": {"passes": True},  # the reference's count of averaged jittered passes: the caster's noise
    "samples": {"samples_per_voxel": True},  # the reference's ray-caster step
    "full_lod": {"illumination_voxels": True},  # every illumination block at full resolution
    "directions": {"lao_directions": True, "scatter_directions": True},
    "pass_step": {"step_fraction": True},  # the illumination passes' step
    "no_bake": {"bake": False},  # the light looked up per sample (no baked / pre-lit textures)
    "exact_shadows": {"exact_shadows": True},  # the direct light marched per sample
}


def ablation_frame(name: str, key: str, volume, request: RenderRequest, ref: ReferenceSettings, ctx) -> np.ndarray:
    """The converged default frame with the settings of ABLATIONS[name] taken from `ref`."""
    from voxlight.gpu.renderer import Renderer

    a = ABLATIONS[name]
    kw = {"illumination_voxels": ref.illumination_voxels} if a.get("illumination_voxels") else {}
    if a.get("passes"):
        kw["averaged_frames"] = ref.passes
    renderer = Renderer(memory_budget_bytes=16 << 30, ctx=ctx, exact_shadows=bool(a.get("exact_shadows")), **kw)
    try:
        if a.get("bake") is False:
            renderer.bake_illumination = False
        renderer.add_volume(key, volume)
        if a.get("step_fraction"):
            cache = renderer.illumination
            cache.config = dataclasses.replace(cache.config, step_mm=ref.step_fraction * float(min(volume.spacing)))
        ill = request.illumination
        if a.get("lao_directions"):
            ill = dataclasses.replace(ill, lao_directions=ref.lao_directions, scatter_directions=ref.scatter_directions)
        req = dataclasses.replace(request, illumination=ill, converge=True)
        if a.get("samples_per_voxel"):
            req = dataclasses.replace(req, samples_per_voxel=ref.samples_per_voxel)
        return renderer.render(key, req).rgba.astype(np.float32) / 255.0
    finally:
        renderer.close()


def run_ablations(names, light_names, modes, ablations, ref_settings: ReferenceSettings, *, size: int,
                  reference_code: str | None) -> dict:
    from voxlight.gpu.renderer import Renderer
    from voxlight.io import load_volume

    host = Renderer(memory_budget_bytes=1 << 30)  # owns the context the others share
    refs = References(ref_settings, reference_code or code_hash(), host.ctx)
    rows = []
    for name in names:
        view = VOLUMES[name]
        path = SHARED_DATA / view.path
        volume, vhash = load_volume(path), file_hash(path)
        for mode in modes:
            for light_name in light_names if mode in LIGHT_MODES else light_names[:1]:
                request = default_request(volume, view, mode, lights(view.azimuth)[light_name], size)
                ref = refs.get(name, volume, vhash, request)
                for ab in ablations:
                    t = time.perf_counter()
                    test = ablation_frame(ab, name, volume, request, ref_settings, host.ctx)
                    m = metrics(ref, test, coverage_mask(ref, test))
                    row = {"volume": name, "mode": mode, "light": light_name if mode in LIGHT_MODES else "-",
                           "ablation": ab, "flip": round(m["flip"], 4), "ssim": round(m["ssim"], 4),
                           "seconds": round(time.perf_counter() - t, 1)}
                    rows.append(row)
                    print(f"{name:10s} {mode:12s} {row['light']:8s} {ab:14s} FLIP {row['flip']:.4f} "
                          f"SSIM {row['ssim']:.4f} ({row['seconds']} s)", file=sys.stderr, flush=True)
    refs.close()
    host.close()
    return {"ablations": rows, "references": {"rendered": refs.rendered, "cached": refs.cached, "code": refs.code}}


# ---------------------------------------------------------------- the run
class DefaultFrames:
    """The default frames of the views: rendered by this checkout's Renderer, and optionally
    saved to a folder (`save`), or read from one (`load`) that another checkout saved, so that
    its frames are judged against this checkout's references (before/after a change)."""

    def __init__(self, ctx=None, save: Path | None = None, load: Path | None = None):
        self.save, self.load = save, load
        self.renderer = None
        if load is None:
            from voxlight.gpu.renderer import Renderer

            self.renderer = Renderer(memory_budget_bytes=4 << 30, ctx=ctx)

    def add_volume(self, key: str, volume) -> None:
        if self.renderer is not None:
            self.renderer.add_volume(key, volume)

    def remove_volume(self, key: str) -> None:
        if self.renderer is not None:
            self.renderer.remove_volume(key)

    def _cached(self, ident: str, make):
        if self.load is not None:
            with np.load(self.load / f"{ident}.npz", allow_pickle=False) as f:
                return [f[k] for k in sorted(f.files, key=lambda k: int(k[1:]))]
        frames = make()
        if self.save is not None:
            self.save.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(self.save / f"{ident}.npz", **{f"f{i}": a for i, a in enumerate(frames)})
        return frames

    def converged(self, ident: str, key: str, request: RenderRequest, composite: str = "dvr") -> np.ndarray:
        return self._cached(ident, lambda: [converged_frame(self.renderer, key, request, composite)])[0]

    def progression(self, ident: str, key: str, request: RenderRequest) -> list[tuple[int, int, np.ndarray]]:
        def make():
            frames = refinement_frames(self.renderer, key, request)
            return [np.array([[s, t] for s, t, _ in frames])] + [f for _, _, f in frames]
        steps, *frames = self._cached(ident + "_steps", make)
        return [(int(s), int(t), f) for (s, t), f in zip(steps, frames)]

    def interactive(self, ident: str, key: str, request: RenderRequest) -> tuple[np.ndarray, np.ndarray]:
        still, drag = self._cached(ident + "_drag", lambda: [converged_frame(self.renderer, key, request),
                                                              interactive_frame(self.renderer, key, request)])
        return still, drag

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()


@dataclass(frozen=True)
class Entry:
    """One measured frame of a preset view: the mode as reported, the request's mode, the composite."""

    mode: str
    request_mode: str
    composite: str
    light: str


def entries(group: str, lights_: list[str], quick: bool) -> list[Entry]:
    """What is measured of a preset: its modes under each light (the light-independent modes once);
    a MIP preset through the MIP composite, and in the full run also as the service renders it."""
    out = []
    if group == "mip":
        out.append(Entry("mip", "emission", "mip", "-"))
        if quick:
            return out
    for mode in PRESET_MODES:
        for light in lights_ if mode in LIGHT_MODES else lights_[:1]:
            out.append(Entry(mode, mode, "dvr", light if mode in LIGHT_MODES else "-"))
    return out


def ordered_presets(name: str, volume, chosen: list[str] | None) -> list[str]:
    """The volume's own preset, then the followed (PROGRESSION_PRESETS), then the rest: a run cut
    short has measured the targets' views first."""
    every = presets_for(volume) if chosen is None else [n for n in chosen if n in presets_for(volume)]
    first = [VOLUMES[name].preset, *PROGRESSION_PRESETS.get(name, ())]
    return list(dict.fromkeys([n for n in first if n in every] + every))


def run(names, light_names, ref_settings: ReferenceSettings | None, *, size: int, progression: bool,
        interactive_size: int, use_cache: bool, save: Path | None = None, load: Path | None = None,
        reference_code: str | None = None, presets: dict[str, list[str]] | None = None, quick: bool = False,
        phantom_size: int = 0, checkpoint=None) -> dict:
    """`presets`: per volume the presets to measure (None: every one of its modality);
    `checkpoint(results)` is called after each preset view."""
    from voxlight.io import load_volume

    frames = DefaultFrames(save=save, load=load)
    refs = None
    if ref_settings is not None:
        ctx = frames.renderer.ctx if frames.renderer is not None else None
        refs = References(ref_settings, reference_code or code_hash(), ctx, use_cache)
    results: dict = {"views": [], "not_visible": [], "groups": {}, "progression": [], "interactive": []}
    worst: dict[str, tuple] = {}
    t_start = time.perf_counter()
    if phantom_size and frames.renderer is not None:
        t = time.perf_counter()
        results["phantoms"] = artifacts.phantom_figures(frames.renderer, ILLUMINATED, phantom_size)
        results["phantoms"].update(size=phantom_size, seconds=round(time.perf_counter() - t, 1))
        print(f"phantoms ({results['phantoms']['seconds']} s)", file=sys.stderr, flush=True)
    for name in names:
        view = VOLUMES[name]
        path = SHARED_DATA / view.path
        volume = load_volume(path)
        vhash = file_hash(path)
        gradient = gradient_magnitude(volume)
        frames.add_volume(name, volume)
        for preset_name in ordered_presets(name, volume, None if presets is None else presets.get(name)):
            group = preset_group(preset_name, volume, gradient)
            results["groups"].setdefault(name, {})[preset_name] = {
                "group": group, "ramp_mm": round(ramp_width_mm(_tf(preset_name), volume, gradient), 3)}
            pview = dataclasses.replace(view, preset=preset_name)
            own = preset_name == view.preset
            view_lights = lights(view.azimuth)
            for e in entries(group, light_names if own else light_names[:1], quick):
                light = view_lights["grazing" if e.light == "-" else e.light]
                ident = f"{name}_{preset_name}_{e.mode}_{e.light}_{size}"
                request = default_request(volume, pview, e.request_mode, light, size)
                t = time.perf_counter()
                test = frames.converged(ident, name, request, e.composite)
                frame_s = time.perf_counter() - t
                ref = None if refs is None else refs.get(name, volume, vhash, request, e.composite)
                if ref is None:
                    continue
                mask = coverage_mask(ref, test)
                label = {"volume": name, "preset": preset_name, "group": group, "mode": e.mode, "light": e.light}
                if mask.mean() < MIN_VISIBLE:
                    results["not_visible"].append({**label, "coverage": round(float(mask.mean()), 4)})
                    continue
                m = metrics(ref, test, mask)
                row = {**label, "flip": round(m["flip"], 4), "ssim": round(m["ssim"], 4),
                       "coverage": round(float(mask.mean()), 3), "default_frame_s": round(frame_s, 2)}
                results["views"].append(row)
                print(f"{name:10s} {preset_name:26s} {group:6s} {e.mode:12s} {e.light:8s} FLIP {row['flip']:.4f} "
                      f"SSIM {row['ssim']:.4f}", file=sys.stderr, flush=True)
                if e.mode != "emission" and (group not in worst or m["flip"] > worst[group][0]["flip"]):
                    worst[group] = (row, ref, test)
                if (progression and e.mode in ILLUMINATED and e.light in ("grazing", "-")
                        and preset_name in PROGRESSION_PRESETS.get(name, ())
                        and (not quick or preset_name in QUICK_PRESETS.get(name, ()))):
                    steps = []
                    for step, total, frame in frames.progression(ident, name, request):
                        fm = metrics(ref, frame, coverage_mask(ref, frame))
                        steps.append({"step": step, "total": total, "flip": round(fm["flip"], 4),
                                      "ssim": round(fm["ssim"], 4)})
                    flips = [s_["flip"] for s_ in steps]
                    results["progression"].append({
                        **label, "steps": steps, "converged_is_minimum": flips[-1] <= min(flips) + 1e-4,
                        "falls": all(b <= a + PROGRESSION_SLACK for a, b in zip(flips, flips[1:]))})
                if interactive_size and own and e.light in ("grazing", "-"):
                    still_req = default_request(volume, pview, e.request_mode, light, interactive_size)
                    still, drag = frames.interactive(f"{name}_{e.mode}_grazing_{interactive_size}", name, still_req)
                    im = metrics(still, drag, coverage_mask(still, drag))
                    results["interactive"].append({**label, "size": interactive_size, "flip": round(im["flip"], 4),
                                                   "ssim": round(im["ssim"], 4)})
            if checkpoint is not None:
                checkpoint({**results, "seconds": round(time.perf_counter() - t_start, 1), "complete": False})
        frames.remove_volume(name)
    if refs is not None:
        refs.close()
        results["references"] = {"rendered": refs.rendered, "cached": refs.cached,
                                  "render_seconds": round(refs.seconds, 1),
                                  "settings": dataclasses.asdict(ref_settings), "code": refs.code}
    frames.close()
    results["summary"] = summarise(results["views"])
    results["targets"] = targets(results)
    results["seconds"] = round(time.perf_counter() - t_start, 1)
    results["complete"] = True
    results["worst"] = {g: {k: w[0][k] for k in ("volume", "preset", "mode", "light", "flip", "ssim")}
                        for g, w in worst.items()}
    results["_worst_images"] = {g: w[1:] for g, w in worst.items()}
    return results


def _tf(name: str):
    from voxlight.transfer import preset

    return preset(name)


def summarise(rows) -> dict:
    """Mean and worst FLIP / SSIM per group and mode."""
    out: dict = {}
    for group in GROUPS:
        for mode in ("mip", *MODES):
            sel = [r for r in rows if r["group"] == group and r["mode"] == mode]
            if not sel:
                continue
            worst = max(sel, key=lambda r: r["flip"])
            out.setdefault(group, {})[mode] = {
                "mean_flip": round(float(np.mean([r["flip"] for r in sel])), 4), "worst_flip": worst["flip"],
                "worst_view": f"{worst['volume']} {worst['preset']} {worst['light']}",
                "mean_ssim": round(float(np.mean([r["ssim"] for r in sel])), 4),
                "worst_ssim": round(min(r["ssim"] for r in sel), 4), "views": len(sel)}
    return out


TARGET_FLIP, TARGET_SSIM, TARGET_INTERACTIVE_FLIP = 0.05, 0.97, 0.10  # issue 9's targets
TARGET_ABDOMEN_AAA_FLIP = 0.10  # issue 18: the CT abdomen with CT-AAA
FLIP_TARGET_VOLUMES = ("ct_head", "mr_head")  # issue 18: converged FLIP <= 0.05 for soft and opaque presets


def targets(results: dict) -> list[dict]:
    """Issue 18's targets, each with its worst figure, the limit and whether it is met."""
    out = []

    def add(what, value, limit, at_most=True, where=""):
        out.append({"target": what, "value": round(float(value), 4), "bound": "<=" if at_most else ">=",
                    "limit": limit, "where": where, "met": bool(value <= limit if at_most else value >= limit)})

    rows = results["views"]
    for group in ("soft", "opaque"):
        for mode in ILLUMINATED:
            sel = [r for r in rows if r["group"] == group and r["mode"] == mode and r["volume"] in FLIP_TARGET_VOLUMES]
            if sel:
                w = max(sel, key=lambda r: r["flip"])
                add(f"FLIP {group} {mode} (CT head, MR head)", w["flip"], TARGET_FLIP,
                    where=f"{w['volume']} {w['preset']} {w['light']}; {sum(r['flip'] <= TARGET_FLIP for r in sel)} "
                          f"of {len(sel)} views met")
    for mode in ILLUMINATED:
        sel = [r for r in rows if r["volume"] == "ct_abdomen" and r["preset"] == "CT-AAA" and r["mode"] == mode]
        if sel:
            w = max(sel, key=lambda r: r["flip"])
            add(f"FLIP CT abdomen CT-AAA {mode}", w["flip"], TARGET_ABDOMEN_AAA_FLIP, where=w["light"])
    for p in results.get("progression", []):
        flips = [s["flip"] for s in p["steps"]]
        add(f"FLIP falls by refinement step: {p['volume']} {p['preset']} {p['mode']}",
            max(b - a for a, b in zip(flips, flips[1:])) if len(flips) > 1 else 0.0, PROGRESSION_SLACK,
            where=f"converged lowest: {'yes' if p['converged_is_minimum'] else 'no'}")
        out[-1]["met"] = out[-1]["met"] and p["converged_is_minimum"]
    ph = results.get("phantoms")
    if ph:
        lim = artifacts.TARGETS
        for surface in artifacts.SURFACES:
            for mode in ILLUMINATED:
                if surface in ph and mode in ph[surface]:
                    f = ph[surface][mode]
                    add(f"{surface} high-pass {mode}", f["high_pass"], lim["high_pass"],
                        where=f"diffuse {ph[surface]['diffuse']['high_pass']:.2f}")
                    add(f"{surface} seed-to-seed {mode}", f["seed_difference"], lim["seed_difference"],
                        where=f"diffuse {ph[surface]['diffuse']['seed_difference']:.2f}")
        for mode in artifacts.SHADOW_MODES:
            if mode in ph.get("wall", {}):
                add(f"wall lit / diffuse {mode}", ph["wall"][mode]["lit_ratio"], lim["wall_lit_ratio"], at_most=False)
                add(f"wall shadow / lit {mode}", ph["wall"][mode]["shadow_ratio"], lim["wall_shadow_ratio"])
    return out


def table(results: dict) -> str:
    """The results as markdown: per group and mode, then per preset view, the refinement,
    interactive and phantom figures, and the targets."""
    rows = results["views"]
    out = ["| group | mode | views | mean FLIP | worst FLIP (view) | mean SSIM | worst SSIM |",
           "|---|---|---|---|---|---|---|"]
    for group, modes in results["summary"].items():
        for mode, s in modes.items():
            out.append(f"| {group} | {mode} | {s['views']} | {s['mean_flip']:.3f} | {s['worst_flip']:.3f} "
                       f"({s['worst_view']}) | {s['mean_ssim']:.3f} | {s['worst_ssim']:.3f} |")
    cols = ("mip", *PRESET_MODES)
    out += ["", "| volume | preset | group | ramp mm | " + " | ".join(cols) + " |",
            "|---|---|---|---|" + "---|" * len(cols)]
    for volume, presets in results["groups"].items():
        for name, g in presets.items():
            cells = []
            for mode in cols:
                sel = [r["flip"] for r in rows if r["volume"] == volume and r["preset"] == name and r["mode"] == mode]
                cells.append(f"{max(sel):.3f}" if sel else "")
            if not any(cells):
                cells[0] = "not visible" if any(r["volume"] == volume and r["preset"] == name
                                                for r in results["not_visible"]) else ""
            out.append(f"| {volume} | {name} | {g['group']} | {g['ramp_mm']:.2f} | " + " | ".join(cells) + " |")
    if results.get("progression"):
        out += ["", "| volume | preset | mode | FLIP by refinement step (first .. converged) | falls "
                    "| converged lowest |",
                "|---|---|---|---|---|---|"]
        for p in results["progression"]:
            flips = [s["flip"] for s in p["steps"]]
            shown = flips if len(flips) <= 12 else flips[:5] + ["..."] + flips[-6:]
            text = " ".join(f if isinstance(f, str) else f"{f:.3f}" for f in shown)
            out.append(f"| {p['volume']} | {p['preset']} | {p['mode']} | {text} ({len(flips)} frames) | "
                       f"{'yes' if p['falls'] else 'no'} | {'yes' if p['converged_is_minimum'] else 'no'} |")
    if results.get("interactive"):
        out += ["", "| volume | mode | drag frame vs converged: FLIP | SSIM | target met |", "|---|---|---|---|---|"]
        for i in results["interactive"]:
            out.append(f"| {i['volume']} | {i['mode']} | {i['flip']:.3f} | {i['ssim']:.3f} | "
                       f"{'yes' if i['flip'] <= TARGET_INTERACTIVE_FLIP else 'no'} |")
    ph = results.get("phantoms")
    if ph:
        out += ["", "| phantom | mode | high-pass | / diffuse | seed-to-seed | lit-face mean | clipped |",
                "|---|---|---|---|---|---|---|"]
        for surface in artifacts.SURFACES:
            for mode, f in ph.get(surface, {}).items():
                if isinstance(f, dict) and "high_pass" in f:
                    out.append(f"| {surface} | {mode} | {f['high_pass']:.2f} | {f['ring_ratio']:.2f} | "
                               f"{f['seed_difference']:.2f} | {f['mean']:.0f} | {f['clipped']:.2f} |")
        out += ["", "| wall | lit / diffuse | shadow / lit | lit std |", "|---|---|---|---|"]
        for mode, f in ph.get("wall", {}).items():
            if isinstance(f, dict) and "lit_ratio" in f:
                out.append(f"| {mode} | {f['lit_ratio']:.2f} | {f['shadow_ratio']:.2f} | {f['lit_std']:.1f} |")
    if results.get("targets"):
        out += ["", "| target | figure | limit | met | where |", "|---|---|---|---|---|"]
        for t in results["targets"]:
            out.append(f"| {t['target']} | {t['value']:.3f} | {t['bound']} {t['limit']} | "
                       f"{'yes' if t['met'] else 'no'} | {t['where']} |")
    return "\n".join(out)


def checkout() -> dict:
    """The commit measured and the rendering code's files that differ from it (others' work in
    progress in a shared checkout is measured too)."""
    import subprocess

    def git(*a):
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout

    changed = git("status", "--porcelain", "--", "gpu", "shaders", "voxlight", "service/schemas.py").splitlines()
    return {"commit": git("rev-parse", "--short", "HEAD").strip(), "uncommitted": [line[3:] for line in changed]}


def write_worst(path: Path, ref, test) -> None:
    from voxlight.encode import write_image

    ref8, test8 = ((_float_rgb(im) * 255 + 0.5).astype(np.uint8) for im in (ref, test))
    write_image(str(path), np.concatenate([ref8, test8, flip_picture(ref, test)], axis=1))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true",
                   help="CT head and MR head, a few presets (QUICK_PRESETS), lighter references")
    p.add_argument("--volumes", nargs="*", choices=sorted(VOLUMES))
    p.add_argument("--presets", nargs="*", help="only these presets (default: every one; --quick: QUICK_PRESETS)")
    p.add_argument("--lights", nargs="*", choices=("front", "grazing", "side"))
    p.add_argument("--size", type=int, default=SIZE)
    p.add_argument("--phantom-size", type=int, default=None, help="the phantoms' frames (default 384, --quick 256; "
                                                                  "0: no phantoms)")
    p.add_argument("--no-cache", action="store_true", help="render the references again")
    p.add_argument("--out", default=None, help="results name (default quality_cpu or quality_cpu_quick)")
    p.add_argument("--save-frames", type=Path, help="only render the default frames and save them to this folder")
    p.add_argument("--frames-from", type=Path,
                   help="judge the default frames saved in this folder (e.g. by another checkout) instead")
    p.add_argument("--ablate", nargs="*", choices=sorted(ABLATIONS),
                   help="instead of the table: the converged frame with one setting at a time taken from the "
                        "reference (all of ABLATIONS if none named), against the reference")
    p.add_argument("--modes", nargs="*", choices=MODES, help="--ablate: these modes (default: the illuminated)")
    p.add_argument("--reference-code", help="use the cached references rendered by this code hash (the "
                                            "'code' of an earlier run) where the reference path is unchanged")
    p.add_argument("--table", type=Path, help="only print the markdown tables of this results file (a run "
                                              "still going too: its figures so far)")
    args = p.parse_args(argv)
    if args.table:
        results = json.loads(args.table.read_text())
        results.setdefault("summary", summarise(results["views"]))
        results.setdefault("targets", targets(results))
        print(table(results))
        return
    # --volumes with no name: the phantoms alone
    names = args.volumes if args.volumes is not None else list(QUICK_PRESETS) if args.quick else list(VOLUMES)
    light_names = args.lights or (["grazing"] if args.quick else ["front", "grazing", "side"])
    if "grazing" in light_names:  # the first light is the one the other presets and the light-independent modes use
        light_names = ["grazing"] + [n for n in light_names if n != "grazing"]
    if args.ablate is not None:
        out = run_ablations(args.volumes or ["ct_head", "mr_head"], light_names, args.modes or list(ILLUMINATED),
                            args.ablate or list(ABLATIONS), QUICK_REFERENCE if args.quick else REFERENCE,
                            size=args.size, reference_code=args.reference_code)
        emit({"benchmark": "quality_ablation", "image": f"{args.size}x{args.size}", "machine": machine(), **out},
             args.out or "quality_ablation_cpu")
        return
    presets = ({n: list(args.presets) for n in names} if args.presets else
               {n: list(QUICK_PRESETS.get(n, ())) for n in names} if args.quick else None)
    phantom_size = args.phantom_size if args.phantom_size is not None else 256 if args.quick else 384
    out_name = args.out or ("quality_cpu_quick" if args.quick else "quality_cpu")
    ref_settings = None if args.save_frames else QUICK_REFERENCE if args.quick else REFERENCE
    head = {"benchmark": "quality", "image": f"{args.size}x{args.size}", "machine": machine(),
            "command": " ".join(["bench/quality.py", *(argv if argv is not None else sys.argv[1:])]),
            "frames_from": str(args.frames_from) if args.frames_from else "this checkout", **checkout()}

    def checkpoint(partial):
        if not args.save_frames and not args.frames_from:
            emit({**head, **partial}, out_name, echo=False)

    results = run(names, light_names, ref_settings, size=args.size, progression=True,
                  interactive_size=0 if args.quick else 512, use_cache=not args.no_cache, save=args.save_frames,
                  load=args.frames_from, reference_code=args.reference_code, presets=presets, quick=args.quick,
                  phantom_size=0 if args.save_frames or args.frames_from else phantom_size, checkpoint=checkpoint)
    worst = results.pop("_worst_images", {})
    if args.save_frames:
        print(f"default frames saved to {args.save_frames}", file=sys.stderr)
        return
    if not args.frames_from:
        for group, images in worst.items():
            name = f"{args.out}_worst_{group}" if args.out else f"quality_worst_{group}{'_quick' if args.quick else ''}"
            write_worst(DOCS / f"{name}.png", *images)
    emit({**head, **results}, out_name)
    print("\n" + table(results), file=sys.stderr)


if __name__ == "__main__":
    main()
