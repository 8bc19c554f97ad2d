"""Averaged refinement frames (gpu/accumulate.py) on the CT head: what one costs, and how much
of the ray caster's grain each number of averaged passes takes away.

    .venv/bin/python bench/averaged_frames.py [--size 512] [--preset CT-AAA] [--mode lao_diffuse]
                                              [--reference-passes 64] [--progression] [--out NAME]

Prints JSON:
- `cost_ms`: after the illumination has converged, the median time of a single pass (a drag
  frame), of a still that adds a pass to its average (and the readback of each, the latter
  with the sum and the mean), of a converged still (its mean, no pass), and the longest idle
  slice (`refine_idle(50)`, which casts rows of a pass);
- `grain`: for N averaged passes, the seed-to-seed difference (mean absolute difference in grey
  levels, over the pixels the head covers, of the N-pass frames of base seeds 1 and 2: N = 1 is
  the frame before averaging) and FLIP against the mean of --reference-passes passes of seed 3.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine  # noqa: E402

from voxlight import params as frame_params  # noqa: E402
from voxlight.gpu.accumulate import Averaged, pass_request  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

COUNTS = (1, 2, 4, 8, 16)


def passes(renderer, key, request, seed: int, n: int) -> np.ndarray:
    """(n, h, w, 4) uint8: the view's passes 0..n-1 of base seed `seed`, each alone."""
    base = replace(request, seed=seed)
    return np.stack([renderer.render(key, replace(pass_request(base, k), interactive=True, refine_steps=0)).rgba
                     for k in range(n)])


def mean_of(stack: np.ndarray) -> np.ndarray:
    """The renderer's mean of the passes (gpu/accumulate.py)."""
    average = Averaged(*stack.shape[1:3], frames=len(stack))  # all of them shown
    for rgba in stack:
        average.add(rgba)
    return average.mean()


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--preset", default="CT-AAA")
    p.add_argument("--mode", default="lao_diffuse")
    p.add_argument("--reference-passes", type=int, default=64)
    p.add_argument("--progression", action="store_true",
                   help="only FLIP by refinement step (bench/quality.py refinement_frames: one step a frame, "
                        "illumination then averaged passes) against --reference-passes passes of seed 3")
    p.add_argument("--out", default=None, help="results name under bench/results (default: print only)")
    args = p.parse_args(argv)
    from quality import metrics, refinement_frames

    r = Renderer(memory_budget_bytes=2 << 30)
    r.add_volume("head", ct_head())
    request = frame_params.to_request({"mode": args.mode, "width": args.size, "height": args.size,
                                       "azimuth": 30, "elevation": 10}, preset(args.preset))
    if args.progression:
        frames = refinement_frames(r, "head", request)
        reference = mean_of(passes(r, "head", request, 3, args.reference_passes))
        covered = reference[..., :3].max(axis=2) > 10
        emit({"benchmark": "averaged_frames_progression", "preset": args.preset, "mode": args.mode,
              "size": args.size, "steps": [[s, t, round(metrics(reference, f, covered)["flip"], 4)]
                                           for s, t, f in frames]}, args.out)
        r.close()
        return
    t = time.perf_counter()
    first = r.render("head", replace(request, converge=True))
    converge_ms = (time.perf_counter() - t) * 1e3

    def ms(fn, repeat=5):
        times = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            fn()
            times.append((time.perf_counter() - t0) * 1e3)
        return round(statistics.median(times), 1)

    single = ms(lambda: r.render("head", replace(request, interactive=True)))
    single_readback = r.render("head", replace(request, interactive=True)).timings_ms["readback"]
    view = replace(request, camera=replace(request.camera, azimuth=31))  # a new view
    r.render("head", view)  # its first pass
    adding, adding_readback = [], []
    for _ in range(r.averages.frames - 1):
        t0 = time.perf_counter()
        f = r.render("head", view)
        adding.append((time.perf_counter() - t0) * 1e3)
        adding_readback.append(f.timings_ms["readback"])  # with the sum and the mean
    assert f.refinement.converged
    converged = ms(lambda: r.render("head", view))
    other = replace(request, camera=replace(request.camera, azimuth=32))
    r.render("head", other)
    slices = []
    while r.idle_pending():
        t0 = time.perf_counter()
        r.refine_idle(50.0)
        slices.append((time.perf_counter() - t0) * 1e3)

    grain = []
    a, b = passes(r, "head", request, 1, COUNTS[-1]), passes(r, "head", request, 2, COUNTS[-1])
    reference = mean_of(passes(r, "head", request, 3, args.reference_passes))
    covered = reference[..., :3].max(axis=2) > 10
    for n in COUNTS:
        fa, fb = mean_of(a[:n]), mean_of(b[:n])
        grain.append({"passes": n,
                      "seed_to_seed": round(float(np.abs(fa.astype(int) - fb)[..., :3][covered].mean()), 2),
                      "flip": round(metrics(reference, fa, covered)["flip"], 4)})
    check = np.array_equal(first.rgba, mean_of(passes(r, "head", request, request.seed, r.averages.frames)))
    result = {"benchmark": "averaged_frames", "machine": machine(r.ctx), "volume": "CT head",
              "preset": args.preset, "mode": args.mode, "size": args.size,
              "averaged_frames": r.averages.frames, "converge_ms": round(converge_ms),
              "cost_ms": {"single_pass": single, "still_adding_a_pass": round(statistics.median(adding), 1),
                          "readback_single": round(single_readback, 1),
                          "readback_sum_and_mean": round(statistics.median(adding_readback), 1),
                          "converged_still": converged, "longest_idle_slice": round(max(slices), 1),
                          "idle_slice_p90": round(float(np.percentile(slices, 90)), 1),
                          "idle_slices": len(slices)},
              "converged_frame_is_the_mean_of_its_passes": bool(check),
              "covered_pixels": int(covered.sum()), "reference_passes": args.reference_passes, "grain": grain}
    r.close()
    emit(result, args.out)


if __name__ == "__main__":
    main()
