"""Light changes paired before/after in one run (issue 19): two render processes, one importing
an older voxlight (its package assembled as bench/opaque_strip.py's docstring shows), one this
tree, take turns (A B B A ...) so that both see the same load on shared cores:

    .venv/bin/python bench/light_change.py --before /tmp/pkg_b [--after DIR] [--what frame|passes]

Each turn is one frame or one pass per process, the light moved a degree each time:

* `frame`: a light-change frame as bench/vtk_peer.py times it (CT head, CT-Bone, `global`,
  refined until the shadow is complete in that frame: refine_steps=64);
* `passes`: the shadow passes alone on the full grid (passes.shadow_sweep, then
  passes.shadow_surface), each timed with a finish.

Prints JSON (bench/results/NAME.json with --out): per process the median ms and the median of
each stage, and the paired median ratio before / after; the 1-minute load average at the start
and the end.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def child(size: int) -> int:
    """Answer `frame|passes <light azimuth offset>` lines on stdin with one JSON line each."""
    sys.path.insert(0, str(HERE))
    import numpy as np

    from common import ct_head

    from voxlight.camera import Camera, Light, direction_from_angles
    from voxlight.gpu.illumination import passes
    from voxlight.gpu.illumination.layout import dense_layout
    from voxlight.gpu.renderer import Renderer
    from voxlight.request import IlluminationParams, RenderRequest, Shading
    from voxlight.transfer import preset

    tf = preset("CT-Bone")
    r = Renderer(memory_budget_bytes=4 << 30)
    r.add_volume("head", ct_head())
    shading = Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular, shininess=tf.specular_power)
    vgpu, ctx, progs = r.gpu("head"), r.ctx, r.illumination.programs
    grid = tex = None

    def request(light_offset: float) -> RenderRequest:  # bench/vtk_peer.py's defaults
        return RenderRequest(tf=tf, mode="global", width=size, height=size,
                             camera=Camera(azimuth=20.0, elevation=10.0, fit="volume"),
                             light=Light(-50.0 + light_offset, 35.0), jitter=True, seed=0,
                             illumination=IlluminationParams(), shading=shading, refine_steps=64)

    print(json.dumps({"ready": str(Path(sys.modules["voxlight"].__file__).parent)}), flush=True)
    for line in sys.stdin:
        what, offset = line.split()
        offset = float(offset)
        if what == "frame":
            t = time.perf_counter()
            f = r.render("head", request(offset))
            ms = (time.perf_counter() - t) * 1e3
            if not f.refinement.illumination_converged:
                raise RuntimeError(f"shadow not complete in the frame: {f.refinement}")
            stages = dict(f.timings_ms)
            state = r.illumination_state("head", request(offset))
            stages.update({k: v for k, v in (state._shadow.build_ms or {}).items()})
        else:
            if grid is None:
                grid = dense_layout(ctx, vgpu.shape)
                tex = grid.texture(ctx, 1, "f2")
            light = np.asarray(direction_from_angles(-50.0 + offset, 35.0), np.float64)
            step = float(min(vgpu.spacing))
            ctx.finish()
            t0 = time.perf_counter()
            passes.shadow_sweep(progs, vgpu, tf, grid, tex, light, step)
            ctx.finish()
            t1 = time.perf_counter()
            out = passes.shadow_surface(progs, vgpu, tf, grid, tex, 3.0 * step)
            ctx.finish()
            t2 = time.perf_counter()
            if out is not tex:
                out.release()
            ms = (t2 - t0) * 1e3
            stages = {"sweep": (t1 - t0) * 1e3, "surface": (t2 - t1) * 1e3}
        print(json.dumps({"ms": ms, "stages": stages}), flush=True)
    r.close()
    return 0


def load() -> float:
    return os.getloadavg()[0]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", required=True, metavar="DIR", help="PYTHONPATH of the older package")
    p.add_argument("--after", default=None, metavar="DIR",
                   help="PYTHONPATH of the newer package (default: the voxlight this interpreter imports)")
    p.add_argument("--what", choices=("frame", "passes"), default="frame")
    p.add_argument("--frames", type=int, default=9, help="timed turns per process")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--out", default=None, help="result name under bench/results/")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        return child(args.size)

    def start(pythonpath: str | None):
        env = dict(os.environ)
        if pythonpath:
            env["PYTHONPATH"] = pythonpath
        proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--child", "--before", "-",
                                 "--size", str(args.size)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True, env=env, cwd="/")
        where = json.loads(proc.stdout.readline())["ready"]
        return proc, where

    procs = {"before": start(args.before), "after": start(args.after)}
    load_start = load()
    results = {name: [] for name in procs}

    def turn(name: str, offset: float):
        proc = procs[name][0]
        proc.stdin.write(f"{args.what} {offset}\n")
        proc.stdin.flush()
        return json.loads(proc.stdout.readline())

    t_start = time.perf_counter()
    for i in range(args.warmup + args.frames):
        order = ("before", "after") if i % 2 == 0 else ("after", "before")
        for name in order:
            answer = turn(name, float(i + 1))
            if i >= args.warmup:
                results[name].append(answer)
    for proc, _ in procs.values():
        proc.stdin.close()
        proc.wait(timeout=60)

    def summary(rows):
        keys = sorted({k for r in rows for k in r["stages"]})
        return {"median_ms": round(statistics.median(r["ms"] for r in rows), 1),
                "times_ms": [round(r["ms"], 1) for r in rows],
                "stages_median_ms": {k: round(statistics.median(r["stages"].get(k, 0.0) for r in rows), 1)
                                     for k in keys}}

    ratios = [b["ms"] / a["ms"] for b, a in zip(results["before"], results["after"])]
    result = {
        "benchmark": "light_change", "what": args.what, "size": args.size, "frames": args.frames,
        "packages": {name: where for name, (_, where) in procs.items()},
        "load_average_1min": {"start": round(load_start, 2), "end": round(load(), 2)},
        "before": summary(results["before"]), "after": summary(results["after"]),
        "before_over_after_paired_median": round(statistics.median(ratios), 3),
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        (HERE / "results" / f"{args.out}.json").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
