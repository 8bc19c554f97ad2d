"""Image quality of the default frames against reference renders: FLIP and SSIM.

For a fixed set of views (the CT head, an MR head and a CT abdomen; each
shading mode; three light directions, one of them grazing), a *reference* is
rendered with everything at its most accurate (illumination at full
resolution, half the sampling step in the illumination passes and the ray
caster, many LAO and scattering directions, a shadow volume of 1 mm cells,
jitter averaged over several seeds), and the *default* frame -- what the
service answers for the same view with its default parameters once the
illumination has converged -- is compared with it using NVIDIA's FLIP
(flip-evaluator; LDR, 67 pixels per degree) and SSIM (scikit-image, Gaussian
window sigma 1.5, per colour channel).  Both are averaged over the pixels the
anatomy covers (reference or default coverage > 2 %), not the background, so
an object that fills a fifth of the frame is judged on its own pixels.

Also measured:
- how the error of the default frame falls as refinement steps progress (the
  frames a viewer sees one after the other; the converged frame must be the
  closest);
- the interactive frame (what the viewer shows while dragging: 0.4 of the
  still's size, half the samples, JPEG 70, scaled up as the browser does)
  against the converged still of the same view.

The worst view is written side by side (reference | default | FLIP error map)
to docs/quality_worst.png.  References are cached under bench/.cache/quality/
keyed by every input (volume file, view, reference settings and a hash of the
rendering code), so a rerun only renders the default frames.

    .venv/bin/python bench/quality.py            # all views (first run: the references take a while)
    .venv/bin/python bench/quality.py --quick    # CT head and MR head, grazing light, fewer reference directions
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

from voxlight.camera import Camera  # noqa: E402
from voxlight.modes import MODE_NAMES as MODES, MODES as MODE_TABLE  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402

ILLUMINATED = tuple(m.name for m in MODE_TABLE.values() if m.illumination)  # the modes with cached light

CACHE = HERE / ".cache" / "quality"
DOCS = ROOT / "docs"
SIZE = 256
COVERAGE = 0.02  # alpha above which a pixel belongs to the anatomy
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
    samples_per_voxel: float = 2.0  # ray caster
    lao_directions: int = 128
    scatter_directions: int = 64
    shadow_size: int = 256  # shadow cells along the longest axis (1 mm on the CT head): in-scattering
    exact_shadows: bool = True  # the direct light marched to the light per sample, no shadow volume
    seeds: int = 4  # jittered frames averaged


REFERENCE = ReferenceSettings()
QUICK_REFERENCE = ReferenceSettings(lao_directions=64, scatter_directions=32, seeds=2)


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
    return to_request(RenderParams(**query), volume, frame_budget_ms=None, max_image_size=4096)


def reference_request(request: RenderRequest, ref: ReferenceSettings, seed: int) -> RenderRequest:
    ill = dataclasses.replace(request.illumination, lao_directions=ref.lao_directions,
                              scatter_directions=ref.scatter_directions, shadow_size=ref.shadow_size)
    return dataclasses.replace(request, illumination=ill, samples_per_voxel=ref.samples_per_voxel, seed=seed,
                               converge=True, refine_steps=0, adaptive_tolerance=0)  # every ray cast


class ReferenceRenderer:
    """A Renderer with every block at full resolution, the illumination passes at a finer step
    and no baked shortcuts (the light is looked up per sample); frames averaged over seeds."""

    def __init__(self, settings: ReferenceSettings, ctx=None):
        from voxlight.gpu.renderer import Renderer

        self.settings = settings
        # One thread, one current context: share the default renderer's.
        self.renderer = Renderer(memory_budget_bytes=16 << 30, illumination_voxels=settings.illumination_voxels,
                                 ctx=ctx, exact_shadows=settings.exact_shadows)
        self.renderer.bake_illumination = False
        self._volume_key = None

    def render(self, key: str, volume, request: RenderRequest) -> np.ndarray:
        r = self.renderer
        if self._volume_key != key:
            for old in list(r._volumes):
                r.remove_volume(old)
            r.add_volume(key, volume)
            self._volume_key = key
        cache = r.illumination  # the passes' step enters the cache keys
        cache.config = dataclasses.replace(cache.config, step_mm=self.settings.step_fraction * float(min(volume.spacing)))
        frames = [r.render(key, reference_request(request, self.settings, seed)).rgba.astype(np.float32)
                  for seed in range(1, self.settings.seeds + 1)]
        return np.mean(frames, axis=0) / 255.0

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

    def get(self, key: str, volume, volume_hash: str, request: RenderRequest) -> np.ndarray:
        ident = json.dumps({"volume": volume_hash, "request": _request_ident(request),
                            "settings": dataclasses.asdict(self.settings), "code": self.code}, sort_keys=True)
        path = CACHE / (hashlib.sha256(ident.encode()).hexdigest()[:24] + ".npy")
        if self.use_cache and path.exists():
            self.cached += 1
            return np.load(path).astype(np.float32)
        if self._renderer is None:
            self._renderer = ReferenceRenderer(self.settings, self.ctx)
        t = time.perf_counter()
        image = self._renderer.render(key, volume, request)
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
def converged_frame(renderer, key: str, request: RenderRequest) -> np.ndarray:
    return renderer.render(key, dataclasses.replace(request, converge=True)).rgba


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
    "seeds": {"seeds": True},  # ray jitter averaged over the reference's seeds: the caster's noise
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
        seeds = range(1, ref.seeds + 1) if a.get("seeds") else [request.seed]
        frames = [renderer.render(key, dataclasses.replace(req, seed=s)).rgba.astype(np.float32) for s in seeds]
        return np.mean(frames, axis=0) / 255.0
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

    def converged(self, ident: str, key: str, request: RenderRequest) -> np.ndarray:
        return self._cached(ident, lambda: [converged_frame(self.renderer, key, request)])[0]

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


def run(names, light_names, ref_settings: ReferenceSettings | None, *, size: int, progression: bool,
        interactive_size: int, use_cache: bool, save: Path | None = None, load: Path | None = None,
        reference_code: str | None = None) -> dict:
    from voxlight.io import load_volume

    frames = DefaultFrames(save=save, load=load)
    refs = None
    if ref_settings is not None:
        ctx = frames.renderer.ctx if frames.renderer is not None else None
        refs = References(ref_settings, reference_code or code_hash(), ctx, use_cache)
    results: dict = {"views": [], "progression": [], "interactive": []}
    worst = None
    t_start = time.perf_counter()
    for name in names:
        view = VOLUMES[name]
        path = SHARED_DATA / view.path
        volume = load_volume(path)
        vhash = file_hash(path)
        frames.add_volume(name, volume)
        view_lights = lights(view.azimuth)
        for mode in MODES:
            for light_name in light_names:
                if mode not in LIGHT_MODES and light_name != light_names[0]:
                    continue  # the light does not change this mode's picture
                light = view_lights[light_name]
                ident = f"{name}_{mode}_{light_name}_{size}"
                request = default_request(volume, view, mode, light, size)
                t = time.perf_counter()
                test = frames.converged(ident, name, request)
                frame_s = time.perf_counter() - t
                ref = None if refs is None else refs.get(name, volume, vhash, request)
                if ref is not None:
                    m = metrics(ref, test, coverage_mask(ref, test))
                    row = {"volume": name, "mode": mode, "light": light_name if mode in LIGHT_MODES else "-",
                           "flip": round(m["flip"], 4), "ssim": round(m["ssim"], 4),
                           "coverage": round(float(coverage_mask(ref, test).mean()), 3),
                           "default_frame_s": round(frame_s, 2)}
                    results["views"].append(row)
                    print(f"{name:10s} {mode:12s} {row['light']:8s} FLIP {row['flip']:.4f} SSIM {row['ssim']:.4f}",
                          file=sys.stderr, flush=True)
                    if mode != "emission" and (worst is None or m["flip"] > worst[0]["flip"]):
                        worst = (row, ref, test)
                if progression and mode in ILLUMINATED and light_name == "grazing":
                    seq = frames.progression(ident, name, request)
                    if ref is not None:
                        steps = []
                        for step, total, frame in seq:
                            fm = metrics(ref, frame, coverage_mask(ref, frame))
                            steps.append({"step": step, "total": total, "flip": round(fm["flip"], 4),
                                          "ssim": round(fm["ssim"], 4)})
                        flips = [s_["flip"] for s_ in steps]
                        results["progression"].append({
                            "volume": name, "mode": mode, "light": light_name, "steps": steps,
                            "converged_is_minimum": flips[-1] <= min(flips) + 1e-4,
                            "falls": all(b <= a + PROGRESSION_SLACK for a, b in zip(flips, flips[1:]))})
                if interactive_size and light_name == "grazing" and mode != "emission":
                    still_req = default_request(volume, view, mode, light, interactive_size)
                    still, drag = frames.interactive(f"{name}_{mode}_{light_name}_{interactive_size}", name,
                                                     still_req)
                    im = metrics(still, drag, coverage_mask(still, drag))
                    results["interactive"].append({"volume": name, "mode": mode, "light": light_name,
                                                   "size": interactive_size, "flip": round(im["flip"], 4),
                                                   "ssim": round(im["ssim"], 4)})
        frames.remove_volume(name)
    if refs is not None:
        refs.close()
        results["references"] = {"rendered": refs.rendered, "cached": refs.cached,
                                 "render_seconds": round(refs.seconds, 1),
                                 "settings": dataclasses.asdict(ref_settings), "code": refs.code}
    frames.close()
    results["summary"] = summarise(results["views"])
    results["seconds"] = round(time.perf_counter() - t_start, 1)
    if worst is not None:
        results["worst"] = {k: worst[0][k] for k in ("volume", "mode", "light", "flip", "ssim")}
        results["_worst_images"] = worst[1:]
    return results


def summarise(rows) -> dict:
    """Mean and worst FLIP / SSIM per mode, and per (volume, mode)."""
    out = {}
    for mode in MODES:
        sel = [r for r in rows if r["mode"] == mode]
        if not sel:
            continue
        out[mode] = {"mean_flip": round(float(np.mean([r["flip"] for r in sel])), 4),
                     "worst_flip": round(max(r["flip"] for r in sel), 4),
                     "mean_ssim": round(float(np.mean([r["ssim"] for r in sel])), 4),
                     "worst_ssim": round(min(r["ssim"] for r in sel), 4), "views": len(sel)}
    return out


TARGET_FLIP, TARGET_SSIM, TARGET_INTERACTIVE_FLIP = 0.05, 0.97, 0.10  # the targets


def table(results: dict) -> str:
    """The results as markdown: per volume and mode, the mean and worst view against the
    reference with the targets, then the refinement and interactive figures."""
    rows = results["views"]
    out = ["| volume | mode | views | mean FLIP | worst FLIP (light) | mean SSIM | worst SSIM | target met |",
           "|---|---|---|---|---|---|---|---|"]
    for volume in dict.fromkeys(r["volume"] for r in rows):
        for mode in MODES:
            sel = [r for r in rows if r["volume"] == volume and r["mode"] == mode]
            if not sel:
                continue
            worst = max(sel, key=lambda r: r["flip"])
            worst_ssim = min(r["ssim"] for r in sel)
            met = "-" if mode not in ILLUMINATED else (
                "yes" if worst["flip"] <= TARGET_FLIP and worst_ssim >= TARGET_SSIM else "no")
            out.append(f"| {volume} | {mode} | {len(sel)} | {np.mean([r['flip'] for r in sel]):.3f} | "
                       f"{worst['flip']:.3f} ({worst['light']}) | {np.mean([r['ssim'] for r in sel]):.3f} | "
                       f"{worst_ssim:.3f} | {met} |")
    if results.get("progression"):
        out += ["", "| volume | mode | FLIP by refinement step (first .. converged) | falls | converged lowest |",
                "|---|---|---|---|---|"]
        for p in results["progression"]:
            flips = " ".join(f"{s['flip']:.3f}" for s in p["steps"])
            out.append(f"| {p['volume']} | {p['mode']} | {flips} | {'yes' if p['falls'] else 'no'} | "
                       f"{'yes' if p['converged_is_minimum'] else 'no'} |")
    if results.get("interactive"):
        out += ["", "| volume | mode | drag frame vs converged: FLIP | SSIM | target met |", "|---|---|---|---|---|"]
        for i in results["interactive"]:
            out.append(f"| {i['volume']} | {i['mode']} | {i['flip']:.3f} | {i['ssim']:.3f} | "
                       f"{'yes' if i['flip'] <= TARGET_INTERACTIVE_FLIP else 'no'} |")
    return "\n".join(out)


def write_worst(path: Path, ref, test) -> None:
    from voxlight.encode import write_image

    ref8, test8 = ((_float_rgb(im) * 255 + 0.5).astype(np.uint8) for im in (ref, test))
    write_image(str(path), np.concatenate([ref8, test8, flip_picture(ref, test)], axis=1))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="CT head and MR head, grazing light, lighter references")
    p.add_argument("--volumes", nargs="*", choices=sorted(VOLUMES))
    p.add_argument("--lights", nargs="*", choices=("front", "grazing", "side"))
    p.add_argument("--size", type=int, default=SIZE)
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
    args = p.parse_args(argv)
    names = args.volumes or (["ct_head", "mr_head"] if args.quick else list(VOLUMES))
    light_names = args.lights or (["grazing"] if args.quick else ["front", "grazing", "side"])
    if "grazing" in light_names:  # the first light is the one the light-independent modes use
        light_names = ["grazing"] + [n for n in light_names if n != "grazing"]
    if args.ablate is not None:
        out = run_ablations(args.volumes or ["ct_head", "mr_head"], light_names, args.modes or list(ILLUMINATED),
                            args.ablate or list(ABLATIONS), QUICK_REFERENCE if args.quick else REFERENCE,
                            size=args.size, reference_code=args.reference_code)
        emit({"benchmark": "quality_ablation", "image": f"{args.size}x{args.size}", "machine": machine(), **out},
             args.out or "quality_ablation_cpu")
        return
    results = run(names, light_names, None if args.save_frames else QUICK_REFERENCE if args.quick else REFERENCE,
                  size=args.size, progression=True, interactive_size=0 if args.quick else 512,
                  use_cache=not args.no_cache, save=args.save_frames, load=args.frames_from,
                  reference_code=args.reference_code)
    worst = results.pop("_worst_images", None)
    if args.save_frames:
        print(f"default frames saved to {args.save_frames}", file=sys.stderr)
        return
    if worst is not None and not args.frames_from:
        write_worst(DOCS / ("quality_worst_quick.png" if args.quick else "quality_worst.png"), *worst)
    result = {"benchmark": "quality", "image": f"{args.size}x{args.size}", "machine": machine(),
              "frames_from": str(args.frames_from) if args.frames_from else "this checkout", **results}
    emit(result, args.out or ("quality_cpu_quick" if args.quick else "quality_cpu"))
    print("\n" + table(results), file=sys.stderr)


if __name__ == "__main__":
    main()
