"""Command line: `voxlight info`, `voxlight render`, `voxlight serve`.

Errors go to stderr with a non-zero exit code (2 for bad input, 3 when no
GPU context can be created).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .camera import Camera
from .modes import MODE_NAMES
from .request import IlluminationParams, RenderRequest, Shading
from .volume import VolumeError


def _load(input_path: str):
    from .demo import DEMO_ID, demo_volume

    if input_path == DEMO_ID and not Path(input_path).exists():
        return demo_volume()
    from .io import load_volume

    return load_volume(input_path)


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 512x512, got {text!r}") from None
    if not (1 <= w <= 4096 and 1 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"size {w}x{h} outside 1..4096")
    return w, h


def _colour(text: str) -> tuple[float, float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) not in (3, 4) or not all(0 <= v <= 1 for v in parts):
        raise argparse.ArgumentTypeError("background is r,g,b[,a] with values in 0..1")
    return tuple(parts + [1.0] * (4 - len(parts)))  # type: ignore[return-value]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="voxlight", description="Headless illuminated volume rendering")
    sub = p.add_subparsers(dest="command", required=True)

    info = sub.add_parser("info", help="print a volume's geometry as JSON")
    info.add_argument("input", help="a file, a DICOM folder, a zip, or 'demo'")

    r = sub.add_parser("render", help="render a volume to PNG/JPEG/WebP")
    r.add_argument("input", help="a file, a DICOM folder, a zip, or 'demo' (with --server: a volume id or a file to upload)")
    r.add_argument("-o", "--output", required=True, help="output image (.png, .jpg, .webp)")
    tf = r.add_mutually_exclusive_group()
    tf.add_argument("--preset", help="transfer-function preset name (see `voxlight presets`)")
    tf.add_argument("--tf", help="transfer function JSON file {\"points\": [[value,r,g,b,alpha],...]}")
    r.add_argument("--mode", choices=MODE_NAMES, default="diffuse")
    r.add_argument("--size", type=_size, default=(512, 512), metavar="WxH")
    r.add_argument("--azimuth", type=float, default=0.0)
    r.add_argument("--elevation", type=float, default=0.0)
    r.add_argument("--zoom", type=float, default=1.0)
    r.add_argument("--pan", type=float, nargs=2, default=(0.0, 0.0), metavar=("X", "Y"))
    r.add_argument("--projection", choices=("perspective", "orthographic"), default="perspective")
    r.add_argument("--light-azimuth", type=float, default=30.0)
    r.add_argument("--light-elevation", type=float, default=30.0)
    r.add_argument("--background", type=_colour, default=(0.0, 0.0, 0.0, 1.0), metavar="R,G,B[,A]")
    r.add_argument("--samples-per-voxel", type=float, default=1.0)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--no-skip", action="store_true", help="disable empty-space skipping")
    steps = r.add_mutually_exclusive_group()
    steps.add_argument("--steps", type=int, default=None, help="illumination refinement steps before writing")
    steps.add_argument("--converge", action="store_true", help="refine illumination until converged")
    r.add_argument("--turntable", type=int, default=0, metavar="N", help="write N frames around the volume")
    r.add_argument("--lao-directions", type=int, default=32)
    r.add_argument("--lao-radius", type=float, default=None, help="LAO sphere radius in mm")
    r.add_argument("--shadow-size", type=float, default=64, help="shadow volume edge (32..256) or fraction (<=1)")
    r.add_argument("--segment-length", type=float, default=None, help="local piecewise segment length in mm")
    r.add_argument("--scatter-directions", type=int, default=16)
    r.add_argument("--anisotropy", type=float, default=0.0, help="Henyey-Greenstein g in (-1, 1)")
    r.add_argument("--emission", type=float, default=None, metavar="STRENGTH",
                   help="LAO with emission: emissive material lights its surroundings")
    r.add_argument("--quality", type=int, default=90, help="JPEG/WebP quality")
    r.add_argument("--server", help="render through a running voxlight service at this URL")

    # The service's own parser reads these (voxlight.service.app.build_parser), so
    # that `info` and `render` do not import the web stack.
    sub.add_parser("serve", add_help=False,
                   help="start the HTTP service (settings also from VOXLIGHT_* variables; serve --help)")

    sub.add_parser("presets", help="list transfer-function presets")
    return p


def _request_from_args(args, tf, azimuth: float) -> RenderRequest:
    shadow = args.shadow_size if args.shadow_size <= 1 else int(args.shadow_size)
    illum = IlluminationParams(
        lao_directions=args.lao_directions, lao_radius_mm=args.lao_radius, shadow_size=shadow,
        segment_length_mm=args.segment_length, scatter_directions=args.scatter_directions,
        anisotropy=args.anisotropy, emission=args.emission is not None,
        emission_strength=args.emission if args.emission is not None else 1.0)
    shading = Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular,
                      shininess=tf.specular_power)
    w, h = args.size
    return RenderRequest(
        tf=tf, mode=args.mode, width=w, height=h,
        camera=Camera(azimuth=azimuth, elevation=args.elevation, zoom=args.zoom,
                      pan=tuple(args.pan), projection=args.projection),
        light_azimuth=args.light_azimuth, light_elevation=args.light_elevation,
        background=args.background, samples_per_voxel=args.samples_per_voxel, seed=args.seed,
        skip_empty=not args.no_skip, illumination=illum, shading=shading,
        refine_steps=args.steps if args.steps is not None else 1, converge=args.converge)


def turntable_frames(path: str, n: int, azimuth: float) -> list[tuple[Path, float]]:
    """(output path, azimuth) of each frame: one frame, or n around the volume
    named OUT_000.png ... (shared by local and `--server` rendering)."""
    out = Path(path)
    if n <= 1:
        return [(out, azimuth)]
    return [(out.with_name(f"{out.stem}_{i:03d}{out.suffix}"), azimuth + 360.0 * i / n) for i in range(n)]


def cmd_render(args) -> int:
    from .transfer import default_for, load_tf

    fmt = Path(args.output).suffix.lstrip(".").lower() or "png"
    if fmt not in ("png", "jpg", "jpeg", "webp"):
        raise VolumeError(f"output must end in .png, .jpg or .webp, got {args.output!r}")
    if args.server:
        from .client import render_via_server
        return render_via_server(args.server, args)
    volume = _load(args.input)
    tf = load_tf(args.tf or args.preset) if (args.tf or args.preset) else default_for(volume.modality)
    from .gpu.encode import write_image
    from .gpu.renderer import Renderer

    renderer = Renderer()
    try:
        renderer.add_volume("cli", volume)
        for out, azimuth in turntable_frames(args.output, args.turntable, args.azimuth):
            frame = renderer.render("cli", _request_from_args(args, tf, azimuth))
            out.parent.mkdir(parents=True, exist_ok=True)
            write_image(str(out), frame.rgba, quality=args.quality)
            ref = frame.refinement
            print(json.dumps({"output": str(out), "step": ref.step, "total": ref.total,
                              "converged": ref.converged,
                              "timings_ms": {k: round(v, 2) for k, v in frame.timings_ms.items()}}))
    finally:
        renderer.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:
        from .service.app import serve_main

        return serve_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        if args.command == "info":
            print(json.dumps(_load(args.input).info(), indent=2))
            return 0
        if args.command == "presets":
            from .transfer import preset_names
            print("\n".join(preset_names()))
            return 0
        return cmd_render(args)
    except (VolumeError, ValueError, OSError) as exc:
        print(f"voxlight: error: {exc}", file=sys.stderr)
        return 2
    except RuntimeError as exc:  # GPUUnavailable, ShaderError, EncodeError
        print(f"voxlight: error: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
