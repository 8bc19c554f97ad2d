"""Hatching and rings in diffuse (BENCHMARKS.md 'Normals: hatching and rings in diffuse'): the
embedded demo head (voxlight/demo.py, 128^3) at the viewer's default view (camera.DEFAULT_VIEW,
DEFAULT_LIGHT), CT-Bone, converged: the cranium's high-pass residual (the frame's luminance minus
its Gaussian blur, grey levels RMS over the smooth crown) and the sphere's diffuse rings
(bench/sphere_shading.py), plus the frame time.  Writes the crown's 3x crop to --crop.

    .venv/bin/python bench/normals_hatching.py --size 384 --crop docs/normals-after.png
    .venv/bin/python bench/normals_hatching.py --paired --size 384   # the estimators, one process

--paired renders the estimators side by side on renderers of one context, each compiled from its
own sources (the tree's shaders patched in memory): `rgba8` HEAD's before (unit normals of the
plain central differences in RGBA8), `f16_plain` the plain central differences stored as the
gradient in RGBA16F, `f16_sobel` the tree's (Sobel-smoothed, RGBA16F), `on_the_fly` the normal
from the trilinear value field at +-1 voxel (6 fetches) at each shaded sample.  Frame times are
camera frames (not converged) in the order A B C D D C B A, medians over --frames rounds; the
gradient pass's over the whole volume (--volume, default the demo head) the same way.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import artifacts  # noqa: E402
from sphere_shading import Shading  # noqa: E402



def sphere_rings(r, sphere) -> dict:
    """The converged sphere's ring residual (bench/sphere_shading.py's Shading) in diffuse and
    lao_diffuse, CT-AAA at 256^2; `sphere` is added to the renderer `r` as "sphere"."""
    from voxlight.transfer import preset

    out = {}
    for mode in ("diffuse", "lao_diffuse"):
        sreq = artifacts.request(sphere, mode, 256, "CT-AAA", zoom=1.6)
        s = Shading(r.render("sphere", dataclasses.replace(sreq, converge=True)).rgba, sphere, sreq, 60.0,
                    preset("CT-AAA").specular_power)
        out[f"sphere_{mode}_rings"] = round(s.rings(), 3)
    return out

def head_request(size: int, mode: str = "diffuse"):
    from voxlight.camera import DEFAULT_LIGHT, DEFAULT_VIEW
    from voxlight.demo import demo_volume
    from voxlight.service.schemas import RenderParams, to_request

    vol = demo_volume(128)
    q = dict(mode=mode, preset="CT-Bone", width=size, height=size, background="#00000000", **DEFAULT_VIEW,
             **DEFAULT_LIGHT)
    return vol, to_request(RenderParams(**q), vol, max_image_size=4096)


def crown_residual(rgba: np.ndarray, sigma_px: float = 2.0) -> tuple[float, np.ndarray, tuple]:
    """The high-pass residual (grey levels) over the smooth crown: the top fifth of the head's
    opaque pixels, eroded away from its outline."""
    from scipy import ndimage

    lum = rgba[..., :3].astype(np.float64) @ [0.299, 0.587, 0.114]
    opaque = rgba[..., 3] > 250
    rows = np.nonzero(opaque.any(axis=1))[0]
    top, bottom = rows.min(), rows.max()
    crown = opaque.copy()
    crown[int(top + 0.22 * (bottom - top)):] = False
    crown = ndimage.binary_erosion(crown, iterations=max(3, int(4 * sigma_px)))
    high = lum - ndimage.gaussian_filter(lum, sigma_px)
    ys, xs = np.nonzero(crown)
    box = (ys.min(), ys.max() + 1, xs.min(), xs.max() + 1)
    return float(np.sqrt(np.mean(high[crown] ** 2))), high, box


OLD_GRADIENT = """    float m = length(g);
    vec3 n = m > 1e-9 ? -g / m : vec3(0.0);
    imageStore(u_gradient, p, vec4(n * 0.5 + 0.5, clamp(m * u_magnitude_scale, 0.0, 1.0)));"""
ON_THE_FLY = """    vec3 n = normalize(g.xyz + 1e-9);
    if (g.w > 0.0) {  // shaded: the trilinear value field's central differences at +-1 voxel
        vec3 d = 1.0 / vec3(textureSize(u_volume, 0)), mm = 2.0 * u_extent_mm * d;
        n = -vec3(texture(u_volume, p_tex + vec3(d.x, 0, 0)).r - texture(u_volume, p_tex - vec3(d.x, 0, 0)).r,
                  texture(u_volume, p_tex + vec3(0, d.y, 0)).r - texture(u_volume, p_tex - vec3(0, d.y, 0)).r,
                  texture(u_volume, p_tex + vec3(0, 0, d.z)).r - texture(u_volume, p_tex - vec3(0, 0, d.z)).r) / mm;
        n = normalize(n + 1e-9);
    }"""


def variant_sources(name: str) -> dict[str, str]:
    """{shader file: source} that `name` replaces in the tree's shaders (see the module's doc)."""
    from voxlight.gpu.shaderlib import shader_dir

    tree = {f: (shader_dir() / f).read_text() for f in ("gradient.comp", "include/shading.glsl")}
    plain = tree["gradient.comp"]
    for call, voxel in (("vec3 g = smoothed_gradient(rows012(lo), rows012(mid), rows012(up), u_spacing_mm, plain);", "p"),
                        ("g = smoothed_gradient(rows123(lo), rows123(mid), rows123(up), u_spacing_mm, plain);",
                         "p + ivec3(0, 1, 0)")):  # an invocation's two rows
        assert call in plain, "gradient.comp changed: update the bench's variants"
        plain = plain.replace(call, call.split("=")[0] + f"= voxel_gradient({voxel}, u_volume_size, u_spacing_mm); plain = g;")
    if name == "rgba8":
        grad = plain.replace("layout(rgba16f", "layout(rgba8")
        for voxel in ("p", "p + ivec3(0, 1, 0)"):
            store = f"imageStore(u_gradient, {voxel}, vec4(-g, clamp(length(plain) * u_magnitude_scale, 0.0, 1.0)));"
            assert store in grad, "gradient.comp changed: update the bench's variants"
            grad = grad.replace(store, "{" + " ".join(OLD_GRADIENT.replace("u_gradient, p,", f"u_gradient, {voxel},").split()) + "}")
        shading = tree["include/shading.glsl"].replace("normalize(g.xyz + 1e-9)", "normalize(g.xyz * 2.0 - 1.0 + 1e-6)")
        return {"gradient.comp": grad, "include/shading.glsl": shading}
    if name == "f16_plain":
        return {"gradient.comp": plain}
    if name == "on_the_fly":
        return {"gradient.comp": plain,
                "include/shading.glsl": tree["include/shading.glsl"].replace("    vec3 n = normalize(g.xyz + 1e-9);", ON_THE_FLY)}
    return {}


VARIANTS = ("rgba8", "f16_plain", "f16_sobel", "on_the_fly")


def variant_renderer(name: str, ctx):
    """A Renderer on `ctx` whose programs compile from `name`'s sources (patched while it is made
    and warmed: its ProgramCache keeps them) and whose gradient texture has `name`'s format."""
    import moderngl

    from voxlight.gpu import shaderlib
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=ctx)
    if name == "rgba8":
        def create(vgpu, gp=r.gradients):
            tex = gp.programs.ctx.texture3d(vgpu.shape, 4, dtype="f1")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = tex.repeat_z = False
            tex.extra = np.zeros(vgpu.skip_blocks.vmin.shape, bool)
            return tex
        r.gradients.create = create
    return r, variant_sources(name)


def patched(sources: dict[str, str]):
    import contextlib

    from voxlight.gpu import shaderlib

    @contextlib.contextmanager
    def cm():
        read = shaderlib._read
        shaderlib._read = lambda name: sources.get(name) or read(name)
        try:
            yield
        finally:
            shaderlib._read = read
    return cm()


def paired(size: int, rounds: int, volume_path: Path | None = None) -> dict:
    from voxlight import phantoms
    from voxlight.io import load_volume
    from voxlight.gpu.context import create_context

    ctx = create_context()
    vol, req = head_request(size)
    sphere = phantoms.sphere(radius_mm=60.0)
    out, renderers = {}, {}
    grad_vol = load_volume(str(volume_path)) if volume_path else vol
    for name in VARIANTS:
        r, sources = variant_renderer(name, ctx)
        renderers[name] = (r, sources)
        with patched(sources):
            r.add_volume("head", vol)
            rgba = r.render("head", dataclasses.replace(req, converge=True)).rgba
            head, _, box = crown_residual(rgba)
            fig = {"head_crown_highpass": round(head, 3)}
            r.add_volume("sphere", sphere)
            fig.update(sphere_rings(r, sphere))
            r.remove_volume("sphere")
            r.render("head", req)  # compiles the camera frame's programs
            r.add_volume("grad", grad_vol)
            r.render("grad", dataclasses.replace(req, width=32, height=32))  # the gradient's program and texture
        out[name] = fig
        out[name]["frame"] = rgba
        out[name]["box"] = box
    times = {name: [] for name in VARIANTS}
    grad_times = {name: [] for name in VARIANTS}
    for k in range(rounds):
        order = VARIANTS if k % 2 == 0 else VARIANTS[::-1]
        for name in order:
            r = renderers[name][0]
            cam = dataclasses.replace(req.camera, azimuth=req.camera.azimuth + 1 + k)
            t0 = time.perf_counter()
            r.render("head", dataclasses.replace(req, camera=cam))
            times[name].append(time.perf_counter() - t0)
            res = r._volumes["grad"]
            res.gradient.extra[:] = False
            ctx.finish()
            t0 = time.perf_counter()
            r.gradients.cover(res.gradient, res.gpu, np.ones_like(res.gradient.extra))
            ctx.finish()
            grad_times[name].append(time.perf_counter() - t0)
    for name in VARIANTS:
        out[name]["frame_ms"] = round(1000 * float(np.median(times[name])), 1)
        out[name]["frame_ratio_to_rgba8"] = round(float(np.median(times[name]) / np.median(times["rgba8"])), 3)
        out[name]["gradient_pass_ms"] = round(1000 * float(np.median(grad_times[name])), 1)
        out[name]["gradient_ratio_to_rgba8"] = round(float(np.median(grad_times[name]) / np.median(grad_times["rgba8"])), 3)
        renderers[name][0].close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=384)
    p.add_argument("--crop", type=Path, help="the crown's 3x crop (PNG)")
    p.add_argument("--frames", type=int, default=5, help="timed camera frames (not converged)")
    p.add_argument("--paired", action="store_true", help="the estimators side by side (see above)")
    p.add_argument("--volume", type=Path, help="with --paired: the volume the gradient pass is timed on")
    p.add_argument("--crops", type=Path, help="with --paired: a folder for each estimator's 3x crop")
    args = p.parse_args(argv)
    from PIL import Image

    if args.paired:
        out = paired(args.size, max(args.frames, 2), args.volume)
        for name, fig in out.items():
            frame, (y0, y1, x0, x1) = fig.pop("frame"), fig.pop("box")
            if args.crops:
                args.crops.mkdir(parents=True, exist_ok=True)
                crop = frame[y0:y1, x0:x1, :3]
                Image.fromarray(np.repeat(np.repeat(crop, 3, 0), 3, 1)).save(args.crops / f"{name}.png")
        print(json.dumps(out, indent=1))
        return 0

    from voxlight import phantoms
    from voxlight.camera import Camera
    from voxlight.gpu.renderer import Renderer

    r = Renderer()
    vol, req = head_request(args.size)
    r.add_volume("head", vol)
    rgba = r.render("head", dataclasses.replace(req, converge=True)).rgba
    head, high, (y0, y1, x0, x1) = crown_residual(rgba)
    times = []
    for k in range(args.frames + 1):  # camera frames: a new azimuth each
        cam = dataclasses.replace(req.camera, azimuth=req.camera.azimuth + 1 + k)
        t0 = time.perf_counter()
        r.render("head", dataclasses.replace(req, camera=cam))
        times.append(time.perf_counter() - t0)
    figures = {"size": args.size, "head_crown_highpass": round(head, 3),
               "head_frame_ms": round(1000 * float(np.median(times[1:])), 1)}
    sphere = phantoms.sphere(radius_mm=60.0)
    r.add_volume("sphere", sphere)
    figures.update(sphere_rings(r, sphere))
    r.close()
    print(json.dumps(figures))
    if args.crop:
        crop = rgba[y0:y1, x0:x1, :3]
        Image.fromarray(np.repeat(np.repeat(crop, 3, 0), 3, 1)).save(args.crop)
    return 0


if __name__ == "__main__":
    sys.exit(main())
