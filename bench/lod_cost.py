"""What the illumination's levels of detail cost in picture: the converged frame at the default
budget of this context (`Renderer.illumination_voxels`: half resolution on a software
rasteriser) against the same frame with every illumination block at full resolution, FLIP over
the covered pixels, for opaque and soft presets (issue 18).

    .venv/bin/python bench/lod_cost.py [--size 256]

Prints JSON and writes bench/results/lod_cost_cpu.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import artifacts  # noqa: E402
from common import SHARED_DATA, emit, machine  # noqa: E402
from quality import coverage_mask, metrics  # noqa: E402

VIEWS = {  # volume, preset, camera azimuth, elevation (bench/quality.py's views); light grazing from above
    "ct_head_ct_aaa": ("ct_head_cthead/cthead.nii.gz", "CT-AAA", 64.0, 0.0),
    "ct_head_ct_bone": ("ct_head_cthead/cthead.nii.gz", "CT-Bone", 64.0, 0.0),
    "mr_head_mr_default": ("mr_head_seg3d/MR.nii.gz", "MR-Default", 30.0, 10.0),
}
MODES = ("lao_diffuse", "scattering")
FULL = 1 << 31


def frame(volume, preset, azimuth, elevation, mode, size, illumination_voxels=None):
    from voxlight.gpu.renderer import Renderer

    r = Renderer(memory_budget_bytes=4 << 30, **({"illumination_voxels": illumination_voxels}
                                                 if illumination_voxels else {}))
    try:
        r.add_volume("v", volume)
        req = artifacts.request(volume, mode, size, preset, light=(azimuth + 41.0, 60.0), azimuth=azimuth,
                                elevation=elevation, fit="visible")
        return r.render("v", dataclasses.replace(req, converge=True)).rgba, r.illumination_voxels
    finally:
        r.close()


def main(argv=None) -> int:
    from voxlight.io import load_volume

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    args = ap.parse_args(argv)
    out = {"machine": machine(), "size": args.size, "views": {}}
    for name, (path, preset, az, el) in VIEWS.items():
        volume = load_volume(SHARED_DATA / path)
        row = {}
        for mode in MODES:
            full, _ = frame(volume, preset, az, el, mode, args.size, FULL)
            default, budget = frame(volume, preset, az, el, mode, args.size)
            row[mode] = {"flip": metrics(full, default, coverage_mask(full, default))["flip"],
                         "default_illumination_voxels": budget}
        out["views"][name] = row
    emit(out, "lod_cost_cpu")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
