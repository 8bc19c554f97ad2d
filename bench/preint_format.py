"""The pre-integration table's texture format, paired in one process (issue 19 lever 1): the same
one-pass camera frames with the table (VolumeGPU.alpha_table, RGBA32F 256x256, bilinear) copied
into cheaper formats, frames taking turns (A B C, then C B A ...) so that all see the same load.
CT head, `vtk_peer`'s TF, each frame a view of its own (a repeated view is the averaged frames'
cache hit); the table's values are rgb * alpha and alpha of one step, all in [0, 1], so RGBA16
unorm holds them as they are (no range scaling needed).

    .venv/bin/python bench/preint_format.py [--formats f4,f2,nu2] [--modes emission,diffuse,scattering]
        [--rounds 10] [--size 384] [--tf CT-Bone]

Prints one JSON line a mode: each format's median ms and, for each other format, the median
(min, max) of the first format's frame time over its, pair by pair.  Also `bare_lookups`: the
bilinear lookups per second of a 256x256 table of each format in a shader that does nothing else.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import moderngl  # noqa: E402
import numpy as np  # noqa: E402

from common import ct_head  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu import volume_gpu  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

LOOKUPS = """#version 430
layout(local_size_x = 8, local_size_y = 8) in;
uniform sampler2D u_table;
layout(std430, binding = 0) buffer Out { vec4 o[]; };
void main() {
    vec4 acc = vec4(0.0);
    vec2 p = vec2(gl_GlobalInvocationID.xy) / 512.0;
    for (int i = 0; i < 64; ++i) acc += texture(u_table, fract(p * 0.3 + vec2(i * 0.013, i * 0.007)));
    o[gl_GlobalInvocationID.y * 512u + gl_GlobalInvocationID.x] = acc;
}"""


def converted(ctx, table: np.ndarray, fmt: str):
    """`table` (n, n, 4) float32 in [0, 1] as a texture of format `fmt` (moderngl dtype), bilinear."""
    if fmt == "f4":
        data = table.astype(np.float32)
    elif fmt == "f2":
        data = table.astype(np.float16)
    else:  # nu2: 16-bit unorm
        data = np.clip(np.rint(table * 65535.0), 0, 65535).astype(np.uint16)
    tex = ctx.texture(table.shape[1::-1], 4, np.ascontiguousarray(data).tobytes(), dtype=fmt)
    volume_gpu.linear_clamp(tex)
    return tex


def bare_lookups(ctx, formats, rounds: int = 6) -> dict:
    prog = ctx.compute_shader(LOOKUPS)
    out = ctx.buffer(reserve=512 * 512 * 16)
    out.bind_to_storage_buffer(0)
    table = np.random.default_rng(1).random((256, 256, 4)).astype(np.float32)
    textures = {f: converted(ctx, table, f) for f in formats}
    best = {f: float("inf") for f in formats}
    for _ in range(rounds):
        for f, tex in textures.items():
            tex.use(0)
            prog["u_table"] = 0
            ctx.finish()
            t = time.perf_counter()
            prog.run(64, 64)
            ctx.finish()
            best[f] = min(best[f], time.perf_counter() - t)
    for tex in textures.values():
        tex.release()
    out.release()
    prog.release()
    return {f: round(512 * 512 * 64 / best[f] / 1e6, 1) for f in formats}  # M lookups/s


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--formats", default="f4,f2,nu2", help="moderngl dtypes, the first the reference")
    p.add_argument("--modes", default="emission,diffuse,scattering")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--size", type=int, default=384)
    p.add_argument("--tf", default="CT-Bone")
    args = p.parse_args(argv)
    formats = args.formats.split(",")
    original = volume_gpu.VolumeGPU.alpha_table
    which, copies = [formats[0]], {}

    def alpha_table(self, tf, step_mm):
        tex = original(self, tf, step_mm)
        if which[0] == "f4":
            return tex
        key = (id(self), tf.key, round(float(step_mm), 6), which[0])
        if key not in copies:
            table = np.frombuffer(tex.read(), np.float32).reshape(tex.height, tex.width, 4)
            copies[key] = converted(self.ctx, table, which[0])
        return copies[key]

    volume_gpu.VolumeGPU.alpha_table = alpha_table
    r = Renderer(memory_budget_bytes=2 << 30)
    print(json.dumps({"bare_lookups_M_per_s": bare_lookups(r.ctx, formats)}), flush=True)
    r.add_volume("h", ct_head())
    tf = preset(args.tf)
    for mode in args.modes.split(","):
        base = RenderRequest(tf=tf, mode=mode, width=args.size, height=args.size, light=Light(60, 30),
                             camera=Camera(azimuth=30, elevation=10, fit="volume"))
        r.render("h", dataclasses.replace(base, converge=True))
        for f in formats:  # compiled and the copies made before the timing
            which[0] = f
            r.render("h", dataclasses.replace(base, refine_steps=0, seed=1))
        times = {f: [] for f in formats}
        for k in range(args.rounds):
            for f in (formats if k % 2 == 0 else formats[::-1]):
                which[0] = f
                req = dataclasses.replace(base, camera=Camera(azimuth=31 + k + 0.25 * formats.index(f), elevation=10,
                                                              fit="volume"), refine_steps=0, seed=k + 2)
                t = time.perf_counter()
                r.render("h", req)
                times[f].append((time.perf_counter() - t) * 1e3)
        line = {"mode": mode, "tf": args.tf, **{f"{f}_ms": round(statistics.median(times[f]), 1) for f in formats}}
        for f in formats[1:]:
            ratios = sorted(a / b for a, b in zip(times[formats[0]], times[f]))
            line[f"{formats[0]}_over_{f}"] = {"median": round(statistics.median(ratios), 3),
                                              "min": round(ratios[0], 3), "max": round(ratios[-1], 3)}
        print(json.dumps(line), flush=True)
    for tex in copies.values():
        tex.release()
    r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
