"""Ablation of issue 18's fixes on the analytic phantoms (bench/artifacts.py's measures):
each configuration turns the fixes on one at a time, from the renderer as it was (point
classification of the extinction, no surface offset, one pass a converged frame) to the
default, and reports the sphere's grain and rings on its lit face and the wall's
self-shadowing, for every illuminated mode.

    .venv/bin/python bench/artifact_ablation.py [--size 256] [--preset CT-AAA]

The fixes that are code, not settings (scattering's exposure scale, the exposure matched to
diffuse, the levels of detail that keep outer blocks fine) are in every configuration.
Prints JSON and writes bench/results/artifact_ablation_cpu.json.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import artifacts  # noqa: E402
from common import emit, machine  # noqa: E402

from voxlight.cache_keys import IlluminationConfig  # noqa: E402

CONFIGS = {
    "before": dict(classify_filter_voxels=0.0, surface_offset_voxels=0.0, averaged_frames=1),
    "anti_aliased_classification": dict(surface_offset_voxels=0.0, averaged_frames=1),
    "surface_offset_only": dict(classify_filter_voxels=0.0, averaged_frames=1),
    "both": dict(averaged_frames=1),
    "default": {},  # both and the averaged refinement frames
}
MODES = ("diffuse", "lao", "lao_diffuse", "global", "scattering")
# global and scattering light a lit opaque face with about the TF's full colour: measured at
# this exposure so that saturation does not hide their grain
MEASURE_EXPOSURE = 0.45


def renderer_for(config: dict):
    from voxlight.gpu.renderer import Renderer

    ill = {k: v for k, v in config.items() if k in ("classify_filter_voxels", "surface_offset_voxels")}
    rest = {k: v for k, v in config.items() if k not in ill}
    return Renderer(memory_budget_bytes=4 << 30, illumination=IlluminationConfig(**ill), **rest)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--preset", default="CT-AAA")
    args = ap.parse_args(argv)
    out = {"machine": machine(), "size": args.size, "preset": args.preset, "exposure": MEASURE_EXPOSURE,
           "configs": {}}
    for name, config in CONFIGS.items():
        renderer = renderer_for(config)
        try:
            out["configs"][name] = {
                "settings": config,
                "sphere": artifacts.sphere_figures(renderer, MODES, args.size, args.preset,
                                                   exposure={"global": MEASURE_EXPOSURE,
                                                             "scattering": MEASURE_EXPOSURE}),
                "wall": artifacts.wall_figures(renderer, MODES, args.size, args.preset),
            }
        finally:
            renderer.close()
    emit(out, "artifact_ablation_cpu")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
