"""Frame times of two versions of shaders/raycast.comp in one process, alternated frame by frame
(ABBA), for a change to the ray caster alone: separate processes on the shared machine differ
by 1.2-2x run to run (bench/camera_frames.py alternated, 2026-12-20), which hides a few per cent;
frames paired in one process see the same load.  The CT head, CT-Bone, one-pass camera frames of
a converged view per mode, each frame a view of its own (a repeated view is the averaged frames'
cache hit); both variants compiled before timing.

    git show 0fb46cf:shaders/raycast.comp > /tmp/raycast_before.comp
    .venv/bin/python bench/raycast_paired.py /tmp/raycast_before.comp [--rounds 10] [--size 384]

Prints one JSON line a mode: the median of each version and the median (min, max) of the
after/before ratio of the frame pairs.  Only raycast.comp is swapped: its includes, the Python
side and the other shaders are the working tree's.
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

from common import ct_head  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu import shaderlib  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

MODES = ("diffuse", "lao_diffuse", "scattering", "mip", "minip", "average")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("before", type=Path, help="the raycast.comp to compare the working tree's with")
    p.add_argument("--rounds", type=int, default=10, help="frame pairs a mode")
    p.add_argument("--size", type=int, default=384, help="image edge")
    args = p.parse_args(argv)
    sources = {"before": args.before.read_text(), "after": (shaderlib.shader_dir() / "raycast.comp").read_text()}
    if sources["before"] == sources["after"]:
        p.error("the two shaders are the same")
    which = ["after"]
    read = shaderlib._read
    shaderlib._read = lambda name: sources[which[0]] if name == "raycast.comp" else read(name)
    renderer = Renderer(memory_budget_bytes=2 << 30)
    programs = {"before": {}, "after": {}}  # a program cache of each version's variants

    def use(version):
        which[0] = version
        renderer.programs._programs = programs[version]

    renderer.add_volume("h", ct_head())
    tf = preset("CT-Bone")
    for mode in MODES:
        base = RenderRequest(tf=tf, mode=mode, width=args.size, height=args.size, light=Light(60, 30),
                             camera=Camera(azimuth=30, elevation=10, fit="volume"))
        use("after")
        renderer.render("h", dataclasses.replace(base, converge=True))
        for version in programs:
            use(version)
            renderer.render("h", dataclasses.replace(base, refine_steps=0, seed=1))
        times = {"before": [], "after": []}
        for k in range(args.rounds):
            for j, version in enumerate(("before", "after") if k % 2 == 0 else ("after", "before")):
                use(version)
                req = dataclasses.replace(base, camera=Camera(azimuth=31 + k + 0.25 * j, elevation=10, fit="volume"),
                                          refine_steps=0, seed=k + 2)
                t = time.perf_counter()
                renderer.render("h", req)
                times[version].append((time.perf_counter() - t) * 1e3)
        ratios = sorted(a / b for a, b in zip(times["after"], times["before"]))
        print(json.dumps({"mode": mode, "before_ms": round(statistics.median(times["before"]), 1),
                          "after_ms": round(statistics.median(times["after"]), 1),
                          "after_over_before": {"median": round(statistics.median(ratios), 3),
                                                "min": round(ratios[0], 3), "max": round(ratios[-1], 3)}}),
              flush=True)
    renderer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
