"""Thick slices (issue 18, item 4): what `slice_filter` (a cubic filter along the coarse axes:
`cubic` Catmull-Rom, `bspline` the cubic B-spline, instead of `linear`) costs and buys on the CT
head (1 x 1 x 2 mm voxels).

- Cost: camera frames of 512^2 from converged illumination (`diffuse`, and `scattering`, whose
  converged light is pre-lit: value and light from one RG16 texture, both read through the
  filter), each filter paired with linear: every round renders one new camera angle with each
  filter, in a rotating order; the ray caster's time (Frame.timings_ms) and the ratio per round.
- Quality: FLIP (bench/quality.py's metric, over the anatomy's pixels, and over the cranium: the
  top 30 % of the head's box) of the converged default frame with each filter against a
  reference of the same data that is known to be better: the volume resampled to 1 mm slices
  with an interpolating cubic spline (scipy.ndimage.zoom, order 3) and rendered by quality.py's
  reference renderer (full-resolution illumination, shadows marched per sample, 2 samples a
  voxel, jitter averaged over seeds), so the reference's reconstruction is none of those
  compared.  Framing by the volume box (both volumes have the same extent), the quality
  benchmark's CT head camera and grazing light; references are cached like quality.py's.
- docs/thick_slices.png: the cranium (diffuse, CT-AAA, 512^2): linear | cubic over
  bspline | reference.

    .venv/bin/python bench/thick_slices.py [--rounds 7] [--size 384] [--quick] [--cost-only]

Prints JSON and writes bench/results/thick_slices_cpu.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import CT_HEAD, ROOT, emit, machine  # noqa: E402
from quality import (QUICK_REFERENCE, REFERENCE, VOLUMES, References, code_hash, coverage_mask,  # noqa: E402
                     default_request, file_hash, lights, metrics)

from voxlight.modes import MODES as MODE_TABLE  # noqa: E402
from voxlight.request import SLICE_FILTERS  # noqa: E402

VIEW = VOLUMES["ct_head"]
LIGHT = lights(VIEW.azimuth)["grazing"]
COST_MODES = ("diffuse", "scattering")
QUALITY = [("diffuse", "CT-Bone"), ("diffuse", "CT-AAA"), ("scattering", "CT-Bone")]
PICTURE = ("diffuse", "CT-AAA", 512)
# The scattering reference's direct light from a 1 mm shadow volume, not marched per sample: on
# llvmpipe the marched one took 5 minutes for a 96^2 frame of the 1 mm volume.  What is compared
# here is the reconstruction along the slices, not the light.
LIT_REFERENCE = {"exact_shadows": False}
CRANIUM = 0.3  # the top share of the head's box
ZOOM_ORDER = 3


def fine_volume(volume):
    """The volume resampled to its finest spacing along every coarser axis (interpolating cubic
    spline, voxel centres kept in place: grid_mode), clipped to the original value range."""
    from scipy.ndimage import zoom

    from voxlight.volume import Volume

    finest = min(volume.spacing)
    factors = tuple(s / finest for s in volume.spacing[::-1])  # (z, y, x) of data
    if any(abs(f - round(f)) > 1e-6 for f in factors):
        raise ValueError(f"spacing {volume.spacing} is not a whole multiple of {finest}")
    data = np.asarray(volume.data, np.float32)
    fine = zoom(data, factors, order=ZOOM_ORDER, grid_mode=True, mode="nearest")  # nearest: the clamp-to-edge of a texture
    fine = np.clip(np.rint(fine), data.min(), data.max()).astype(volume.data.dtype)
    return Volume(data=fine, spacing=(finest,) * 3, modality=volume.modality, name=f"{volume.name} fine")


def request(volume, mode: str, preset: str, size: int, **params):
    return default_request(volume, VIEW, mode, LIGHT, size, preset=preset, fit="volume", **params)


def cost(renderer, volume, size: int, rounds: int) -> dict:
    """Paired camera-frame times (ms) of each mode with each slice filter."""
    out = {}
    for mode in COST_MODES:
        base = request(volume, mode, "CT-Bone", size)
        for f in SLICE_FILTERS:  # converge the light, bake it, compile each program
            renderer.render("head", dataclasses.replace(base, converge=True, slice_filter=f))
        times = {f: [] for f in SLICE_FILTERS}
        for k in range(rounds):
            camera = dataclasses.replace(base.camera, azimuth=base.camera.azimuth + 1.0 + k)
            order = SLICE_FILTERS[k % 3:] + SLICE_FILTERS[:k % 3]
            for f in order:
                req = dataclasses.replace(base, camera=camera, slice_filter=f, converge=False, refine_steps=0)
                times[f].append(renderer.render("head", req).timings_ms["raycast"])
        row = {"rounds": rounds}
        for f in SLICE_FILTERS:
            row[f"{f}_ms"] = round(statistics.median(times[f]), 1)
            if f != "linear":
                ratios = [b / a for a, b in zip(times["linear"], times[f])]
                row[f"{f}_ratio"] = {"median": round(statistics.median(ratios), 3), "min": round(min(ratios), 3),
                                     "max": round(max(ratios), 3)}
        out[mode] = row
        print(f"cost {mode:10s} {row}", file=sys.stderr)
    return out


def cranium_box(reference: np.ndarray) -> tuple[slice, slice]:
    """The top CRANIUM share of the box the head covers in the reference frame."""
    ys, xs = np.nonzero(reference[..., 3] > 0.02)
    top = ys.min() + int(CRANIUM * (ys.max() - ys.min()))
    return slice(ys.min(), top + 1), slice(xs.min(), xs.max() + 1)


def quality(renderer, volume, size: int, lit_size: int, ref_settings, use_cache: bool) -> tuple[dict, dict]:
    fine = fine_volume(volume)
    code = code_hash()
    refs = {False: References(ref_settings, code, renderer.ctx, use_cache),
            True: References(dataclasses.replace(ref_settings, **LIT_REFERENCE), code, renderer.ctx, use_cache)}
    vhash = f"{file_hash(CT_HEAD)}-fine-zoom{ZOOM_ORDER}"
    rows, pictures = [], {}
    try:
        views = [(mode, preset, lit_size if MODE_TABLE[mode].illumination else size) for mode, preset in QUALITY]
        for mode, preset, frame_size in views + [PICTURE]:
            lit = bool(MODE_TABLE[mode].illumination)
            t = time.perf_counter()
            ref = refs[lit].get("fine", fine, vhash, request(fine, mode, preset, frame_size))
            ref_s = time.perf_counter() - t
            box = cranium_box(ref)
            row = {"mode": mode, "preset": preset, "size": frame_size,
                   "reference": dataclasses.asdict(refs[lit].settings)}
            for f in SLICE_FILTERS:
                test = renderer.render("head", dataclasses.replace(request(volume, mode, preset, frame_size),
                                                                   converge=True, slice_filter=f)).rgba
                mask = coverage_mask(ref, test)
                m = metrics(ref, test, mask)
                row[f"flip_{f}"] = round(m["flip"], 4)
                row[f"flip_cranium_{f}"] = round(float(m["flip_map"][box][mask[box]].mean()), 4)
                if (mode, preset, frame_size) == PICTURE:
                    pictures[f] = test[box]
            if (mode, preset, frame_size) == PICTURE:
                pictures["reference"] = (np.clip(ref[box], 0, 1) * 255 + 0.5).astype(np.uint8)
            row["reference_s"] = round(ref_s, 1)
            rows.append(row)
            print(f"FLIP { {k: v for k, v in row.items() if k != 'reference'} }", file=sys.stderr)
    finally:
        for r in refs.values():
            r.close()
    return {"views": rows, "references_rendered": sum(r.rendered for r in refs.values()),
            "references_cached": sum(r.cached for r in refs.values())}, pictures


def write_picture(pictures: dict, path: Path) -> None:
    """linear | cubic over bspline | reference, the cranium of each (premultiplied: over black)."""
    from voxlight.encode import write_image

    tiles = {k: v[..., :3] for k, v in pictures.items()}
    gap_v = np.full((tiles["linear"].shape[0], 4, 3), 255, np.uint8)
    rows = [np.hstack([tiles["linear"], gap_v, tiles["cubic"]]), np.hstack([tiles["bspline"], gap_v, tiles["reference"]])]
    gap_h = np.full((4, rows[0].shape[1], 3), 255, np.uint8)
    write_image(str(path), np.vstack([rows[0], gap_h, rows[1]]), "png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=7, help="paired camera frames per mode (cost)")
    ap.add_argument("--cost-size", type=int, default=512)
    ap.add_argument("--size", type=int, default=384, help="frame size of the FLIP comparison (diffuse)")
    ap.add_argument("--lit-size", type=int, default=256, help="frame size of the FLIP comparison (scattering)")
    ap.add_argument("--quick", action="store_true", help="the quick reference settings (fewer directions, seeds)")
    ap.add_argument("--no-cache", action="store_true", help="render the references again")
    ap.add_argument("--cost-only", action="store_true",
                    help="only the paired frame times (bench/results/thick_slices_cost_cpu.json)")
    ap.add_argument("--picture", type=Path, default=ROOT / "docs" / "thick_slices.png")
    args = ap.parse_args()

    from voxlight.gpu.renderer import Renderer
    from voxlight.io import load_volume

    volume = load_volume(CT_HEAD)
    renderer = Renderer(memory_budget_bytes=4 << 30)
    renderer.add_volume("head", volume)
    try:
        result = {"volume": CT_HEAD.name, "spacing_mm": [float(s) for s in volume.spacing],
                  "camera_azimuth": VIEW.azimuth, "light": list(LIGHT), "machine": machine(renderer.ctx)}
        result["cost"] = cost(renderer, volume, args.cost_size, args.rounds)
        result["cost"]["size"] = args.cost_size
        if args.cost_only:
            emit(result, "thick_slices_cost_cpu")
            return
        ref_settings = QUICK_REFERENCE if args.quick else REFERENCE
        result["quality"], pictures = quality(renderer, volume, args.size, args.lit_size, ref_settings,
                                              not args.no_cache)
        write_picture(pictures, args.picture)
        result["picture"] = str(args.picture)
    finally:
        renderer.close()
    emit(result, "thick_slices_cpu")


if __name__ == "__main__":
    main()
