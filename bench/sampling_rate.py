"""Bare trilinear 3D-texture sampling rate of a context: the yardstick the
illumination passes' throughput is measured against (bench/illumination.py).

    python bench/sampling_rate.py [--size 128] [--samples 64]

`sampling_rate(ctx, programs, vgpu, tf=None)` runs shaders/bench_sampling.comp
over a grid of points, each marching `samples` coherent steps through the
volume texture, and returns samples per second (ctx.finish() around the
timed dispatches).  With a TF it also reports value + TF-table samples/s,
which is what one sample of an illumination pass costs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def _run(ctx, prog, dims, samples, repeat) -> float:
    n = int(np.prod(dims))
    prog.run(-(-n // 64))  # warm-up
    ctx.finish()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        prog.run(-(-n // 64))
        ctx.finish()
        best = min(best, time.perf_counter() - t)
    return n * samples / best


def sampling_rate(ctx, programs, vgpu, tf=None, grid: int = 96, samples: int = 64, repeat: int = 3) -> dict:
    """{"trilinear_samples_per_s": .., "tf_samples_per_s": .. (with tf)} for vgpu's value texture."""
    from voxlight.gpu.shaderlib import set_uniform

    dims = tuple(int(max(1, round(grid * s / max(vgpu.shape)))) for s in vgpu.shape)
    out = ctx.texture3d(dims, 1, dtype="f4")
    direction = np.array([0.36, -0.48, 0.8])  # oblique, one voxel per step
    step_tex = direction / np.asarray(vgpu.shape, np.float64)
    result = {"grid": list(dims), "samples_per_point": samples}
    variants = [("trilinear_samples_per_s", {})]
    if tf is not None:
        variants.append(("tf_samples_per_s", {"WITH_TF": 1}))
    try:
        for name, defines in variants:
            prog = programs.compute("bench_sampling.comp", defines)
            vgpu.texture.use(0)
            set_uniform(prog, "u_volume", 0)
            if tf is not None:
                vgpu.tf_textures(tf)[0].use(1)
                set_uniform(prog, "u_tf", 1)
            set_uniform(prog, "u_dims", dims)
            set_uniform(prog, "u_samples", int(samples))
            set_uniform(prog, "u_step_tex", tuple(float(v) for v in step_tex))
            out.bind_to_image(0, read=False, write=True)
            result[name] = _run(ctx, prog, dims, samples, repeat)
    finally:
        out.release()
    return result


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128, help="synthetic CT edge (voxels)")
    ap.add_argument("--samples", type=int, default=64)
    args = ap.parse_args(argv)
    from common import emit, machine, synthetic_ct

    from voxlight.gpu.context import create_context
    from voxlight.gpu.shaderlib import ProgramCache
    from voxlight.gpu.volume_gpu import VolumeGPU
    from voxlight.transfer import preset

    ctx = create_context()
    programs = ProgramCache(ctx)
    vgpu = VolumeGPU(ctx, synthetic_ct(args.size))
    res = sampling_rate(ctx, programs, vgpu, preset("CT-Bone"), samples=args.samples)
    res["machine"] = machine(ctx)
    vgpu.release()
    programs.release()
    assert ctx.error == "GL_NO_ERROR", ctx.error
    emit(res)


if __name__ == "__main__":
    main()
