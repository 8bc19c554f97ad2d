"""Peer side by side: voxlight against VTK's vtkGPUVolumeRayCastMapper, in one run,
on the same OpenGL driver (offscreen EGL; Mesa llvmpipe on a CPU-only machine).

    .venv/bin/python bench/vtk_peer.py [--quick] [--size 512] [--frames 5] [--out NAME]

Both render the CT head (voxlight.io.load_volume: the same LPS array, spacing
and origin) with CT-Bone at the same image size, step (finest spacing /
samples per voxel), jitter, camera (FOV 30 deg, voxlight's distance) and light
direction:

* shaded:  VTK gradient shading (ShadeOn, ambient/diffuse/specular of the
  preset)                                  vs voxlight `diffuse`;
* shadows: VTK volumetric shadows (SetVolumetricScatteringBlending,
  SetGlobalIlluminationReach, SetScatteringAnisotropy, one directional scene
  light)                                   vs voxlight `global` / `scattering`.

Frames are timed as a viewer sees them: render + RGBA readback, median of
--frames after --warmup.  (a) camera changes: azimuth +1 degree per frame,
light fixed; voxlight's illumination is cached (`scattering` converged once,
then refine_steps=0).  (b) light changes: light azimuth +1 degree per frame,
camera fixed; voxlight rebuilds the shadow volume in each frame (`global`,
refined until converged, i.e. the shadow is complete in that frame).  VTK
recomputes its shading per frame either way.

Both renderers live in one process, each with its own EGL context (voxlight's
is made current before each of its frames, VTK's Render makes its own current); the timed frames are interleaved,
frame i of each series in turn, so that both see the same load on shared CPU
cores.  The 1-minute load average is recorded.  Prints JSON (bench/results/NAME.json) and writes
docs/peer_diffuse.png and docs/peer_shadows.png (voxlight left, VTK right).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import sys
import time
from dataclasses import asdict
from pathlib import Path

# Must be set before vtk's rendering modules load (the wheel picks its window class from it).
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import CT_HEAD, ROOT, ct_head, emit, machine  # noqa: E402

from voxlight.camera import FOV_Y_DEG, Camera, direction_from_angles  # noqa: E402
from voxlight.request import IlluminationParams, RenderRequest, Shading  # noqa: E402
from voxlight.transfer import ALPHA_CLAMP, preset  # noqa: E402

PRESET = "CT-Bone"
# Targets of issue 5 (VTK time / voxlight time).
TARGETS = {"diffuse_camera": 5.0, "scattering_camera_vs_vtk_shadow": 20.0, "light_change_vs_vtk_shadow": 10.0}


# ---------------------------------------------------------------- voxlight
class _EGL:
    """Current-context bookkeeping for two EGL contexts on one thread.  moderngl's `with ctx:`
    does not take the thread from a context another library made current, so the current one
    is released first."""

    def __init__(self):
        import ctypes

        lib = ctypes.CDLL("libEGL.so.1")
        lib.eglGetCurrentContext.restype = ctypes.c_void_p
        lib.eglGetCurrentDisplay.restype = ctypes.c_void_p
        lib.eglMakeCurrent.argtypes = [ctypes.c_void_p] * 4
        self.lib = lib

    def current(self) -> int | None:
        return self.lib.eglGetCurrentContext()

    def release_current(self) -> None:
        display = self.lib.eglGetCurrentDisplay()
        if display:
            self.lib.eglMakeCurrent(display, None, None, None)


class VoxlightScene:
    """A Renderer with the CT head; every call makes its GL context current (VTK's is the other)."""

    def __init__(self, volume, tf, args):
        from voxlight.gpu.renderer import Renderer

        self.args, self.tf = args, tf
        self.egl = _EGL()
        self.renderer = Renderer(memory_budget_bytes=4 << 30)
        self.ctx = self.renderer.ctx
        self.egl_context = self.egl.current()
        self.renderer.add_volume("head", volume)
        self.shading = Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular,
                               shininess=tf.specular_power)
        self.illumination = IlluminationParams(anisotropy=args.anisotropy)
        self.stages: list[dict] = []

    def request(self, mode, azimuth=0.0, light_azimuth=0.0, **kw) -> RenderRequest:
        a = self.args
        return RenderRequest(tf=self.tf, mode=mode, width=a.size, height=a.size,
                             camera=Camera(azimuth=a.azimuth + azimuth, elevation=a.elevation),
                             light_azimuth=a.light_azimuth + light_azimuth, light_elevation=a.light_elevation,
                             samples_per_voxel=a.samples_per_voxel, jitter=True, seed=0,
                             illumination=self.illumination, shading=self.shading, **kw)

    def make_current(self) -> None:
        if self.egl.current() != self.egl_context:
            self.egl.release_current()
            self.ctx.__enter__()
            if self.egl.current() != self.egl_context:
                raise RuntimeError("cannot make voxlight's EGL context current")

    def render(self, mode, azimuth=0.0, light_azimuth=0.0, **kw):
        self.make_current()
        f = self.renderer.render("head", self.request(mode, azimuth, light_azimuth, **kw))
        self.stages.append(f.timings_ms)
        return f

    def cached_frame(self, mode):
        """A camera frame from cached, converged illumination (nothing refined in the frame)."""
        def one(i):
            f = self.render(mode, azimuth=i % 360, refine_steps=0)
            if not f.refinement.converged:
                raise RuntimeError(f"{mode}: cached illumination not converged ({f.refinement})")
        return one

    def light_change_frame(self, i):
        """A new light direction: the shadow volume is rebuilt and complete in this frame."""
        f = self.render("global", light_azimuth=i, refine_steps=64)  # stops as soon as converged
        if not f.refinement.converged or f.refinement.total < 1:
            raise RuntimeError(f"global shadow not complete after one frame: {f.refinement}")

    def close(self):
        self.make_current()
        self.renderer.close()


def _stage_medians(parts: list[dict]) -> dict:
    keys = sorted({k for p in parts for k in p})
    return {k: round(float(np.median([p.get(k, 0.0) for p in parts])), 2) for k in keys}


# ---------------------------------------------------------------- VTK
class VTKScene:
    """One offscreen EGL render window with the CT head in a vtkGPUVolumeRayCastMapper."""

    def __init__(self, volume, tf, args):
        import vtk
        from vtk.util import numpy_support

        self.vtk, self.ns = vtk, numpy_support
        self.args = args
        self.volume = volume
        nz, ny, nx = volume.data.shape
        img = vtk.vtkImageData()
        img.SetDimensions(nx, ny, nz)
        img.SetSpacing(*map(float, volume.spacing))
        img.SetOrigin(*map(float, volume.origin))
        scalars = numpy_support.numpy_to_vtk(np.ascontiguousarray(volume.data).ravel(), deep=True)
        scalars.SetName("HU")
        img.GetPointData().SetScalars(scalars)  # data[z, y, x]: x fastest, VTK's point order
        self.image = img
        # voxlight's world is the volume box centred at the origin; in VTK's (LPS) world the box
        # centre is origin + (n-1)/2 spacing (VTK's bounds run over voxel centres).
        self.centre = np.asarray(volume.origin, float) + (np.asarray(volume.shape) - 1) * np.asarray(volume.spacing) / 2

        ctf, otf = vtk.vtkColorTransferFunction(), vtk.vtkPiecewiseFunction()
        for value, r, g, b, a in tf.points:
            ctf.AddRGBPoint(float(value), float(r), float(g), float(b))
            otf.AddPoint(float(value), float(min(a, ALPHA_CLAMP)))  # opacity per mm, as voxlight's
        prop = vtk.vtkVolumeProperty()
        prop.SetColor(ctf)
        prop.SetScalarOpacity(otf)
        prop.SetScalarOpacityUnitDistance(1.0)  # opacity values are per 1 mm
        prop.SetInterpolationTypeToLinear()
        prop.SetAmbient(tf.ambient)
        prop.SetDiffuse(tf.diffuse)
        prop.SetSpecular(tf.specular)
        prop.SetSpecularPower(tf.specular_power)
        prop.SetScatteringAnisotropy(args.anisotropy)
        self.prop = prop

        mapper = vtk.vtkGPUVolumeRayCastMapper()
        mapper.SetInputData(img)
        mapper.SetAutoAdjustSampleDistances(0)
        mapper.SetLockSampleDistanceToInputSpacing(0)
        mapper.SetSampleDistance(float(np.min(volume.spacing)) / args.samples_per_voxel)
        mapper.SetImageSampleDistance(1.0)
        mapper.UseJitteringOn()
        self.mapper = mapper

        actor = vtk.vtkVolume()
        actor.SetMapper(mapper)
        actor.SetProperty(prop)
        ren = vtk.vtkRenderer()
        ren.SetBackground(0.0, 0.0, 0.0)
        ren.AddVolume(actor)
        ren.AutomaticLightCreationOff()
        light = vtk.vtkLight()
        light.SetLightTypeToSceneLight()  # fixed in the world, like voxlight's light
        light.PositionalOff()  # directional
        light.SetIntensity(1.0)
        ren.AddLight(light)
        self.light, self.ren = light, ren

        win = vtk.vtkRenderWindow()
        win.SetOffScreenRendering(1)
        win.SetSize(args.size, args.size)
        win.AddRenderer(ren)
        self.win = win
        self.pixels = vtk.vtkUnsignedCharArray()
        self.set_camera(0.0)
        self.set_light(0.0)

    def set_mode(self, mode: str) -> None:
        self.prop.ShadeOn()
        if mode == "shaded":
            self.mapper.SetVolumetricScatteringBlending(0.0)
        elif mode == "shadows":
            self.mapper.SetVolumetricScatteringBlending(self.args.vtk_blending)
            self.mapper.SetGlobalIlluminationReach(self.args.vtk_reach)
        else:
            raise ValueError(mode)

    def set_camera(self, azimuth: float) -> None:
        """voxlight's Camera -> VTK camera: same eye, view direction, up and vertical FOV."""
        volume = self.volume
        cam = Camera(azimuth=self.args.azimuth + azimuth, elevation=self.args.elevation)
        rays = cam.rays(volume.extent_mm, self.args.size, self.args.size)
        radius = 0.5 * float(np.linalg.norm(volume.extent_mm))
        dist = radius / cam.zoom / math.tan(math.radians(FOV_Y_DEG) / 2)
        eye = self.centre + rays["eye"]
        c = self.ren.GetActiveCamera()
        c.SetPosition(*eye)
        c.SetFocalPoint(*(eye + rays["forward"] * dist))
        c.SetViewUp(*rays["up"])
        c.SetViewAngle(FOV_Y_DEG)  # vertical (UseHorizontalViewAngle off)
        c.OrthogonalizeViewUp()
        self.ren.ResetCameraClippingRange()

    def set_light(self, azimuth: float) -> None:
        towards = direction_from_angles(self.args.light_azimuth + azimuth, self.args.light_elevation)
        self.light.SetFocalPoint(*self.centre)
        self.light.SetPosition(*(self.centre + towards * 1000.0))  # light travels position -> focal point

    def frame(self) -> np.ndarray:
        """Render + RGBA readback (row 0 at the top; composited over black, so alpha = 255)."""
        w, h = self.win.GetSize()
        self.win.Render()
        self.win.GetRGBACharPixelData(0, 0, w - 1, h - 1, 1, self.pixels)
        rgba = self.ns.vtk_to_numpy(self.pixels).reshape(h, w, 4)[::-1].copy()
        rgba[..., 3] = 255
        return rgba

    def capabilities(self) -> dict:
        text = self.win.ReportCapabilities() or ""
        keys = {"OpenGL vendor string": "gl_vendor", "OpenGL renderer string": "gl_renderer",
                "OpenGL version string": "gl_version", "EGL vendor string": "egl_vendor"}
        out = {}
        for line in text.splitlines():
            k, _, v = line.partition(":")
            if k.strip() in keys:
                out[keys[k.strip()]] = v.strip()
        out["window_class"] = self.win.GetClassName()
        out["vtk_version"] = self.vtk.vtkVersion.GetVTKVersion()
        return out

    def close(self) -> None:
        self.win.Finalize()


def _stats(ms: list[float]) -> dict:
    return {"median_ms": round(statistics.median(ms), 2), "min_ms": round(min(ms), 2),
            "max_ms": round(max(ms), 2), "runs": len(ms)}


def interleaved(series: dict, frames: int, warmup: int, vox: VoxlightScene | None = None) -> dict:
    """Frame i of every series in turn (so both renderers see the same machine load), i = 1, 2, ...

    series: name -> fn(i).  Returns name -> median/min/max ms of the frames after warm-up (and the
    median stage breakdown of voxlight's frames for names starting with "voxlight")."""
    times = {k: [] for k in series}
    stages = {k: [] for k in series}
    for i in range(1, warmup + frames + 1):
        for name, fn in series.items():
            if vox is not None:
                vox.stages.clear()
            t = time.perf_counter()
            fn(i)
            dt = (time.perf_counter() - t) * 1e3
            if i > warmup:
                times[name].append(dt)
                if vox is not None and name.startswith("voxlight"):
                    stages[name].extend(vox.stages)
    out = {}
    for name in series:
        out[name] = _stats(times[name])
        out[name]["times_ms"] = [round(t, 1) for t in times[name]]
        if stages[name]:
            out[name]["stages_median_ms"] = _stage_medians(stages[name])
    return out


def run(volume, tf, args) -> tuple[dict, dict, dict]:
    vox_out: dict = {}
    vtk_out: dict = {}
    images: dict = {}
    # VTK first: its EGL window initialises the (shared) EGL display; created later, it would
    # re-initialise the display and invalidate voxlight's context.  It is closed last for the
    # same reason (Finalize terminates the display).
    scene = VTKScene(volume, tf, args)
    t = time.perf_counter()
    scene.set_mode("shaded")
    scene.frame()  # context, shader compile, texture upload
    vtk_out["first_frame_ms"] = round((time.perf_counter() - t) * 1e3, 1)
    vtk_out.update(scene.capabilities())
    if "llvmpipe" not in (vtk_out.get("gl_renderer") or "") and not args.allow_other_renderer:
        print(f"warning: VTK renders on {vtk_out.get('gl_renderer')!r}, not llvmpipe", file=sys.stderr)
    images["vtk_shaded"] = scene.frame()

    vox = VoxlightScene(volume, tf, args)
    info = machine(vox.ctx)
    vox_out.update(gl_renderer=info.get("gl_renderer"), gl_version=info.get("gl_version"))
    # Illumination that camera frames reuse: scattering converged once (LAO + shadow + scattering
    # directions), global's shadow (part of it) too.
    t = time.perf_counter()
    f = vox.render("scattering", converge=True)
    vox_out["scattering_converge_ms"] = round((time.perf_counter() - t) * 1e3, 1)
    vox_out["scattering_refinement_steps"] = f.refinement.total
    vox.render("global", converge=True)
    vox.render("diffuse")  # gradient texture, built once per volume
    images["voxlight_diffuse"] = vox.render("diffuse").rgba
    images["voxlight_scattering"] = vox.render("scattering", refine_steps=0).rgba

    def vtk_camera(i):
        scene.set_camera(i % 360)
        scene.frame()

    def vtk_light(i):
        scene.set_light(i)
        scene.frame()

    n, w = args.frames, args.warmup
    # (a) camera changes, light fixed
    r = interleaved({"voxlight_diffuse": vox.cached_frame("diffuse"), "vtk_shaded": vtk_camera}, n, w, vox)
    vox_out["diffuse_camera"], vtk_out["shaded_camera"] = r["voxlight_diffuse"], r["vtk_shaded"]
    scene.set_mode("shadows")
    scene.set_camera(0.0)
    scene.frame()  # shader recompile for volumetric shadows
    images["vtk_shadows"] = scene.frame()
    r = interleaved({"voxlight_scattering": vox.cached_frame("scattering"),
                     "voxlight_global": vox.cached_frame("global"), "vtk_shadows": vtk_camera}, n, w, vox)
    vox_out["scattering_camera"], vox_out["global_camera"] = r["voxlight_scattering"], r["voxlight_global"]
    vtk_out["shadow_camera"] = r["vtk_shadows"]
    scene.set_camera(0.0)
    # (b) light changes, camera fixed
    r = interleaved({"voxlight_global": vox.light_change_frame, "vtk_shadows": vtk_light}, n, w, vox)
    vox_out["global_light_change"], vtk_out["shadow_light_change"] = r["voxlight_global"], r["vtk_shadows"]
    vox.close()
    scene.close()
    return vox_out, vtk_out, images


# ---------------------------------------------------------------- main
def side_by_side(left: np.ndarray, right: np.ndarray, gap: int = 8) -> np.ndarray:
    h = max(left.shape[0], right.shape[0])
    out = np.zeros((h, left.shape[1] + gap + right.shape[1], 4), np.uint8)
    out[..., 3] = 255
    out[: left.shape[0], : left.shape[1]] = left
    out[: right.shape[0], left.shape[1] + gap:] = right
    return out


def _git() -> dict:
    """The commit measured, and whether the renderer's sources differed from it."""
    import subprocess

    def git(*a):
        return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True).stdout.strip()

    return {"commit": git("rev-parse", "--short", "HEAD"),
            "renderer_sources_modified": bool(git("status", "--porcelain", "--", "gpu", "shaders", "voxlight"))}


def _load() -> float:
    """1-minute load average: the CPU cores are shared, so a busy machine shows here."""
    return round(os.getloadavg()[0], 2)


def ratio(a: dict, b: dict) -> float:
    return round(a["median_ms"] / b["median_ms"], 2)


def paired_ratio(a: dict, b: dict) -> float:
    """Median over i of a_i / b_i: frames i of both ran back to back, under the same load."""
    return round(statistics.median(x / y for x, y in zip(a["times_ms"], b["times_ms"])), 2)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="256x256, 3 frames, 1 warm-up, no images")
    p.add_argument("--size", type=int, default=None, help="image edge in pixels (default 512; 256 with --quick)")
    p.add_argument("--frames", type=int, default=None, help="timed frames per series (default 5; 3 with --quick)")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--samples-per-voxel", type=float, default=1.0)
    p.add_argument("--azimuth", type=float, default=20.0, help="camera azimuth of the first frame")
    p.add_argument("--elevation", type=float, default=10.0)
    p.add_argument("--light-azimuth", type=float, default=-50.0)
    p.add_argument("--light-elevation", type=float, default=35.0)
    p.add_argument("--anisotropy", type=float, default=0.0, help="Henyey-Greenstein g, both renderers")
    p.add_argument("--vtk-blending", type=float, default=1.0,
                   help="VTK SetVolumetricScatteringBlending (0 gradient only, 1 volumetric, 2 both)")
    p.add_argument("--vtk-reach", type=float, default=1.0, help="VTK SetGlobalIlluminationReach (1: global shadows)")
    p.add_argument("--images", default=None, metavar="DIR",
                   help="where peer_*.png go (default docs/; with --quick none unless given)")
    p.add_argument("--allow-other-renderer", action="store_true")
    p.add_argument("--out", default=None, help="result name (default vtk_peer_cpu, vtk_peer_cpu_quick with --quick)")
    args = p.parse_args(argv)
    args.size = args.size or (256 if args.quick else 512)
    args.frames = args.frames or (3 if args.quick else 5)
    out_name = args.out or ("vtk_peer_cpu_quick" if args.quick else "vtk_peer_cpu")

    t_start = time.perf_counter()
    volume = ct_head()
    tf = preset(PRESET)
    step_mm = float(np.min(volume.spacing)) / args.samples_per_voxel

    load = {"start": _load()}
    vox, vtk_res, images = run(volume, tf, args)
    load["end"] = _load()

    ratios = {
        "diffuse_camera": ratio(vtk_res["shaded_camera"], vox["diffuse_camera"]),
        "scattering_camera_vs_vtk_shadow": ratio(vtk_res["shadow_camera"], vox["scattering_camera"]),
        "light_change_vs_vtk_shadow": ratio(vtk_res["shadow_light_change"], vox["global_light_change"]),
        "global_camera_vs_vtk_shadow": ratio(vtk_res["shadow_camera"], vox["global_camera"]),
    }
    paired = {
        "diffuse_camera": paired_ratio(vtk_res["shaded_camera"], vox["diffuse_camera"]),
        "scattering_camera_vs_vtk_shadow": paired_ratio(vtk_res["shadow_camera"], vox["scattering_camera"]),
        "light_change_vs_vtk_shadow": paired_ratio(vtk_res["shadow_light_change"], vox["global_light_change"]),
        "global_camera_vs_vtk_shadow": paired_ratio(vtk_res["shadow_camera"], vox["global_camera"]),
    }
    result = {
        "benchmark": "vtk_peer",
        "command": "bench/vtk_peer.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "machine": machine(),
        "git": _git(),
        "volume": {"file": str(CT_HEAD.relative_to(CT_HEAD.parents[2])), "shape": list(volume.shape),
                   "spacing": list(map(float, volume.spacing)), "origin": list(map(float, volume.origin))},
        "settings": {
            "image": f"{args.size}x{args.size}", "frames": args.frames, "warmup": args.warmup,
            "preset": PRESET, "step_mm": step_mm, "samples_per_voxel": args.samples_per_voxel,
            "jitter": True, "fov_y_deg": FOV_Y_DEG,
            "camera": {"azimuth": args.azimuth, "elevation": args.elevation, "per_frame": "+1 deg azimuth"},
            "light": {"azimuth": args.light_azimuth, "elevation": args.light_elevation, "type": "directional",
                      "per_frame": "+1 deg light azimuth (light-change series)"},
            "shading": {"ambient": tf.ambient, "diffuse": tf.diffuse, "specular": tf.specular,
                        "specular_power": tf.specular_power},
            "anisotropy": args.anisotropy,
            "voxlight": {"illumination": asdict(IlluminationParams(anisotropy=args.anisotropy)),
                         "preintegrated": True, "empty_space_skipping": True},
            "vtk": {"mapper": "vtkGPUVolumeRayCastMapper", "scalar_opacity_unit_distance_mm": 1.0,
                    "sample_distance_mm": step_mm, "auto_adjust_sample_distances": 0, "jittering": 1,
                    "volumetric_scattering_blending": args.vtk_blending,
                    "global_illumination_reach": args.vtk_reach, "scattering_anisotropy": args.anisotropy,
                    "light": "one vtkLight, scene light, directional"},
            "timing": "median wall ms of render + RGBA readback per frame, after warm-up",
        },
        "load_average_1min": load,
        "voxlight": vox,
        "vtk": vtk_res,
        "ratios_vtk_over_voxlight": ratios,
        "ratios_paired_median": paired,
        "targets": {k: {"target": v, "ratio": ratios[k], "met": ratios[k] >= v} for k, v in TARGETS.items()},
    }
    images_dir = args.images or (None if args.quick else str(ROOT / "docs"))
    if images_dir:
        from voxlight.encode import write_image

        docs = Path(images_dir)
        docs.mkdir(parents=True, exist_ok=True)
        write_image(str(docs / "peer_diffuse.png"), side_by_side(images["voxlight_diffuse"], images["vtk_shaded"]))
        write_image(str(docs / "peer_shadows.png"), side_by_side(images["voxlight_scattering"], images["vtk_shadows"]))
        result["images"] = {str(docs / "peer_diffuse.png"): "voxlight diffuse | VTK gradient shading",
                            str(docs / "peer_shadows.png"): "voxlight scattering (converged) | VTK volumetric shadows"}
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    emit(result, out_name)


if __name__ == "__main__":
    main()
