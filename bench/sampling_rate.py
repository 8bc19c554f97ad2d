"""Bare trilinear 3D-texture sampling rate of a context: the yardstick the illumination
passes' and the ray caster's throughput is measured against (bench/illumination.py,
bench/frame_cost.py) -- the ceiling of a frame that fetches one texel a sample.

    python bench/sampling_rate.py [--size 128] [--samples 64]

`sampling_rate(ctx, programs, vgpu, tf=None)` runs shaders/bench_sampling.comp over a grid of
points, each marching `samples` coherent steps through the volume's R16 value texture, and
returns samples per second (ctx.finish() around the timed dispatches).  With a TF it also
reports value + TF-table samples/s, which is what one sample of an illumination pass costs.

`format_rates(ctx, programs, vgpu)` is the ceiling table: the same march through copies of
the value texture in each format a pass could read (R8, R16 unorm, R16F, R32F, RGBA8, RGBA16
unorm; an RGBA fetch sums its four components, so none is left unread) with each work-group
shape of WORK_GROUPS, and the best of them all (`best`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

# name -> (components, moderngl dtype)
FORMATS = {"r8": (1, "nu1"), "r16_unorm": (1, "nu2"), "r16f": (1, "f2"), "r32f": (1, "f4"),
           "rgba8": (4, "nu1"), "rgba16_unorm": (4, "nu2")}
WORK_GROUPS = ((64, 1, 1), (8, 8, 1), (8, 8, 4), (4, 4, 4))


def _run(ctx, prog, groups, n, samples, repeat) -> float:
    prog.run(*groups)  # warm-up
    ctx.finish()
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        prog.run(*groups)
        ctx.finish()
        best = min(best, time.perf_counter() - t)
    return n * samples / best


def _grid(vgpu, grid: int) -> tuple[int, int, int]:
    return tuple(int(max(1, round(grid * s / max(vgpu.shape)))) for s in vgpu.shape)


def _march(ctx, programs, texture, dims, samples, repeat, defines, local=(64, 1, 1), tf_table=None,
           sums: list | None = None) -> float:
    """Samples/s of bench_sampling.comp marching `texture` from every point of `dims`; with
    `sums`, each point's sum of its samples ((z, y, x) float32) is appended to it."""
    from voxlight.gpu.shaderlib import set_uniform

    out = ctx.texture3d(dims, 1, dtype="f4")
    try:
        prog = programs.compute("bench_sampling.comp", {**defines, "LX": local[0], "LY": local[1], "LZ": local[2]})
        texture.use(0)
        set_uniform(prog, "u_volume", 0)
        if tf_table is not None:
            tf_table.use(1)
            set_uniform(prog, "u_tf", 1)
        set_uniform(prog, "u_dims", dims)
        set_uniform(prog, "u_samples", int(samples))
        # oblique, one voxel a step (of the marched texture's grid)
        step_tex = np.array([0.36, -0.48, 0.8]) / np.asarray(texture.size, np.float64)
        set_uniform(prog, "u_step_tex", tuple(float(v) for v in step_tex))
        out.bind_to_image(0, read=False, write=True)
        groups = tuple(-(-d // g) for d, g in zip(dims, local))
        rate = _run(ctx, prog, groups, int(np.prod(dims)), samples, repeat)
        if sums is not None:
            sums.append(np.frombuffer(out.read(), np.float32).reshape(tuple(reversed(dims))).copy())
        return rate
    finally:
        out.release()


def sampling_rate(ctx, programs, vgpu, tf=None, grid: int = 96, samples: int = 64, repeat: int = 3) -> dict:
    """{"trilinear_samples_per_s": .., "tf_samples_per_s": .. (with tf)} for vgpu's value texture."""
    dims = _grid(vgpu, grid)
    result = {"grid": list(dims), "samples_per_point": samples}
    result["trilinear_samples_per_s"] = _march(ctx, programs, vgpu.texture, dims, samples, repeat, {})
    if tf is not None:
        result["tf_samples_per_s"] = _march(ctx, programs, vgpu.texture, dims, samples, repeat, {"WITH_TF": 1},
                                            tf_table=vgpu.tf_textures(tf)[0])
    return result


def format_texture(ctx, values_u16: np.ndarray, shape, name: str):
    """The value texture (uint16 unorm contents, (z, y, x)) copied into format `name`."""
    import moderngl

    components, dtype = FORMATS[name]
    t = values_u16.astype(np.float32) / 65535.0
    data = {"nu1": lambda: np.rint(t * 255).astype(np.uint8), "nu2": lambda: values_u16,
            "f2": lambda: t.astype(np.float16), "f4": lambda: t}[dtype]()
    if components == 4:
        data = np.repeat(data[..., None], 4, axis=-1)
    tex = ctx.texture3d(shape, components, np.ascontiguousarray(data).tobytes(), dtype=dtype)
    tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
    tex.repeat_x = tex.repeat_y = tex.repeat_z = False
    return tex


def format_rates(ctx, programs, vgpu, grid: int = 64, samples: int = 64, rounds: int = 5,
                 formats=tuple(FORMATS), work_groups=WORK_GROUPS) -> dict:
    """Bare trilinear samples/s of vgpu's values in each texture format x work-group shape:
    {"samples_per_s": {format: {"LXxLYxLZ": rate}}, "best": {format, work_group, samples_per_s}}.
    Every combination runs once a round, `rounds` rounds, and keeps its fastest: on shared
    cores the load moves between rounds, not between neighbouring combinations."""
    from voxlight.gpu.shaderlib import set_uniform

    dims = _grid(vgpu, grid)
    values = np.frombuffer(vgpu.texture.read(), np.uint16).reshape(tuple(reversed(vgpu.shape)))
    textures = {name: format_texture(ctx, values, vgpu.shape, name) for name in formats}
    out = ctx.texture3d(dims, 1, dtype="f4")
    step_tex = np.array([0.36, -0.48, 0.8]) / np.asarray(vgpu.shape, np.float64)  # oblique, a voxel a step
    runs = []  # (format, label, program, groups)
    for name in formats:
        for local in work_groups:
            prog = programs.compute("bench_sampling.comp", {"CHANNELS": FORMATS[name][0], "LX": local[0],
                                                            "LY": local[1], "LZ": local[2]})
            runs.append((name, "x".join(map(str, local)), prog, tuple(-(-d // g) for d, g in zip(dims, local))))
    best_s: dict = {}
    try:
        out.bind_to_image(0, read=False, write=True)
        for round_ in range(rounds + 1):  # round 0: warm-up
            for name, label, prog, groups in runs:
                textures[name].use(0)
                set_uniform(prog, "u_volume", 0)
                set_uniform(prog, "u_dims", dims)
                set_uniform(prog, "u_samples", int(samples))
                set_uniform(prog, "u_step_tex", tuple(float(v) for v in step_tex))
                ctx.finish()
                t = time.perf_counter()
                prog.run(*groups)
                ctx.finish()
                if round_:
                    best_s[name, label] = min(best_s.get((name, label), float("inf")), time.perf_counter() - t)
    finally:
        out.release()
        for tex in textures.values():
            tex.release()
    n = int(np.prod(dims)) * samples
    rates: dict = {name: {} for name in formats}
    for (name, label), s in best_s.items():
        rates[name][label] = round(n / s)
    top = max(best_s, key=lambda k: n / best_s[k])
    return {"grid": list(dims), "samples_per_point": samples, "rounds": rounds, "samples_per_s": rates,
            "best": {"format": top[0], "work_group": top[1], "samples_per_s": round(n / best_s[top])}}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128, help="synthetic CT edge (voxels)")
    ap.add_argument("--samples", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the format x work-group table")
    args = ap.parse_args(argv)
    import os

    from common import emit, machine, synthetic_ct

    from voxlight.gpu.context import create_context
    from voxlight.gpu.shaderlib import ProgramCache
    from voxlight.gpu.volume_gpu import VolumeGPU
    from voxlight.transfer import preset

    ctx = create_context()
    programs = ProgramCache(ctx)
    vgpu = VolumeGPU(ctx, synthetic_ct(args.size))
    load = os.getloadavg()[0]
    res = sampling_rate(ctx, programs, vgpu, preset("CT-Bone"), samples=args.samples)
    res["formats"] = format_rates(ctx, programs, vgpu, samples=args.samples, rounds=args.rounds)
    res["machine"] = machine(ctx)
    res["load_average_1min"] = {"start": round(load, 2), "end": round(os.getloadavg()[0], 2)}
    vgpu.release()
    programs.release()
    assert ctx.error == "GL_NO_ERROR", ctx.error
    emit(res)


if __name__ == "__main__":
    main()
