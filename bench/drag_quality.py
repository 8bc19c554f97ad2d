"""Quality of the drag frames a busy service lowers (service/interactive.py): a drag frame of
the load test's scenario (CT head, lao_diffuse, CT-Bone, 256x256, 0.5 samples per voxel,
illumination converged) rendered at a smaller edge and upsampled to 256x256 as the service does,
against the same drag frame rendered in full, by mean FLIP (flip-evaluator, LDR; 0 = identical)
and SSIM over the pixels either covers (bench/frame_quality.py's metrics).  For scale, the full
drag frame against the still of the same view (1 sample per voxel, 256x256).

    .venv/bin/python bench/drag_quality.py [--quick] [--edges 192,160,128]

Views: azimuths 0..300 in steps of 60 (--quick: 0, 120, 240), elevation 10; prints JSON
(bench/results/drag_quality_cpu[_quick].json) with the mean and worst view per edge.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine  # noqa: E402
from frame_quality import against_own_reference  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.service.interactive import upsample  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

DRAG_EDGE = 256  # bench/loadtest/locustfile.py's drag frames
DRAG_SAMPLES_PER_VOXEL = 0.5


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="three views")
    p.add_argument("--edges", default="224,192,160,128", help="edges the drag frame is rendered at")
    args = p.parse_args(argv)
    edges = [int(e) for e in args.edges.split(",")]
    azimuths = (0, 120, 240) if args.quick else (0, 60, 120, 180, 240, 300)
    t0 = time.perf_counter()
    load = {"start": round(os.getloadavg()[0], 2)}
    renderer = Renderer(memory_budget_bytes=4 << 30)
    renderer.add_volume("head", ct_head())
    base = RenderRequest(tf=preset("CT-Bone"), mode="lao_diffuse", width=DRAG_EDGE, height=DRAG_EDGE,
                         samples_per_voxel=DRAG_SAMPLES_PER_VOXEL, light=Light(75.0, 35.0),
                         refine_steps=0, interactive=True)
    renderer.render("head", dataclasses.replace(base, converge=True))
    while renderer.refine_idle(200.0):  # the pre-lit volume of the converged state, as the service bakes it
        pass
    per_edge: dict[int, list[dict]] = {e: [] for e in edges}
    still_vs_drag = []
    for az in azimuths:
        view = dataclasses.replace(base, camera=Camera(azimuth=float(az), elevation=10.0))
        full = renderer.render("head", view).rgba
        still = renderer.render("head", dataclasses.replace(view, samples_per_voxel=1.0, interactive=False)).rgba
        still_vs_drag.append(against_own_reference(still, full))
        for e in edges:
            small = renderer.render("head", dataclasses.replace(view, width=e, height=e)).rgba
            per_edge[e].append(against_own_reference(full, upsample(small, DRAG_EDGE, DRAG_EDGE)))
    renderer.close()

    def summary(ms: list[dict]) -> dict:
        return {"flip_mean": round(statistics.fmean(m["flip"] for m in ms), 4),
                "flip_worst": max(m["flip"] for m in ms),
                "ssim_mean": round(statistics.fmean(m["ssim"] for m in ms), 4),
                "ssim_worst": min(m["ssim"] for m in ms)}

    load["end"] = round(os.getloadavg()[0], 2)
    result = {"benchmark": "drag_quality", "machine": machine(),
              "frame": f"CT head, lao_diffuse, CT-Bone, {DRAG_EDGE}x{DRAG_EDGE}, {DRAG_SAMPLES_PER_VOXEL} samples/voxel",
              "azimuths": list(azimuths),
              "lowered_vs_full_drag_frame": {str(e): {"rays": round((e / DRAG_EDGE) ** 2, 3), **summary(per_edge[e])}
                                             for e in edges},
              "full_drag_frame_vs_still": summary(still_vs_drag),
              "load_average_1min": load, "wall_s": round(time.perf_counter() - t0, 1)}
    for e in edges:
        print(e, result["lowered_vs_full_drag_frame"][str(e)], file=sys.stderr)
    emit(result, "drag_quality_cpu_quick" if args.quick else "drag_quality_cpu")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
