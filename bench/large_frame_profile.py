"""Where a large volume's frames spend their time (issue 20, round 2): the CT head upsampled to
512x512xSLICES (bench/scaling.py head_upsampled) opened in a default Renderer, its stored level
uploaded, then cProfile over one-pass camera frames (`diffuse`, 512², interactive) and one
`scattering` frame with converge=true, each printed by cumulative time:

    .venv/bin/python bench/large_frame_profile.py [--slices 1100] [--top 30]

`--slices 113` profiles the CT head as it is, for comparison at the same load.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ct_head  # noqa: E402
from scaling import head_upsampled  # noqa: E402

from voxlight.camera import Camera  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402


def profiled(label: str, top: int, fn) -> None:
    prof = cProfile.Profile()
    t = time.perf_counter()
    prof.enable()
    timings = fn()
    prof.disable()
    print(f"--- {label}: {time.perf_counter() - t:.2f} s, timings_ms {timings}, load {os.getloadavg()[0]:.1f}")
    pstats.Stats(prof).sort_stats("cumulative").print_stats(top)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--slices", type=int, default=1100)
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args(argv)
    volume = ct_head() if args.slices == 113 else head_upsampled(args.slices)
    r = Renderer()
    tf = preset("CT-Bone")
    r.add_volume("v", volume)
    r.render("v", RenderRequest(tf=tf, mode="diffuse", width=64, height=64))
    while r._volumes["v"].pending is not None:  # the stored level, as idle time uploads it
        r.refine_idle(50.0)
    r.render("v", RenderRequest(tf=tf, mode="diffuse", width=512, height=512, camera=Camera(azimuth=30, elevation=10)))
    print(f"{volume.shape} stored at {r.gpu('v').shape}; load {os.getloadavg()[0]:.1f}")

    def cameras():
        out = []
        for k in range(3):
            frame = r.render("v", RenderRequest(tf=tf, mode="diffuse", width=512, height=512, interactive=True,
                                                camera=Camera(azimuth=40 + 5 * k, elevation=10)))
            out.append({k: round(v) for k, v in frame.timings_ms.items()})
        return out

    def converged():
        frame = r.render("v", RenderRequest(tf=tf, mode="scattering", width=512, height=512, converge=True,
                                            camera=Camera(azimuth=35, elevation=10)))
        return {k: round(v) for k, v in frame.timings_ms.items()}

    profiled("3 cached camera frames (diffuse)", args.top, cameras)
    profiled("converged scattering", args.top, converged)
    r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
