"""The gradient pass, tiled (BENCHMARKS.md 'Gradient pass, tiled (issue 20)'): the tree's
gradient.comp against a baseline source, paired in one process on one context, each pass over
the whole volume (every block) timed alone between ctx.finish() calls, in the order A B B A ...,
medians over --rounds; then both textures read back and compared byte for byte (exit 1 if any
half differs).  --baseline-run y,z: the voxels an invocation of the baseline computes (1,1: the
26-fetch shader, a voxel each; 1,8: the z runs of 46cd89b).

    git show 46cd89b~1:shaders/gradient.comp > /tmp/gradient_26fetch.comp
    .venv/bin/python bench/gradient_tiled.py --baseline-shader /tmp/gradient_26fetch.comp \\
        --volume /work/shared/data/ct_head_cthead/cthead.nii.gz --rounds 8
    .venv/bin/python bench/gradient_tiled.py --baseline-shader /tmp/gradient_26fetch.comp --synthetic 512,512,400
    git show 46cd89b:shaders/gradient.comp > /tmp/gradient_zruns.comp
    .venv/bin/python bench/gradient_tiled.py --baseline-shader /tmp/gradient_zruns.comp --baseline-run 1,8 \\
        --volume /work/shared/data/ct_head_cthead/cthead.nii.gz
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def synthetic(shape_xyz: tuple[int, int, int]):
    """A noisy ball (int16 CT, 0.7 x 0.7 x 1 mm): the pass's time does not depend on the values,
    the byte comparison wants varied ones."""
    from voxlight.volume import Volume

    nx, ny, nz = shape_xyz
    z, y, x = np.ogrid[:nz, :ny, :nx]
    r2 = ((x - nx / 2) * 0.7) ** 2 + ((y - ny / 2) * 0.7) ** 2 + (z - nz / 2) ** 2
    data = np.where(r2 < (0.4 * nx * 0.7) ** 2, 700, -1000).astype(np.int16)
    data += np.random.default_rng(5).normal(0, 40, data.shape).astype(np.int16)
    return Volume(data, (0.7, 0.7, 1.0), "CT", name="synthetic")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--baseline-shader", type=Path, required=True, metavar="FILE")
    p.add_argument("--volume", type=Path, default=None, help="a volume file (default: --synthetic)")
    p.add_argument("--synthetic", default="512,512,400", help="x,y,z of the synthetic volume")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--baseline-run", default="1,1", help="y,z voxels an invocation computes in the baseline (1,1: before the runs)")
    p.add_argument("--run-z", type=int, default=None, help="the tree's voxels an invocation along z (default: the pass's)")
    p.add_argument("--out", type=Path, default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)

    from voxlight.gpu import shaderlib
    from voxlight.gpu.context import create_context
    from voxlight.gpu.raycast import GradientPass
    from voxlight.gpu.volume_gpu import VolumeGPU
    from voxlight.io import load_volume

    vol = load_volume(str(args.volume)) if args.volume else synthetic(tuple(int(v) for v in args.synthetic.split(",")))
    ctx = create_context()
    vgpu = VolumeGPU(ctx, vol)
    baseline = args.baseline_shader.read_text()
    read = shaderlib._read
    passes = {}
    for name in ("baseline", "tree"):
        by, bz = (int(v) for v in args.baseline_run.split(","))
        gp = (GradientPass(shaderlib.ProgramCache(ctx), run_z=bz, run_y=by) if name == "baseline"
              else GradientPass(shaderlib.ProgramCache(ctx), run_z=args.run_z))
        tex = gp.create(vgpu)
        shaderlib._read = (lambda f: baseline if f == "gradient.comp" else read(f)) if name == "baseline" else read
        try:
            gp.cover(tex, vgpu, np.ones_like(tex.extra))  # compiles the program (kept by its cache)
        finally:
            shaderlib._read = read
        passes[name] = (gp, tex)
    times = {name: [] for name in passes}
    for k in range(args.rounds):
        for name in (("baseline", "tree") if k % 2 == 0 else ("tree", "baseline")):
            gp, tex = passes[name]
            tex.extra[:] = False
            ctx.finish()
            t0 = time.perf_counter()
            gp.cover(tex, vgpu, np.ones_like(tex.extra))
            ctx.finish()
            times[name].append(time.perf_counter() - t0)
    a, b = (np.frombuffer(passes[n][1].read(), np.uint16) for n in ("baseline", "tree"))
    differ = int(np.count_nonzero(a != b))
    med = {n: float(np.median(t)) for n, t in times.items()}
    out = {"volume": str(args.volume) if args.volume else f"synthetic {args.synthetic}",
           "shape_zyx": list(vol.data.shape), "rounds": args.rounds, "baseline_shader": str(args.baseline_shader),
           "baseline_ms": round(1000 * med["baseline"], 1), "tree_ms": round(1000 * med["tree"], 1),
           "speedup": round(med["baseline"] / med["tree"], 2),
           "all_ms": {n: [round(1000 * t, 1) for t in ts] for n, ts in times.items()},
           "texture_halfs_differing": differ, "texture_halfs": int(a.size)}
    print(json.dumps(out, indent=1))
    if args.out:
        args.out.write_text(json.dumps(out, indent=1) + "\n")
    return 0 if differ == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
