"""Command line: `voxlight info`, `voxlight render`, `voxlight presets`, `voxlight serve`.

`render`'s frame flags are generated from the request model's field list
(voxlight/params.py), like the service's query parameters, so both take the
same parameters with the same defaults and bounds.

Errors go to stderr with an exit code that says what went wrong:
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from . import params as frame_params
from .transfer import TransferFunctionError
from .volume import VolumeError

EXIT_OK = 0
EXIT_INTERNAL = 1  # a bug: the message names the exception
EXIT_USAGE = 2  # bad arguments, or an input that cannot be read (argparse uses 2 too)
EXIT_NO_GPU = 3  # no usable OpenGL context
EXIT_SERVICE = 4  # --server: the service could not be reached or refused the request
__doc__ += "".join(f"\n    {code}  {what}" for code, what in (
    (EXIT_OK, "done"), (EXIT_INTERNAL, "internal error"), (EXIT_USAGE, "bad arguments or input"),
    (EXIT_NO_GPU, "no GPU context"), (EXIT_SERVICE, "the service (--server) failed or refused")))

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
    return w, h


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
    r.add_argument("--turntable", type=int, default=0, metavar="N",
                   help="N frames around the volume: one looping animation of converged frames for an output "
                        "ending in .gif, .webp or .mp4 (as the service's /turntable), else OUT_000.png ...")
    r.add_argument("--fps", type=int, default=12, help="frames a second of a --turntable animation (default 12)")
    r.add_argument("--server", help="render through a running voxlight service at this URL")
    r.add_argument("--label-map", metavar="FILE",
                   help="a label map on INPUT's grid (any volume format: 0 background, 1, 2, ... the labels) drawn "
                        "as lit coloured surfaces; --labels and --show-volume say how (with --server it is "
                        "attached to the volume as a segmentation, and removed after use unless --keep)")
    r.add_argument("--keep", action="store_true",
                   help="with --server: keep the copy of INPUT uploaded to the service (deleted after use otherwise)")
    shorthand = r.add_argument_group("shorthands")
    shorthand.add_argument("--size", type=_size, default=argparse.SUPPRESS, metavar="WxH", help="--width W --height H")
    shorthand.add_argument("--pan", type=float, nargs=2, default=argparse.SUPPRESS, metavar=("X", "Y"),
                           help="--pan-x X --pan-y Y")
    frame_params.add_cli_arguments(r.add_argument_group("frame parameters (as the service's render query)"))

    # The service's own parser reads these (voxlight.service.app.build_parser), so
    # that `info` and `render` do not import the web stack.
    sub.add_parser("serve", add_help=False,
                   help="start the HTTP service (settings also from VOXLIGHT_* variables; serve --help)")

    sub.add_parser("presets", help="list transfer-function presets")
    return p


CLI_KEY = "cli"  # the renderer's key of the volume (and of the label map) `render` draws


FrameParams = frame_params.frame_model("FrameParams", doc="The frame parameters of `voxlight render`.")


def frame_values(args: argparse.Namespace) -> dict:
    """The frame parameters given on the command line (shorthands expanded), validated
    by the same model as the service's; raises pydantic.ValidationError."""
    values = frame_params.cli_values(args)
    if hasattr(args, "size"):
        values.setdefault("width", args.size[0])
        values.setdefault("height", args.size[1])
    if hasattr(args, "pan"):
        values.setdefault("pan_x", args.pan[0])
        values.setdefault("pan_y", args.pan[1])
    from .encode import format_of

    if animation_format(args):  # the frames cast as PNGs and encoded together, converged as the service's
        values["format"] = "png"
        values.setdefault("converge", True)
    else:
        values["format"] = format_of(args.output)
    FrameParams.model_validate(values)
    return values


def animation_format(args: argparse.Namespace) -> str | None:
    """gif | webp | mp4 when `render` writes one animation (--turntable N into a .gif, .webp or .mp4),
    else None; raises EncodeError for a .gif or .mp4 without a turntable, or --fps under 1 (before
    any frame is cast)."""
    from .encode import ANIMATION_TYPES, EncodeError

    suffix = Path(args.output).suffix.lstrip(".").lower()
    if suffix not in ANIMATION_TYPES:
        return None
    if args.turntable > 1:
        if args.fps < 1:
            raise EncodeError(f"--fps must be at least 1 frame a second, got {args.fps}")
        return suffix
    if suffix == "webp":
        return None  # one frame: a still WebP
    raise EncodeError(f"a .{suffix} output is an animation: give --turntable N (N >= 2 frames)")


def cmd_render(args) -> int:
    from .camera import DEFAULT_VIEW
    from .client import turntable_frames, write_animation
    from .transfer import choose, load_tf

    values = frame_values(args)
    if args.server:
        from .client import render_via_server

        if args.tf:
            values["tf"] = load_tf(args.tf).to_json()
        elif args.preset:
            values["preset"] = args.preset
        return render_via_server(args.server, args.input, args.output, values, turntable=args.turntable,
                                 keep=args.keep, label_map=args.label_map, animation=animation_format(args),
                                 fps=args.fps)
    volume = _load(args.input)
    labels = None
    if args.label_map:
        from .segmentation import label_volume

        labels = label_volume(_load(args.label_map), volume)
        values["segmentation"] = CLI_KEY
    elif values.get("segmentation"):
        raise VolumeError("--segmentation names a segmentation the service holds: use it with --server, or "
                          "give the label map file with --label-map")
    tf = choose(load_tf(args.tf) if args.tf else None, args.preset, volume.modality)
    from .encode import encode_animation, write_image
    from .gpu.renderer import Renderer
    from .metadata import FrameValues, frame_text
    from .service.settings import get_settings, renderer_config

    renderer = Renderer(renderer_config(get_settings()))  # VOXLIGHT_GL_BACKEND etc., as the service
    try:
        renderer.add_volume(CLI_KEY, volume)
        if labels is not None:
            from .segmentation import labels_key

            renderer.add_volume(labels_key(CLI_KEY, CLI_KEY), labels)
        azimuth = float(values.get("azimuth", DEFAULT_VIEW["azimuth"]))  # the front ends' view, not the model's 0
        animation, frames = animation_format(args), []
        for out, az in turntable_frames(args.output, args.turntable, azimuth):
            resolved = frame_params.resolve({**values, "azimuth": az}, tf)
            frame = renderer.render(CLI_KEY, resolved.request)
            if animation:  # one encoder for the CLI's and the service's turntables
                frames.append(frame.rgba)
                continue
            out.parent.mkdir(parents=True, exist_ok=True)
            # the same text chunks as the service's PNGs (the volume by its label, not its file name)
            described = FrameValues.of(resolved.request, resolved.window, resolved.encoding)
            text = frame_text(described, frame.refinement, volume_id=None, volume_name=volume.label())
            encoding = resolved.encoding
            write_image(str(out), frame.rgba, encoding.format, quality=encoding.quality, text=text)
            ref = frame.refinement
            print(json.dumps({"output": str(out), "step": ref.step, "total": ref.total,
                              "converged": ref.converged,
                              "timings_ms": {k: round(v, 2) for k, v in frame.timings_ms.items()}}))
        if animation:
            write_animation(args.output, encode_animation(frames, args.fps, animation), len(frames))
    finally:
        renderer.close()
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["serve"]:
        from .service.app import serve_main

        return serve_main(argv[1:])
    args = build_parser().parse_args(argv)
    try:
        if args.command == "info":
            print(json.dumps(_load(args.input).info(), indent=2))
            return EXIT_OK
        if args.command == "presets":
            from .transfer import preset_names
            print("\n".join(preset_names()))
            return EXIT_OK
        return cmd_render(args)
    except Exception as exc:  # noqa: BLE001 - every failure becomes one line and its exit code
        code, text = _classify(exc)
        print(f"voxlight: error: {text}", file=sys.stderr)
        return code


def _classify(exc: Exception) -> tuple[int, str]:
    from pydantic import ValidationError

    if isinstance(exc, ValidationError):  # a frame flag, or a VOXLIGHT_* setting of the renderer
        name = (lambda loc: f"VOXLIGHT_{loc.upper()}") if exc.title == "Settings" else \
            (lambda loc: "--" + loc.replace("_", "-"))
        return EXIT_USAGE, "; ".join(f"{name('.'.join(map(str, e['loc'])))}: {e['msg']}" for e in exc.errors())
    from .client import ServerError
    from .encode import EncodeError

    from .segmentation import SegmentationError

    if isinstance(exc, (VolumeError, TransferFunctionError, OSError, EncodeError, SegmentationError)):
        return EXIT_USAGE, str(exc)
    if isinstance(exc, ServerError):
        return EXIT_SERVICE, str(exc)
    from .gpu.context import GPUUnavailable

    if isinstance(exc, GPUUnavailable):
        return EXIT_NO_GPU, str(exc)
    return EXIT_INTERNAL, f"internal error ({type(exc).__name__}: {exc})"


if __name__ == "__main__":
    sys.exit(main())
