"""Time of one LAO and one scattering direction on the CT head at the renderer's
level-of-detail budget (what a refinement step costs in the service).

    .venv/bin/python bench/refinement_step.py [--per-step 4] [--steps 5] [--out NAME]

Prints JSON: the median over --steps refinement steps (after a first one) of
ms per direction, with --per-step directions in each step, and of a whole step's wall and
process CPU time (time.process_time: llvmpipe's threads included, which a loaded machine
inflates less than the wall clock).  It runs whichever voxlight the interpreter imports, so
the same command with an older tree's package (assembled as bench/opaque_strip.py's
docstring shows) gives the figures before a change.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine  # noqa: E402

from voxlight.gpu.illumination.cache import IlluminationCache  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.gpu.volume_gpu import VolumeGPU  # noqa: E402
from voxlight.request import IlluminationParams  # noqa: E402
from voxlight.transfer import preset  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--per-step", type=int, default=4, help="directions per refinement step")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--out", default=None, help="results name under bench/results (default: print only)")
    args = p.parse_args(argv)
    r = Renderer(memory_budget_bytes=1 << 30)
    vg = VolumeGPU(r.ctx, ct_head())
    per, steps = args.per_step, args.steps
    cache = IlluminationCache(r.ctx, r.programs, 1 << 30, lao_directions_per_step=per,
                              scatter_directions_per_step=per, lod_budget_voxels=r.illumination_voxels)
    params = IlluminationParams(lao_directions=per * (steps + 1), scatter_directions=per * (steps + 1),
                                shadow_size=64)
    light = np.array([0.5, -0.6, 0.62])
    light /= np.linalg.norm(light)
    state = cache.state(vg, preset("CT-Bone"), params, light, frozenset({"lao", "scatter"}))
    lao, scatter, wall, cpu = [], [], [], []
    for i in range(steps + 1):
        w0, c0 = time.perf_counter(), time.process_time()
        state.refine()
        if i:  # the first step also builds the shadow and compiles the programs
            lao.append(state.last_timings_ms["lao"])
            scatter.append(state.last_timings_ms["scatter"])
            wall.append((time.perf_counter() - w0) * 1e3)
            cpu.append((time.process_time() - c0) * 1e3)
    result = {"benchmark": "refinement_step", "machine": machine(r.ctx), "volume": "CT head, CT-Bone",
              "illumination_voxels": r.illumination_voxels, "directions_per_step": per, "steps": steps,
              "lao_ms_per_direction": round(float(np.median(lao)) / per, 1),
              "scatter_ms_per_direction": round(float(np.median(scatter)) / per, 1),
              "step_wall_ms": round(float(np.median(wall)), 1), "step_cpu_ms": round(float(np.median(cpu)), 1)}
    cache.clear()
    vg.release()
    r.close()
    emit(result, args.out)


if __name__ == "__main__":
    main()
