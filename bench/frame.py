"""Frame time of the ray caster: CT head and synthetic 256^3 / 512^3 CT at
512x512, with and without empty-space skipping.

    .venv/bin/python bench/frame.py [--quick] [--size 512] [--repeat 5] [--out NAME]

Prints JSON (median of --repeat frames after one warm-up; camera moved a
little between frames so nothing is cached across them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine, synthetic_ct, timed  # noqa: E402

from voxlight.camera import Camera  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402


def bench_volume(renderer, key, volume, size, repeat, modes=("emission", "diffuse")):
    renderer.add_volume(key, volume)
    tf = preset("CT-Bone")
    out = {"shape": list(volume.shape), "occupied_blocks": None, "frames": {}}
    for mode in modes:
        for skip in (True, False):
            frame_no = [0]

            def one():
                frame_no[0] += 1
                req = RenderRequest(tf=tf, mode=mode, width=size, height=size, seed=frame_no[0],
                                    camera=Camera(azimuth=20 + frame_no[0], elevation=10, fit="volume"),
                                    skip_empty=skip)
                renderer.render(key, req)

            out["frames"][f"{mode}{'' if skip else '_noskip'}"] = timed(one, repeat=repeat)
    occ = renderer.gpu(key).tf_textures(tf)[3]
    out["occupied_blocks"] = round(float(occ.mean()), 4)
    for mode in modes:
        a, b = out["frames"][mode]["median_ms"], out["frames"][f"{mode}_noskip"]["median_ms"]
        out["frames"][f"{mode}_skip_speedup"] = round(b / a, 2)
    renderer.remove_volume(key)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="CT head and 256^3 only")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--out", default="frame_cpu")
    args = p.parse_args(argv)
    renderer = Renderer(memory_budget_bytes=8 << 30)
    result = {"benchmark": "frame", "image": f"{args.size}x{args.size}", "machine": machine(renderer.ctx),
              "volumes": {}}
    result["volumes"]["ct_head"] = bench_volume(renderer, "head", ct_head(), args.size, args.repeat)
    result["volumes"]["synthetic_256"] = bench_volume(renderer, "s256", synthetic_ct(256), args.size, args.repeat)
    if not args.quick:
        result["volumes"]["synthetic_512"] = bench_volume(renderer, "s512", synthetic_ct(512), args.size,
                                                          max(2, args.repeat // 2))
    renderer.close()
    emit(result, args.out)


if __name__ == "__main__":
    main()
