"""Peer side by side: voxlight against VTK's two volume mappers, in one run, on the same
OpenGL driver (offscreen EGL; Mesa llvmpipe on a CPU-only machine):
vtkGPUVolumeRayCastMapper, and vtkFixedPointVolumeRayCastMapper, VTK's software ray caster
(what a VTK, ParaView or 3D Slicer user without a GPU renders with: multi-threaded on every
core, space leaping, encoded normals).

    .venv/bin/python bench/vtk_peer.py [--quick] [--size 512] [--frames 7] [--no-quality] [--out NAME]

All render the CT head (voxlight.io.load_volume: the same LPS array, spacing and origin) with
CT-Bone (VTK's scalar opacity unit distance 1 mm, so all read the preset's opacity per mm) at
the same image size, step (finest spacing / samples per voxel: VTK's SampleDistance, with
auto-adjust and the lock to the input spacing off, one ray per pixel), camera (FOV 30 deg,
voxlight's distance) and light direction (one directional scene light); voxlight and the GPU
mapper jitter, the fixed-point caster has no jitter:

* shaded:  VTK gradient shading (ShadeOn, ambient/diffuse/specular of the preset), both
  mappers                                  vs voxlight `diffuse` (also at --fine-samples-per-voxel,
  nearer its own reference), and the fixed-point one also
  vs voxlight `lao`, `lao_diffuse` and `scattering` (what a voxlight user looks at);
* shadows: VTK GPU volumetric shadows (SetVolumetricScatteringBlending,
  SetGlobalIlluminationReach, SetScatteringAnisotropy)
                                           vs voxlight `global` / `scattering`.

Frames are timed as a viewer sees them: render + RGBA readback, median of --frames after
--warmup.  (a) camera changes: azimuth +1 degree per frame, light fixed; voxlight's
illumination is cached (converged once, then refine_steps=0).  (b) light changes: light
azimuth +1 degree per frame, camera fixed; voxlight rebuilds the shadow volume in each frame
(`global`, refined until converged, i.e. the shadow is complete in that frame).  VTK
recomputes its shading per frame either way.

Equal quality: each renderer's frame of the first camera is compared (FLIP, SSIM;
bench/frame_quality.py) with that renderer's own high-quality render of the same view,
so a speed-up can never come from a worse picture.

All renderers live in one process, each with its own EGL context (voxlight's is made current
before each of its frames, VTK's Render makes its own current); the timed frames are
interleaved, frame i of each series in turn, so that all see the same load on shared CPU
cores, and ratios are paired medians.  The 1-minute load average is recorded.  Prints JSON
(bench/results/NAME.json) and writes docs/peer_diffuse.png (voxlight | VTK GPU | VTK
fixed-point), docs/peer_shadows.png (voxlight | VTK GPU) and docs/peer_fixed_point_modes.png
(voxlight lao | lao_diffuse | scattering | VTK fixed-point).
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

from voxlight.camera import FOV_Y_DEG, Camera, Light, direction_from_angles  # noqa: E402
from voxlight.request import IlluminationParams, RenderRequest, Shading  # noqa: E402
from voxlight.transfer import ALPHA_CLAMP, preset  # noqa: E402

PRESET = "CT-Bone"
# Targets (VTK time / voxlight time, paired): issue 5 against the GPU mapper, issue 10 against
# the fixed-point (software) ray caster's shaded frame.
TARGETS = {"diffuse_camera": 5.0, "scattering_camera_vs_vtk_shadow": 20.0, "light_change_vs_vtk_shadow": 10.0,
           "fixed_point_vs_diffuse": 2.0, "fixed_point_vs_lao_diffuse": 3.0, "fixed_point_vs_scattering": 3.0}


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
        kw.setdefault("samples_per_voxel", a.samples_per_voxel)
        return RenderRequest(tf=self.tf, mode=mode, width=a.size, height=a.size,
                             camera=Camera(azimuth=a.azimuth + azimuth, elevation=a.elevation, fit="volume"),
                             light=Light(a.light_azimuth + light_azimuth, a.light_elevation),
                             jitter=True, seed=0,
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

    def cached_frame(self, mode, **kw):
        """A camera frame from cached, converged illumination (nothing refined in the frame)."""
        def one(i):
            f = self.render(mode, azimuth=i % 360, refine_steps=0, **kw)
            if not f.refinement.illumination_converged:  # (each new view: one averaged pass)
                raise RuntimeError(f"{mode}: cached illumination not converged ({f.refinement})")
        return one

    def light_change_frame(self, i):
        """A new light direction: the shadow volume is rebuilt and complete in this frame."""
        f = self.render("global", light_azimuth=i, refine_steps=64)  # stops as soon as converged
        if not f.refinement.illumination_converged or f.refinement.total - f.refinement.frames < 1:
            raise RuntimeError(f"global shadow not complete after one frame: {f.refinement}")

    def close(self):
        self.make_current()
        self.renderer.close()


def _stage_medians(parts: list[dict]) -> dict:
    keys = sorted({k for p in parts for k in p})
    return {k: round(float(np.median([p.get(k, 0.0) for p in parts])), 2) for k in keys}


# ---------------------------------------------------------------- VTK
class VTKScene:
    """One offscreen EGL render window with the CT head in a vtkGPUVolumeRayCastMapper
    (kind "gpu") or a vtkFixedPointVolumeRayCastMapper (kind "fixed_point")."""

    def __init__(self, volume, tf, args, kind: str = "gpu"):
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

        self.kind = kind
        if kind == "gpu":
            mapper = vtk.vtkGPUVolumeRayCastMapper()
            mapper.UseJitteringOn()
        elif kind == "fixed_point":
            # VTK's software ray caster, what VTK / ParaView / 3D Slicer render with on a CPU:
            # multi-threaded, space leaping on its min-max volume, encoded normals (ShadeOn).
            mapper = vtk.vtkFixedPointVolumeRayCastMapper()
            mapper.SetNumberOfThreads(args.vtk_threads or os.cpu_count() or 1)
            # Without auto-adjust it keeps SampleDistance and ImageSampleDistance whatever the
            # desired update rate (InteractiveSampleDistance and the image sample distance
            # bounds are only read by the auto-adjust: pinned to the same values anyway).
            mapper.SetMinimumImageSampleDistance(1.0)
            mapper.SetMaximumImageSampleDistance(1.0)
            mapper.SetIntermixIntersectingGeometry(0)  # no geometry in the scene
        else:
            raise ValueError(kind)
        mapper.SetInputData(img)
        mapper.SetAutoAdjustSampleDistances(0)
        mapper.SetLockSampleDistanceToInputSpacing(0)
        mapper.SetImageSampleDistance(1.0)
        self.mapper = mapper
        self.set_sample_distance(float(np.min(volume.spacing)) / args.samples_per_voxel)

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

    def set_sample_distance(self, mm: float) -> None:
        self.mapper.SetSampleDistance(mm)
        if self.kind == "fixed_point":
            self.mapper.SetInteractiveSampleDistance(mm)

    def set_mode(self, mode: str) -> None:
        self.prop.ShadeOn()
        if self.kind == "fixed_point":
            if mode != "shaded":
                raise ValueError(f"VTK's fixed-point ray caster has no {mode!r} mode")
        elif mode == "shaded":
            self.mapper.SetVolumetricScatteringBlending(0.0)
        elif mode == "shadows":
            self.mapper.SetVolumetricScatteringBlending(self.args.vtk_blending)
            self.mapper.SetGlobalIlluminationReach(self.args.vtk_reach)
        else:
            raise ValueError(mode)

    def set_camera(self, azimuth: float) -> None:
        """voxlight's Camera -> VTK camera: same eye, view direction, up and vertical FOV."""
        volume = self.volume
        cam = Camera(azimuth=self.args.azimuth + azimuth, elevation=self.args.elevation, fit="volume")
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


CAMERA_MODES = ("diffuse", "lao", "lao_diffuse", "scattering")  # voxlight's camera frames against VTK's shaded ones
# The same frames with image-space adaptive sampling (gpu/adaptive.py, opt-in) at 4 levels, in the
# same run: its A/B against the default, every ray cast.
ADAPTIVE_MODES = ("diffuse", "lao_diffuse", "scattering")
ADAPTIVE = {"adaptive_tolerance": 4}


def run(volume, tf, args) -> dict:
    """All series in one process.  Returns {"voxlight", "vtk", "vtk_fixed_point", "images", "quality"}."""
    vox_out: dict = {}
    vtk_out: dict = {}
    fp_out: dict = {}
    images: dict = {}
    # VTK first: its EGL windows initialise the (shared) EGL display; created later, they would
    # re-initialise the display and invalidate voxlight's context.  They are closed last for the
    # same reason (Finalize terminates the display).
    scene = VTKScene(volume, tf, args)
    fixed = VTKScene(volume, tf, args, "fixed_point")
    for s, out in ((scene, vtk_out), (fixed, fp_out)):
        t = time.perf_counter()
        s.set_mode("shaded")
        s.frame()  # context, shader compile, texture upload; the fixed-point caster's normals
        out["first_frame_ms"] = round((time.perf_counter() - t) * 1e3, 1)
        out.update(s.capabilities())
    fp_out["threads"] = fixed.mapper.GetNumberOfThreads()
    fp_out["sample_distance_mm"] = fixed.mapper.GetSampleDistance()
    if "llvmpipe" not in (vtk_out.get("gl_renderer") or "") and not args.allow_other_renderer:
        print(f"warning: VTK renders on {vtk_out.get('gl_renderer')!r}, not llvmpipe", file=sys.stderr)
    images["vtk_shaded"] = scene.frame()
    images["vtk_fixed_point"] = fixed.frame()

    vox = VoxlightScene(volume, tf, args)
    info = machine(vox.ctx)
    vox_out.update(gl_renderer=info.get("gl_renderer"), gl_version=info.get("gl_version"))
    # Illumination that camera frames reuse: scattering converged once (LAO + shadow + scattering
    # directions), global's shadow (part of it) and lao / lao_diffuse (the LAO) too.
    t = time.perf_counter()
    f = vox.render("scattering", converge=True)
    vox_out["scattering_converge_ms"] = round((time.perf_counter() - t) * 1e3, 1)
    vox_out["scattering_refinement_steps"] = f.refinement.total - f.refinement.frames  # the illumination's
    for mode in ("global", "lao", "lao_diffuse"):
        vox.render(mode, converge=True)
    for mode in (*CAMERA_MODES, "global"):
        vox.render(mode, refine_steps=0)  # the gradient texture; the pre-lit volume of a converged state
        images[f"voxlight_{mode}"] = vox.render(mode, refine_steps=0).rgba
    fine = {"samples_per_voxel": args.fine_samples_per_voxel}
    vox.render("diffuse", refine_steps=0, **fine)  # its pre-integration table
    images["voxlight_diffuse_fine"] = vox.render("diffuse", refine_steps=0, **fine).rgba
    for mode in ADAPTIVE_MODES:
        images[f"voxlight_{mode}_adaptive"] = vox.render(mode, refine_steps=0, **ADAPTIVE).rgba

    def vtk_camera(s):
        def one(i):
            s.set_camera(i % 360)
            s.frame()
        return one

    def vtk_light(i):
        scene.set_light(i)
        scene.frame()

    n, w = args.frames, args.warmup
    # (a) camera changes, light fixed: voxlight's camera frames, VTK's GPU and fixed-point shaded frames
    r = interleaved({**{f"voxlight_{m}": vox.cached_frame(m) for m in CAMERA_MODES},
                     "voxlight_diffuse_fine": vox.cached_frame("diffuse", **fine),
                     **{f"voxlight_{m}_adaptive": vox.cached_frame(m, **ADAPTIVE) for m in ADAPTIVE_MODES},
                     "vtk_shaded": vtk_camera(scene), "vtk_fixed_point_shaded": vtk_camera(fixed)}, n, w, vox)
    for m in CAMERA_MODES:
        vox_out[f"{m}_camera"] = r[f"voxlight_{m}"]
    vox_out["diffuse_fine_camera"] = r["voxlight_diffuse_fine"]
    for m in ADAPTIVE_MODES:
        vox_out[f"{m}_adaptive_camera"] = r[f"voxlight_{m}_adaptive"]
    vtk_out["shaded_camera"], fp_out["shaded_camera"] = r["vtk_shaded"], r["vtk_fixed_point_shaded"]
    scene.set_mode("shadows")
    scene.set_camera(0.0)
    scene.frame()  # shader recompile for volumetric shadows
    images["vtk_shadows"] = scene.frame()
    r = interleaved({"voxlight_scattering": vox.cached_frame("scattering"),
                     "voxlight_global": vox.cached_frame("global"), "vtk_shadows": vtk_camera(scene)}, n, w, vox)
    vox_out["scattering_camera_shadow_series"], vox_out["global_camera"] = r["voxlight_scattering"], r["voxlight_global"]
    vtk_out["shadow_camera"] = r["vtk_shadows"]
    scene.set_camera(0.0)
    # (b) light changes, camera fixed
    r = interleaved({"voxlight_global": vox.light_change_frame, "vtk_shadows": vtk_light}, n, w, vox)
    vox_out["global_light_change"], vtk_out["shadow_light_change"] = r["voxlight_global"], r["vtk_shadows"]
    scene.set_light(0.0)

    quality = own_reference_quality(vox, scene, fixed, volume, images) if args.quality else None
    vox.close()
    fixed.close()
    scene.close()
    return {"voxlight": vox_out, "vtk": vtk_out, "vtk_fixed_point": fp_out, "images": images, "quality": quality}


def own_reference_quality(vox: VoxlightScene, scene: VTKScene, fixed: VTKScene, volume, images: dict) -> dict:
    """FLIP / SSIM of each renderer's first-camera frame against that renderer's own
    high-quality render of the same view (bench/frame_quality.py), and the pictures' mean
    brightness against voxlight `diffuse`'s."""
    from frame_quality import (REFERENCE_VTK_SAMPLE_DISTANCE_MM, VoxlightReference, against_own_reference,
                               covered_on_black, mean_luminance)

    t = time.perf_counter()
    out: dict = {}
    vox.make_current()
    reference = VoxlightReference(vox.ctx, volume)
    for mode in (*CAMERA_MODES, "global"):
        vox.make_current()
        ref = reference.render(vox.request(mode))
        out[f"voxlight_{mode}"] = against_own_reference(ref, images[f"voxlight_{mode}"])
        if mode == "diffuse":
            out["voxlight_diffuse_fine"] = against_own_reference(ref, images["voxlight_diffuse_fine"])
        if mode in ADAPTIVE_MODES:
            out[f"voxlight_{mode}_adaptive"] = against_own_reference(ref, images[f"voxlight_{mode}_adaptive"])
    vox.make_current()
    reference.close()
    refs = {}
    for s, key, mode in ((scene, "vtk_shadows", "shadows"), (scene, "vtk_shaded", "shaded"),
                         (fixed, "vtk_fixed_point", "shaded")):
        s.set_mode(mode)
        s.set_camera(0.0)
        s.set_sample_distance(REFERENCE_VTK_SAMPLE_DISTANCE_MM)
        s.frame()  # a new sample distance may rebuild shaders / tables
        refs[key] = s.frame()
        s.set_sample_distance(float(np.min(volume.spacing)) / vox.args.samples_per_voxel)
        out[key] = against_own_reference(refs[key], images[key])
    # Brightness of each picture over the pixels any of the shaded frames covers.
    mask = covered_on_black(images["voxlight_diffuse"], images["vtk_shaded"], images["vtk_fixed_point"])
    base = mean_luminance(images["voxlight_diffuse"], mask)
    out["mean_luminance_vs_voxlight_diffuse"] = {
        k: round(mean_luminance(images[k], mask) / base, 3)
        for k in ("voxlight_lao", "voxlight_lao_diffuse", "voxlight_scattering", "vtk_shaded", "vtk_fixed_point")}
    # The same two VTK pictures unshaded (ShadeOff): equal brightness shows that the set-ups
    # agree (opacity per mm, colour, camera) and that the shaded difference is the shading model.
    unshaded = {}
    for s in (scene, fixed):
        s.set_mode("shaded")
        s.prop.ShadeOff()
        s.frame()
        unshaded[s.kind] = s.frame()
        s.prop.ShadeOn()
    both = covered_on_black(*unshaded.values())
    out["unshaded_mean_luminance_fixed_point_over_gpu"] = round(
        mean_luminance(unshaded["fixed_point"], both) / mean_luminance(unshaded["gpu"], both), 3)
    out["reference"] = {"voxlight": "samples_per_voxel 4, illumination at full resolution (converged), "
                                    "4 jittered frames averaged",
                        "vtk": f"SampleDistance {REFERENCE_VTK_SAMPLE_DISTANCE_MM} mm, ImageSampleDistance 1",
                        "mask": "pixels where either frame is above 2/255 in some channel (black background)"}
    out["wall_s"] = round(time.perf_counter() - t, 1)
    return out


# ---------------------------------------------------------------- main
def side_by_side(*images: np.ndarray, gap: int = 8) -> np.ndarray:
    """The images left to right on black, `gap` pixels apart."""
    h = max(im.shape[0] for im in images)
    width = sum(im.shape[1] for im in images) + gap * (len(images) - 1)
    out = np.zeros((h, width, 4), np.uint8)
    out[..., 3] = 255
    x = 0
    for im in images:
        out[: im.shape[0], x: x + im.shape[1]] = im
        x += im.shape[1] + gap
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
    p.add_argument("--frames", type=int, default=None, help="timed frames per series (default 7; 3 with --quick)")
    p.add_argument("--warmup", type=int, default=1)
    p.add_argument("--samples-per-voxel", type=float, default=1.0)
    p.add_argument("--fine-samples-per-voxel", type=float, default=2.0,
                   help="voxlight diffuse at this finer step too, in series (a): nearer its reference")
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
    p.add_argument("--vtk-threads", type=int, default=None,
                   help="threads of VTK's fixed-point ray caster (default: every CPU core)")
    p.add_argument("--quality", action=argparse.BooleanOptionalAction, default=None,
                   help="FLIP / SSIM against each renderer's own reference (default on; off with --quick)")
    p.add_argument("--allow-other-renderer", action="store_true")
    p.add_argument("--out", default=None, help="result name (default vtk_peer_cpu, vtk_peer_cpu_quick with --quick)")
    args = p.parse_args(argv)
    args.size = args.size or (256 if args.quick else 512)
    args.frames = args.frames or (3 if args.quick else 7)
    args.quality = (not args.quick) if args.quality is None else args.quality
    out_name = args.out or ("vtk_peer_cpu_quick" if args.quick else "vtk_peer_cpu")

    t_start = time.perf_counter()
    volume = ct_head()
    tf = preset(PRESET)
    step_mm = float(np.min(volume.spacing)) / args.samples_per_voxel

    load = {"start": _load()}
    res = run(volume, tf, args)
    load["end"] = _load()
    vox, vtk_res, fp_res, images = res["voxlight"], res["vtk"], res["vtk_fixed_point"], res["images"]

    # name -> (peer series, voxlight series), both from one interleaved run
    pairs = {
        "diffuse_camera": (vtk_res["shaded_camera"], vox["diffuse_camera"]),
        "scattering_camera_vs_vtk_shadow": (vtk_res["shadow_camera"], vox["scattering_camera_shadow_series"]),
        "light_change_vs_vtk_shadow": (vtk_res["shadow_light_change"], vox["global_light_change"]),
        "global_camera_vs_vtk_shadow": (vtk_res["shadow_camera"], vox["global_camera"]),
        **{f"fixed_point_vs_{m}": (fp_res["shaded_camera"], vox[f"{m}_camera"]) for m in CAMERA_MODES},
        "fixed_point_vs_diffuse_fine": (fp_res["shaded_camera"], vox["diffuse_fine_camera"]),
        **{f"fixed_point_vs_{m}_adaptive": (fp_res["shaded_camera"], vox[f"{m}_adaptive_camera"])
           for m in ADAPTIVE_MODES},
        **{f"every_ray_vs_adaptive_{m}": (vox[f"{m}_camera"], vox[f"{m}_adaptive_camera"]) for m in ADAPTIVE_MODES},
        "fixed_point_vs_vtk_gpu_shaded": (fp_res["shaded_camera"], vtk_res["shaded_camera"]),
    }
    ratios = {k: ratio(a, b) for k, (a, b) in pairs.items()}
    paired = {k: paired_ratio(a, b) for k, (a, b) in pairs.items()}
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
            "vtk_fixed_point": {"mapper": "vtkFixedPointVolumeRayCastMapper", "threads": fp_res["threads"],
                                "sample_distance_mm": fp_res["sample_distance_mm"], "image_sample_distance": 1.0,
                                "auto_adjust_sample_distances": 0, "lock_sample_distance_to_input_spacing": 0,
                                "shade": 1, "space_leaping": "built in (min-max volume)",
                                "normals": "encoded (vtkFiniteDifferenceGradientEstimator)", "jittering": "none"},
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
        "vtk_fixed_point": fp_res,
        "ratios_vtk_over_voxlight": ratios,
        "ratios_paired_median": paired,
        "quality_against_own_reference": res["quality"],
        "targets": {k: {"target": v, "paired_ratio": paired[k], "met": paired[k] >= v} for k, v in TARGETS.items()},
    }
    images_dir = args.images or (None if args.quick else str(ROOT / "docs"))
    if images_dir:
        from voxlight.encode import write_image

        docs = Path(images_dir)
        docs.mkdir(parents=True, exist_ok=True)
        pictures = {
            "peer_diffuse.png": (("voxlight_diffuse", "vtk_shaded", "vtk_fixed_point"),
                                 "voxlight diffuse | VTK GPU gradient shading | VTK fixed-point (software) shading"),
            "peer_shadows.png": (("voxlight_scattering", "vtk_shadows"),
                                 "voxlight scattering (converged) | VTK GPU volumetric shadows"),
            "peer_fixed_point_modes.png": (("voxlight_lao", "voxlight_lao_diffuse", "voxlight_scattering",
                                            "vtk_fixed_point"),
                                           "voxlight lao | lao_diffuse | scattering (converged) | "
                                           "VTK fixed-point shading"),
        }
        result["images"] = {}
        for name, (keys, caption) in pictures.items():
            write_image(str(docs / name), side_by_side(*(images[k] for k in keys)))
            result["images"][str(docs / name)] = caption
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    emit(result, out_name)


if __name__ == "__main__":
    main()
