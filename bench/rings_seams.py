"""Rings and seams on the smooth opaque sphere of bench/opaque_strip.py's top row (radius 60 mm,
1 mm voxels, CT-AAA, lit from azimuth 30 / elevation 30, seen from the front at zoom 1.6),
converged with the service's defaults and this renderer's illumination budget (on llvmpipe most
blocks at level 2), measured against the smooth function of the normal (bench/sphere_shading.py):

- rings: RMS of the residual's mean by the normal's angle to the nearest grid axis;
- seam: the largest step of the residual across a face between two layers of blocks
  (z = 16 k - 80 mm) and, for comparison, across the planes halfway between them.

Rendered by whichever voxlight the interpreter imports (an older tree: its package on
PYTHONPATH, as bench/opaque_strip.py says), so the same command gives the figures before a change:

    .venv/bin/python bench/rings_seams.py --out bench/results/rings_seams_after.json --frames /tmp/after.npz
    PYTHONPATH=/tmp/pkg .venv/bin/python bench/rings_seams.py --out /tmp/before.json --frames /tmp/before.npz
    .venv/bin/python bench/rings_seams.py --compare /tmp/before.npz /tmp/after.npz docs/opaque_rings_round2.png
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import artifacts  # noqa: E402
from sphere_shading import Shading  # noqa: E402

MODES = ("diffuse", "lao", "lao_diffuse", "global", "scattering")
SIZE, ZOOM, RADIUS_MM = 256, 1.6, 60.0
BLOCK_MM = 16.0  # gpu.blocks.BLOCK voxels of 1 mm
BLOCK_FACES = [BLOCK_MM * k - 80.0 for k in range(3, 8)]  # -32 .. 32 mm: the lit face's
BETWEEN = [z + BLOCK_MM / 2 for z in BLOCK_FACES[:-1]]


def measure(size: int = SIZE) -> tuple[dict, dict]:
    from voxlight import phantoms
    from voxlight.gpu.renderer import Renderer
    from voxlight.transfer import preset

    vol = phantoms.sphere(radius_mm=RADIUS_MM)
    r = Renderer()
    r.add_volume("sphere", vol)
    figures, frames = {"illumination_voxels": r.illumination_voxels, "size": size}, {}
    for mode in MODES:
        req = artifacts.request(vol, mode, size, "CT-AAA", zoom=ZOOM)
        rgba = r.render("sphere", dataclasses.replace(req, converge=True)).rgba
        s = Shading(rgba, vol, req, RADIUS_MM, preset("CT-AAA").specular_power)
        faces, between = np.abs(s.steps(BLOCK_FACES)), np.abs(s.steps(BETWEEN))
        figures[mode] = {"rings": round(s.rings(), 3), "seam": round(float(faces.max()), 3),
                         "seam_at_mm": BLOCK_FACES[int(faces.argmax())], "between": round(float(between.max()), 3)}
        frames[f"{mode}_rgba"] = rgba
        frames[f"{mode}_residual"] = s.residual
        print(mode, figures[mode], flush=True)
    r.close()
    return figures, frames


def compare(before: Path, after: Path, out: Path) -> None:
    """Before | after for lao_diffuse and scattering: the sphere at 1:1 (contrast stretched over
    its lit face) and its residual (x10), each zoomed 2x."""
    from voxlight.encode import write_image
    from voxlight.phantoms import luminance

    b, a = np.load(before), np.load(after)
    rows = []
    for mode in ("lao_diffuse", "scattering"):
        tiles = []
        for f in (b, a):
            lum = luminance(f[f"{mode}_rgba"])
            lit = f[f"{mode}_residual"] != 0
            lo, hi = np.percentile(lum[lit], [1, 99])
            stretched = np.clip((lum - lo) / max(hi - lo, 1e-6) * 255, 0, 255)
            residual = np.clip(128 + 10 * f[f"{mode}_residual"], 0, 255)
            tiles += [stretched, residual]
        row = np.concatenate(tiles, axis=1)
        rows.append(np.kron(row, np.ones((2, 2))))
    grid = np.concatenate(rows, axis=0).astype(np.uint8)
    write_image(str(out), np.dstack([grid] * 3))
    print(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, help="the figures as JSON")
    p.add_argument("--frames", type=Path, help="the frames and residuals (.npz) for --compare")
    p.add_argument("--size", type=int, default=SIZE)
    p.add_argument("--compare", nargs=3, type=Path, metavar=("BEFORE", "AFTER", "PNG"))
    args = p.parse_args(argv)
    if args.compare:
        compare(*args.compare)
        return 0
    figures, frames = measure(args.size)
    if args.out:
        args.out.write_text(json.dumps(figures, indent=1) + "\n")
    if args.frames:
        np.savez_compressed(args.frames, **frames)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
