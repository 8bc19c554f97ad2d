"""The shadow passes of a light change on the full-resolution grid (CT head): the sweep
(passes.shadow_sweep, shaders/shadow_sweep.comp) or, with --surface, the resampling at the
surface points of a sweep done once (passes.shadow_surface, shaders/shadow_surface.comp, its
moves recorded before the timing, as after a TF's first light), with two versions of the shader
in one process, alternated ABBA, and whether their results are the same bit for bit (issue 19: paired figures are the only ones that
compare on the shared cores).  The baseline may lack uniforms the working tree's shader takes:
their declarations are added to it (unused, so the compiler drops them).

    git show HEAD:shaders/shadow_sweep.comp > /tmp/shadow_sweep_before.comp
    .venv/bin/python bench/shadow_sweep_paired.py /tmp/shadow_sweep_before.comp [--rounds 8] [--tf CT-Bone]
    git show HEAD:shaders/shadow_surface.comp > /tmp/shadow_surface_before.comp
    .venv/bin/python bench/shadow_sweep_paired.py /tmp/shadow_surface_before.comp --surface

Prints one JSON line a TF: the median ms of each version, the median (min, max) of the
before/after ratio of the pairs, `identical` (every pair's shadow volumes equal) and
the largest difference of a cell's transmittance.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

from common import ct_head  # noqa: E402

from voxlight.camera import direction_from_angles  # noqa: E402
from voxlight.gpu import shaderlib  # noqa: E402
from voxlight.gpu.illumination import passes  # noqa: E402
from voxlight.gpu.illumination.layout import dense_layout  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

def with_uniforms_of(before: str, after: str) -> str:
    """`before` with the declarations of the uniforms only `after` has, after its #include."""
    declared = lambda src: {m.group(1): m.group(0) for m in re.finditer(r"^uniform\s+\w+\s+(\w+)\s*;.*$", src, re.M)}
    extra = [line for name, line in declared(after).items() if name not in declared(before)]
    head, sep, rest = before.partition('#include "illum_pass.glsl"\n')
    return head + sep + "".join(line + "\n" for line in extra) + rest if sep else before


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path, help="the shader to compare the working tree's with")
    p.add_argument("--surface", action="store_true", help="time shadow_surface.comp (default: shadow_sweep.comp)")
    p.add_argument("--rounds", type=int, default=8, help="pairs a TF")
    p.add_argument("--tf", action="append", default=None, help="TF preset (repeatable; default CT-Bone, CT-AAA)")
    args = p.parse_args(argv)
    NAME = "shadow_surface.comp" if args.surface else "shadow_sweep.comp"
    after = (shaderlib.shader_dir() / NAME).read_text()
    sources = {"before": with_uniforms_of(args.before.read_text(), after), "after": after}
    if sources["before"] == sources["after"]:
        p.error("the two shaders are the same")
    which = ["after"]
    read = shaderlib._read
    shaderlib._read = lambda name: sources[which[0]] if name == NAME else read(name)
    r = Renderer(memory_budget_bytes=4 << 30)
    r.add_volume("head", ct_head())
    vgpu, ctx, progs = r.gpu("head"), r.ctx, r.illumination.programs
    programs = {"before": {}, "after": {}}
    grid = dense_layout(ctx, vgpu.shape)
    tex = {v: grid.texture(ctx, 1, "f2") for v in programs}
    swept = grid.texture(ctx, 1, "f2")  # --surface: the shadow both resample
    step = float(min(vgpu.spacing))
    for name in args.tf or ["CT-Bone", "CT-AAA"]:
        tf = preset(name)
        times, identical, worst = {"before": [], "after": []}, True, 0.0
        for k in range(args.rounds + 1):  # the first round compiles and builds the tables: not timed
            light = np.asarray(direction_from_angles(-50.0 + 7.0 * k, 35.0), np.float64)
            if args.surface:
                which[0] = "after"
                progs._programs = programs["after"]
                passes.shadow_sweep(progs, vgpu, tf, grid, swept, light, step)
                if k == 0:  # the moves recorded (the first light of a TF), untimed
                    passes.shadow_surface(progs, vgpu, tf, grid, swept, 3.0 * step, out=tex["after"])
            for version in (("before", "after") if k % 2 == 0 else ("after", "before")):
                which[0] = version
                progs._programs = programs[version]
                ctx.finish()
                t = time.perf_counter()
                if args.surface:
                    passes.shadow_surface(progs, vgpu, tf, grid, swept, 3.0 * step, out=tex[version])
                else:
                    passes.shadow_sweep(progs, vgpu, tf, grid, tex[version], light, step)
                ctx.finish()
                if k:
                    times[version].append((time.perf_counter() - t) * 1e3)
            a, b = (np.frombuffer(tex[v].read(), np.float16).astype(np.float32) for v in ("before", "after"))
            identical &= bool(np.array_equal(a, b))
            worst = max(worst, float(np.abs(a - b).max()))
            differing = int((a != b).sum())
        ratios = sorted(b / a for a, b in zip(times["after"], times["before"]))
        print(json.dumps({"tf": name, "before_ms": round(statistics.median(times["before"]), 1),
                          "after_ms": round(statistics.median(times["after"]), 1),
                          "before_over_after": {"median": round(statistics.median(ratios), 3),
                                                "min": round(ratios[0], 3), "max": round(ratios[-1], 3)},
                          "identical": identical, "max_abs_difference": worst, "cells_differing_last": differing, "cells": int(a.size)}), flush=True)
    r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
