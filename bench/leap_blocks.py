"""The ray caster's leap blocks (gpu/blocks.py leap_block): the same shaders with leap tables of
different block edges, one renderer each in one process, so their frames see the same load.
CT head, bench/frame_cost.py's view and requests (512^2, 1 sample per mm, jittered, drag frames
of converged illumination), per mode:

* the debug counters of one frame per edge (bench/frame_cost.py counted_frame: samples fetched,
  their shaded share, samples leapt, occupancy lookups, loop iterations) and the largest
  difference of its picture from the first edge's;
* ray-caster times, frame i of every edge in turn (the order reversed every other frame), the
  camera a degree further each frame: medians and the paired median of first / other;
* with --tf-change: what a TF change costs in tables (VolumeGPU.tf_textures of a new TF, the
  ramp moved 3 HU a step), paired the same way.

    .venv/bin/python bench/leap_blocks.py [--edges "8;2,4,8"] [--modes diffuse,lao_diffuse,scattering]
                                          [--size 512] [--frames 9] [--tf CT-Bone] [--tf-change] [--out NAME]

An edge list is gpu/blocks.py's LEAP_BLOCKS for that renderer ("8": the 8^3 skip blocks, how the
ray caster leapt before fdab516).  --baseline-shader FILE: the first edge's renderer compiles that
raycast.comp (its includes and the Python are this tree's), for a before / after of a change to
the march as well, e.g. the tree before fdab516:

    git show 895abbf:shaders/raycast.comp > /tmp/raycast_before.comp
    .venv/bin/python bench/leap_blocks.py --edges "8;2,4,8" --baseline-shader /tmp/raycast_before.comp

Prints JSON (bench/results/NAME.json, default leap_blocks_cpu).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine  # noqa: E402
from frame_cost import Instrumented, counted_frame, request  # noqa: E402

from voxlight.gpu import blocks, shaderlib  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.transfer import TransferFunction, preset  # noqa: E402

COUNTERS = ("samples_fetched", "shaded_fraction_of_fetched", "samples_leapt", "occupancy_lookups",
            "loop_iterations", "simd_efficiency", "debug_frame_equals_production")


def alternating(names, i):
    return names if i % 2 else names[::-1]


def paired_medians(times: dict) -> dict:
    first, *others = times
    out = {"median_ms": {k: round(statistics.median(v), 1) for k, v in times.items()}}
    for k in others:
        ratios = sorted(a / b for a, b in zip(times[first], times[k]))
        out[f"paired_{first}_over_{k}"] = {"median": round(statistics.median(ratios), 3),
                                           "min": round(ratios[0], 3), "max": round(ratios[-1], 3)}
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--edges", default="8;2,4,8", help="';'-separated LEAP_BLOCKS lists, the first the baseline")
    p.add_argument("--modes", default="diffuse,lao_diffuse,scattering")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--frames", type=int, default=9)
    p.add_argument("--tf", default="CT-Bone")
    p.add_argument("--tf-change", action="store_true", help="also time a TF change's tables")
    p.add_argument("--baseline-shader", type=Path, default=None, metavar="FILE",
                   help="the raycast.comp the first edge's renderer compiles")
    p.add_argument("--out", default="leap_blocks_cpu")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    load = {"start": round(os.getloadavg()[0], 2)}
    volume, tf = ct_head(), preset(args.tf)
    edges = args.edges.split(";")
    source = [None]  # the raycast.comp text of the renderer about to render (None: this tree's)
    read = shaderlib._read
    shaderlib._read = lambda name: source[0] if name == "raycast.comp" and source[0] is not None else read(name)
    baseline = args.baseline_shader.read_text() if args.baseline_shader else None

    def use(e):
        source[0] = baseline if e == edges[0] else None
        return insts[e]
    insts, ctx, result = {}, None, {"benchmark": "leap_blocks", "tf": args.tf,
                                    "baseline_shader": str(args.baseline_shader) if args.baseline_shader else None, "image": f"{args.size}x{args.size}"}
    default = blocks.LEAP_BLOCKS
    try:
        for e in edges:
            blocks.LEAP_BLOCKS = tuple(int(x) for x in e.split(","))
            r = Renderer(memory_budget_bytes=2 << 30, ctx=ctx)
            ctx = r.ctx
            r.add_volume("head", volume)
            result.setdefault("leap_block", {})[e] = r.gpu("head").leap_blocks.block
            insts[e] = Instrumented(r)
    finally:
        blocks.LEAP_BLOCKS = default
    result["machine"] = machine(ctx)
    for mode in args.modes.split(","):
        out = result.setdefault("modes", {}).setdefault(mode, {})
        frames = {}
        for e in edges:
            inst = use(e)
            inst.r.render("head", dataclasses.replace(request(tf, mode, 64), converge=True))
            out.setdefault("counters", {})[e] = {k: v for k, v in
                                                 counted_frame(inst, "head", request(tf, mode, args.size)).items()
                                                 if k in COUNTERS}
            frames[e] = inst.r.render("head", dataclasses.replace(request(tf, mode, args.size),
                                                                  interactive=True)).rgba.astype(int)
        out["max_difference_from_first"] = {e: int(np.abs(f - frames[edges[0]]).max()) for e, f in frames.items()}
        times = {e: [] for e in edges}
        for i in range(1, args.frames + 1):
            for e in alternating(edges, i):
                inst = use(e)
                inst.raycast_ms.clear()
                inst.r.render("head", dataclasses.replace(request(tf, mode, args.size, i), interactive=True))
                times[e].append(sum(inst.raycast_ms))
        out["raycast"] = paired_medians(times)
        print(mode, out["raycast"], file=sys.stderr, flush=True)
    if args.tf_change:
        ms = {e: [] for e in edges}
        for i in range(12):
            points = tf.points.copy()
            points[1:-1, 0] += 3.0 * (i + 1)
            moved = TransferFunction(points.tolist())
            for e in alternating(edges, i):
                t = time.perf_counter()
                insts[e].r.gpu("head").tf_textures(moved)
                ms[e].append((time.perf_counter() - t) * 1e3)
        result["tf_change_tables"] = paired_medians(ms)
    for inst in insts.values():
        inst.r.close()
    load["end"] = round(os.getloadavg()[0], 2)
    result["load_average_1min"] = load
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    emit(result, args.out)


if __name__ == "__main__":
    main()
