"""The poster's figures on a volume of its lion scan's size (512x512x1100): global light after
a light change, one single-scattering refinement step, and frame rates once converged and
while the light moves, against the targets of issue 10 (10x the poster).

    .venv/bin/python bench/poster.py [--tiny] [--frame-size 1024] [--repeat 5] [--out NAME]

The poster (Hernell, Ljung and Ynnerman, "Illumination in Direct Volume Rendering";
../shared/seed/000_4a895e1a80ed30f2.txt), on a GPU of 2008: "A CT scan of a lion
(512x512x1100 voxels) ... An initial global light distribution is evaluated in 300 ms and
refined incrementally in 185 ms for single scattering", and "The frame rate is 2.5 fps when
the light source is moving, 4 fps during in-scattering refinements and approximately 15 fps
when the light computations are updated".

The volume is bench/scaling.py's lion-sized phantom (the 512^3 synthetic CT stretched along
z), CT-Bone, the renderer's defaults (on a GPU: illumination at full resolution).  Measured:
* global light: a light change in `global` mode, the shadow volume built in that frame
  (local segments + composite, ms), median over --repeat light directions; with the whole
  frame at --frame-size as the light-moving frame rate;
* scattering step: after a light change in `scattering` mode (LAO converged before, it does
  not depend on the light), the in-scattering pass of each refinement step after the first
  (which also builds the shadow), median; with the frame (step + ray cast) at --frame-size;
* converged frame: `scattering` converged, camera frames at --frame-size (render + readback,
  no encoding), median, as frames per second; `diffuse` and `lao_diffuse` beside it.
--tiny: a 64x64x138 volume, 128^2 frames, 2 repeats (checks the script on llvmpipe).
Prints JSON (bench/results/poster_<renderer>[_tiny].json).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import emit, machine  # noqa: E402
from scaling import lion_sized  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

# The poster's figures (see the docstring) and issue 10's targets: 10x the poster.
POSTER = {"global_light_ms": 300.0, "scattering_step_ms": 185.0, "converged_fps": 15.0,
          "light_moving_fps": 2.5, "scattering_refinement_fps": 4.0}
TARGETS = {"global_light_ms": 30.0, "scattering_step_ms": 15.0, "converged_fps_1024": 60.0}


def last_step_ms(renderer: Renderer) -> dict:
    """The per-pass times of the refinement step in the renderer's latest frame (its state)."""
    return dict(renderer._recent.last_timings_ms)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="64x64x138 volume, 128^2 frames, 2 repeats")
    p.add_argument("--frame-size", type=int, default=None, help="frame edge (default 1024; 128 with --tiny)")
    p.add_argument("--repeat", type=int, default=None, help="light directions / steps / frames (default 5)")
    p.add_argument("--out", default=None, help="result name (default poster_<gpu|cpu>[_tiny])")
    args = p.parse_args(argv)
    size = args.frame_size or (128 if args.tiny else 1024)
    repeat = args.repeat or (2 if args.tiny else 5)
    t_start = time.perf_counter()

    t = time.perf_counter()
    volume = lion_sized(138, 64) if args.tiny else lion_sized()
    volume_s = time.perf_counter() - t
    tf = preset("CT-Bone")
    r = Renderer(memory_budget_bytes=(1 << 30) if args.tiny else (24 << 30))
    info = machine(r.ctx)
    software = r.illumination_voxels < (1 << 28)
    r.add_volume("lion", volume)

    def req(mode, light_az=30.0, az=20.0, w=size, **kw):
        return RenderRequest(tf=tf, mode=mode, width=w, height=w, camera=Camera(azimuth=az, elevation=10.0, fit="volume"),
                             light=Light(light_az, 35.0), **kw)

    def wall(fn):
        t0 = time.perf_counter()
        out = fn()
        return out, (time.perf_counter() - t0) * 1e3

    # Warm-up: the upload, the TF's tables and pre-classified extinction, the programs, the
    # gradient texture; scattering converged at the first light (its LAO stays converged).
    _, first_ms = wall(lambda: r.render("lion", req("diffuse")))
    _, converge_ms = wall(lambda: r.render("lion", req("scattering", converge=True)))
    r.render("lion", req("global", converge=True))

    # Global light: one light change per repeat, the shadow complete in that frame.
    shadow_ms, light_frame_ms = [], []
    for i in range(1, repeat + 1):
        rq = req("global", light_az=30.0 + 17.0 * i, refine_steps=64)  # stops once converged
        f, ms = wall(lambda: r.render("lion", rq))
        if not f.refinement.illumination_converged:  # (its averaged passes come later)
            raise RuntimeError(f"global light not complete in one frame: {f.refinement}")
        timings = last_step_ms(r)
        shadow_ms.append(timings.get("shadow_local", 0.0) + timings.get("shadow_global", 0.0))
        light_frame_ms.append(ms)

    # Single scattering: a new light, then one refinement step per frame.
    light = 30.0 + 17.0 * (repeat + 1)
    scatter_ms, refine_frame_ms, first_step = [], [], None
    for step in range(repeat + 1):
        rq = req("scattering", light_az=light, refine_steps=1)
        f, ms = wall(lambda: r.render("lion", rq))
        timings = last_step_ms(r)
        if step == 0:
            first_step = {"frame_ms": round(ms, 1), **{k: round(v, 1) for k, v in timings.items()}}
            continue
        if "scatter" not in timings or "lao" in timings or "shadow_local" in timings:
            raise RuntimeError(f"expected a step of the scattering pass alone, got {timings}")
        scatter_ms.append(timings["scatter"])
        refine_frame_ms.append(ms)

    # Converged camera frames.
    converged = {}
    for mode in ("scattering", "diffuse", "lao_diffuse"):
        r.render("lion", req(mode, converge=True, w=64))
        r.render("lion", req(mode, refine_steps=0))  # the pre-lit volume of the converged state
        frames = []
        for i in range(1, repeat + 1):
            f, ms = wall(lambda: r.render("lion", req(mode, az=20.0 + 3.0 * i, refine_steps=0)))
            if not f.refinement.illumination_converged:  # (each new view: one averaged pass)
                raise RuntimeError(f"{mode}: not converged for its camera frames ({f.refinement})")
            frames.append(ms)
        med = statistics.median(frames)
        converged[mode] = {"frame_ms": round(med, 2), "fps": round(1e3 / med, 1),
                           "frames_ms": [round(x, 2) for x in frames]}

    def med(xs):
        return round(statistics.median(xs), 2)

    measured = {"global_light_ms": med(shadow_ms), "scattering_step_ms": med(scatter_ms),
                "converged_fps_1024": converged["scattering"]["fps"]}
    result = {
        "benchmark": "poster",
        "machine": info,
        "volume": {"shape": list(volume.shape), "spacing": [float(s) for s in volume.spacing],
                   "made_in_s": round(volume_s, 1), "kind": "bench/scaling.py lion_sized()"},
        "preset": "CT-Bone", "frame": f"{size}x{size}", "repeat": repeat,
        "illumination_voxels": r.illumination_voxels, "software_renderer": software,
        "first_frame_ms": round(first_ms, 1), "scattering_converge_ms": round(converge_ms, 1),
        "global_light": {"shadow_build_ms": med(shadow_ms), "shadow_build_runs_ms": [round(x, 2) for x in shadow_ms],
                         "light_change_frame_ms": med(light_frame_ms),
                         "light_moving_fps": round(1e3 / statistics.median(light_frame_ms), 2)},
        "scattering": {"first_step_after_light_change": first_step, "step_ms": med(scatter_ms),
                       "step_runs_ms": [round(x, 2) for x in scatter_ms], "refinement_frame_ms": med(refine_frame_ms),
                       "refinement_fps": round(1e3 / statistics.median(refine_frame_ms), 2)},
        "converged": converged,
        "poster": POSTER,
        "speedup_over_poster": {
            "global_light": round(POSTER["global_light_ms"] / max(measured["global_light_ms"], 1e-6), 1),
            "scattering_step": round(POSTER["scattering_step_ms"] / max(measured["scattering_step_ms"], 1e-6), 1),
            "converged_fps": round(converged["scattering"]["fps"] / POSTER["converged_fps"], 1)},
        "targets": {
            "global_light_ms": {"target": TARGETS["global_light_ms"], "measured": measured["global_light_ms"],
                                "met": measured["global_light_ms"] <= TARGETS["global_light_ms"]},
            "scattering_step_ms": {"target": TARGETS["scattering_step_ms"], "measured": measured["scattering_step_ms"],
                                   "met": measured["scattering_step_ms"] <= TARGETS["scattering_step_ms"]},
            "converged_fps_1024": {"target": TARGETS["converged_fps_1024"], "measured": measured["converged_fps_1024"],
                                   "met": size == 1024 and measured["converged_fps_1024"] >= TARGETS["converged_fps_1024"]},
        },
    }
    r.close()
    result["wall_s"] = round(time.perf_counter() - t_start, 1)
    name = args.out or f"poster_{'cpu' if software else 'gpu'}{'_tiny' if args.tiny else ''}"
    emit(result, name)


if __name__ == "__main__":
    main()
