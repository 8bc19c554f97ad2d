"""Ray-caster variants side by side, paired in one renderer: work-group shapes and compile-time
defines (e.g. the early termination's opacity, OPAQUE_ALPHA), each against the first given, for
camera drag frames (one pass each, illumination converged and cached) of the CT head at
bench/frame_cost.py's view.

    .venv/bin/python bench/raycast_variants.py [--size 512] [--frames 5] [--modes diffuse,scattering]
        [--preset CT-Bone] VARIANT [VARIANT ...]

A VARIANT is LXxLY[:NAME=VALUE,...], e.g. `8x8 16x4 8x8:OPAQUE_ALPHA=0.98`.  Frame i of every
variant in turn (the order reversed every other frame, the camera turned a degree each), so
all see the same load on shared cores; per variant: the median ray-caster time, the median of
the paired ratios first / variant (> 1: faster), and its first frame's FLIP, largest and mean
difference (grey levels) against the first variant's.  Prints JSON (bench/results/NAME.json
with --out).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine  # noqa: E402
from frame_cost import request  # noqa: E402

from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.transfer import preset  # noqa: E402


def parse_variant(text: str) -> tuple[tuple[int, int], dict]:
    shape, _, rest = text.partition(":")
    lx, ly = (int(v) for v in shape.lower().split("x"))
    defines = dict(item.split("=", 1) for item in rest.split(",") if item)
    return (lx, ly), defines


def flip(reference: np.ndarray, test: np.ndarray) -> float | None:
    """FLIP over the covered pixels; None where the metric's packages are missing (the GPU
    machine's environment, bench/gpu_quick.sh, has neither flip_evaluator nor scikit-image)."""
    try:
        from frame_quality import covered_on_black
        from quality import metrics

        return round(metrics(reference, test, covered_on_black(reference, test))["flip"], 4)
    except ImportError:
        return None


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("variants", nargs="+", metavar="VARIANT")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--frames", type=int, default=5)
    p.add_argument("--modes", default="diffuse,scattering")
    p.add_argument("--preset", default="CT-Bone")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    variants = {v: parse_variant(v) for v in args.variants}
    tf = preset(args.preset)
    renderer = Renderer(memory_budget_bytes=4 << 30)
    renderer.add_volume("head", ct_head())
    compute, extra = renderer.programs.compute, {}

    def with_variant(name, defines=None):
        return compute(name, {**(defines or {}), **extra} if name == "raycast.comp" else defines)

    renderer.programs.compute = with_variant

    def use(name):
        renderer.raycaster.local_size, defines = variants[name]
        extra.clear()
        extra.update(defines)

    def frame(mode, i):
        return renderer.render("head", dataclasses.replace(request(tf, mode, args.size, i), interactive=True))

    result = {"benchmark": "raycast_variants", "machine": machine(renderer.ctx), "image": f"{args.size}x{args.size}",
              "preset": args.preset, "load_average_1min": {"start": round(os.getloadavg()[0], 2)}, "modes": {}}
    names = list(variants)
    for mode in args.modes.split(","):
        renderer.render("head", dataclasses.replace(request(tf, mode, 64), converge=True))
        first = {}
        for name in names:
            use(name)
            first[name] = frame(mode, 0).rgba
        ms = {name: [] for name in names}
        for i in range(1, args.frames + 1):
            for name in (names if i % 2 else names[::-1]):
                use(name)
                ms[name].append(frame(mode, i).timings_ms["raycast"])
        base = names[0]
        rows = {}
        for name in names:
            diff = np.abs(first[name].astype(int) - first[base])
            flip_first = 0.0 if name == base else flip(first[base], first[name])
            rows[name] = {"raycast_ms": round(statistics.median(ms[name]), 1),
                          "paired_speedup": round(statistics.median(b / a for a, b in zip(ms[name], ms[base])), 3),
                          "flip_vs_first": flip_first, "max_diff": int(diff.max()),
                          "mean_diff": round(float(diff[..., :3].mean()), 3)}
        result["modes"][mode] = rows
        print(mode, rows, file=sys.stderr, flush=True)
    result["load_average_1min"]["end"] = round(os.getloadavg()[0], 2)
    renderer.close()
    emit(result, args.out)


if __name__ == "__main__":
    main()
