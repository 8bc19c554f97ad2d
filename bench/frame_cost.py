"""Where the time of a camera frame goes: per-stage timings, the ray caster's work counters
and its cost per sample against the bare sampling rate, for `diffuse`, `lao_diffuse` and
`scattering` camera frames (illumination converged and cached) of the CT head, CT-Bone, at
bench/vtk_peer.py's view (camera azimuth 20 / elevation 10, light -50 / 35, 1 sample per
finest voxel spacing, jittered, 512x512).

    .venv/bin/python bench/frame_cost.py [--quick] [--size 512] [--repeat 5]
                                         [--baseline-shaders DIR] [--out NAME]

Per mode:
* stages: wall time of Renderer.render, its own stage timings (illumination, raycast,
  readback), and the ray caster's dispatches timed alone (wall time with ctx.finish(); on
  llvmpipe a dispatch runs inside the call) and by a GL timer query (ctx.query(time=True):
  llvmpipe answers ~0 for compute work, a GPU driver answers the GPU time);
* counters from a debug variant of the ray caster (shaders/raycast.comp compiled with
  COUNT_SAMPLES, never set in production; its frame must equal the production frame): rays
  per frame, samples fetched per ray (mean, p50, p95), samples leapt over by empty-space
  leaping, occupancy lookups, shaded samples (opacity > 0), rays ended by early termination,
  the samples a caster without the occupied-box crop or leaping would take, and the SIMD
  efficiency of the sample loop: llvmpipe runs 8 invocations (a 4x2 pixel block here) in one
  vector, so a vector runs as many loop iterations as its longest ray;
* variants of the production frame that split the ray caster's time: no empty-space
  skipping, `emission` (no shading: value, pre-integration table), `emission` with the 1D
  TF lookup instead of the pre-integration table, and a transparent transfer function (ray
  set-up and the image store only: the fixed cost per ray);
* cost per sample: (ray caster time - the fixed per-ray cost) / samples fetched, against
  bench/sampling_rate.py's bare trilinear rate of the same context and volume (R16, 64x1x1)
  and as a multiple of the best bare fetch of its ceiling table (every texture format and
  work-group shape, `format_rates`): how close a frame is to the limit of the context;
* the share of the occupied skip blocks' volume that blocks of half and a quarter the edge
  would find empty (numpy).  A share of the volume, not of the samples: rays fetch their
  samples mostly in front of the surfaces they end at, where finer blocks find more empty (the
  ray caster's 2^3 leap blocks, gpu/blocks.py, left 40 % fewer samples to fetch where this says
  20 % of the volume); bench/leap_blocks.py counts the samples.

--baseline-shaders DIR: also time the production frames with the shaders of DIR (e.g. a
`git archive main shaders` export), interleaved with the current ones, to show that the
debug counters leave the production variant unchanged.  Prints JSON
(bench/results/frame_cost_cpu[_quick].json).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head, emit, machine  # noqa: E402
from sampling_rate import format_rates, sampling_rate  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu import shaderlib  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest, Shading  # noqa: E402
from voxlight.transfer import TransferFunction, preset  # noqa: E402

MODES = ("diffuse", "lao_diffuse", "scattering")
LANES = (4, 2)  # pixels of one llvmpipe SIMD vector (8 lanes) in raycast.comp's 8x8 tile mapping
TRANSPARENT = TransferFunction([[-1024, 0, 0, 0, 0], [3071, 0, 0, 0, 0]])


def request(tf, mode, size, i=0, **kw) -> RenderRequest:
    """bench/vtk_peer.py's view, the camera turned i degrees; every ray cast (the breakdown is
    of the full frame's rays; image-space adaptive sampling casts a subset of them)."""
    kw.setdefault("adaptive_tolerance", 0)
    return RenderRequest(tf=tf, mode=mode, width=size, height=size, camera=Camera(azimuth=20.0 + i, elevation=10.0, fit="volume"),
                         light=Light(-50.0, 35.0), samples_per_voxel=1.0, jitter=True, seed=0,
                         shading=Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular,
                                         shininess=tf.specular_power), refine_steps=0, **kw)


class Instrumented:
    """A Renderer whose ray caster dispatches run inside a GL timer query and whose
    raycast.comp can be compiled with COUNT_SAMPLES (into two RGBA32UI images)."""

    def __init__(self, renderer: Renderer, shader_dir: Path | None = None):
        self.r = renderer
        self.counting = False
        self.raycast_ms: list[float] = []  # wall time of the ray caster's dispatches, finished
        self.gl_ms: list[float] = []  # the same from a GL timer query (llvmpipe reports ~0 for compute)
        self._query = renderer.ctx.query(time=True)
        self._counts: dict = {}
        programs, raycaster = renderer.programs, renderer.raycaster
        compute, run = programs.compute, raycaster.run

        def counted_compute(name, defines=None):
            if name == "raycast.comp" and self.counting:
                defines = {**(defines or {}), "COUNT_SAMPLES": 1}
            with _shaders_from(shader_dir):
                return compute(name, defines)

        def timed_run(vgpu, req, **kw):
            if self.counting:
                for unit, tex in enumerate(self._count_images(req.width, req.height), start=1):
                    tex.bind_to_image(unit, read=False, write=True)
            renderer.ctx.finish()
            t = time.perf_counter()
            with self._query:
                target = run(vgpu, req, **kw)
                renderer.ctx.finish()
            self.raycast_ms.append((time.perf_counter() - t) * 1e3)
            self.gl_ms.append(self._query.elapsed / 1e6)
            return target

        programs.compute = counted_compute
        raycaster.run = timed_run

    def _count_images(self, w, h):
        if (w, h) not in self._counts:
            for tex in self._counts.values():
                for t in tex:
                    t.release()
            self._counts = {(w, h): tuple(self.r.ctx.texture((w, h), 4, dtype="u4") for _ in range(2))}
        return self._counts[(w, h)]

    def counters(self, w, h) -> np.ndarray:
        """(h, w, 8) uint32 of the last counted frame (rows as in the image)."""
        a, b = self._count_images(w, h)
        return np.concatenate([np.frombuffer(t.read(), np.uint32).reshape(h, w, 4) for t in (a, b)], axis=2)

    def render(self, key, req, **kw):
        if isinstance(req, tuple):  # (request, Renderer.render keywords)
            req, kw = req[0], {**kw, **req[1]}
        t = time.perf_counter()
        f = self.r.render(key, req, **kw)
        return f, (time.perf_counter() - t) * 1e3


@contextlib.contextmanager
def _shaders_from(directory: Path | None):
    """Compile from another shaders/ folder (the baseline) while inside."""
    if directory is None:
        yield
        return
    original = shaderlib.shader_dir
    shaderlib.shader_dir = lambda: Path(directory)
    try:
        yield
    finally:
        shaderlib.shader_dir = original


def summarise_counters(c: np.ndarray) -> dict:
    fetched, leapt, lookups, iterations = (c[..., i].astype(np.int64) for i in range(4))
    shaded, clip_span, occupied_span, opaque = (c[..., i].astype(np.int64) for i in range(4, 8))
    in_box = clip_span > 0  # rays that meet the volume's (clip) box
    enter = occupied_span > 0  # rays that meet the box of the occupied blocks
    h, w = fetched.shape
    lw, lh = LANES
    groups = iterations[: h - h % lh, : w - w % lw].reshape(h // lh, lh, w // lw, lw)
    vector_iterations = int(groups.max(axis=(1, 3)).sum())
    marched = fetched + leapt  # samples of the occupied span the loop stepped over or fetched
    rays_fetched = fetched[enter]
    return {
        "pixels": int(h * w),
        "rays_in_volume_box": int(in_box.sum()),
        "rays_in_occupied_box": int(enter.sum()),
        "samples_fetched": int(fetched.sum()),
        "samples_fetched_per_ray": {"mean": round(float(rays_fetched.mean()), 1) if enter.any() else 0.0,
                                    "p50": float(np.percentile(rays_fetched, 50)) if enter.any() else 0.0,
                                    "p95": float(np.percentile(rays_fetched, 95)) if enter.any() else 0.0,
                                    "max": int(rays_fetched.max()) if enter.any() else 0},
        "shaded_samples": int(shaded.sum()),
        "shaded_fraction_of_fetched": round(float(shaded.sum() / max(fetched.sum(), 1)), 3),
        "samples_leapt": int(leapt.sum()),
        "leapt_fraction_of_marched": round(float(leapt.sum() / max(marched.sum(), 1)), 3),
        "occupancy_lookups": int(lookups.sum()),
        "lookups_per_ray": round(float(lookups[enter].mean()), 2) if enter.any() else 0.0,
        "loop_iterations": int(iterations.sum()),
        "rays_ended_opaque_fraction": round(float(opaque[enter].mean()), 3) if enter.any() else 0.0,
        "samples_without_crop_or_leaping": int(clip_span.sum()),
        "samples_from_occupied_entry": int(occupied_span.sum()),
        "fetched_fraction_of_unskipped": round(float(fetched.sum() / max(clip_span.sum(), 1)), 3),
        "simd_vector_iterations": vector_iterations,
        "simd_efficiency": round(float(iterations.sum() / max(8 * vector_iterations, 1)), 3),
    }


def interleaved_frames(inst: Instrumented, key, series: dict, repeat) -> dict:
    """series: name -> make(i) -> RenderRequest.  Frame i of every series in turn (the same
    load for all), the camera turned a degree each; after a warm-up frame of each.  Returns
    name -> medians of wall / ray caster / stage ms and the per-frame ray caster times."""
    for make in series.values():
        inst.render(key, make(0))  # warm-up: programs, tables, the pre-lit volume
    runs = {name: [] for name in series}
    for i in range(1, repeat + 1):
        for name, make in series.items():
            inst.gl_ms.clear()
            inst.raycast_ms.clear()
            f, wall = inst.render(key, make(i))
            runs[name].append((wall, sum(inst.raycast_ms), sum(inst.gl_ms), f.timings_ms))
    out = {}
    for name, rows in runs.items():
        out[name] = {"wall_ms": round(statistics.median(r[0] for r in rows), 2),
                     "raycast_ms": round(statistics.median(r[1] for r in rows), 2),
                     "raycast_gl_query_ms": round(statistics.median(r[2] for r in rows), 3),
                     "stages_ms": {k: round(statistics.median(r[3][k] for r in rows), 2) for k in rows[0][3]},
                     "raycast_runs_ms": [round(r[1], 2) for r in rows]}
    return out


def paired(a: dict, b: dict) -> float:
    """Median over frames i of a_i / b_i (ray caster times of one interleaved run)."""
    return statistics.median(x / y for x, y in zip(a["raycast_runs_ms"], b["raycast_runs_ms"]))


def counted_frame(inst: Instrumented, key, req) -> dict:
    """The debug variant's counters for one frame; its picture must be the production one's.
    Both are drag frames (one pass each: a still view already averaged would cast nothing)."""
    req = dataclasses.replace(req, interactive=True)
    production = inst.r.render(key, req).rgba
    inst.counting = True
    try:
        counted, counted_ms = inst.render(key, req)
        counters = inst.counters(req.width, req.height)
    finally:
        inst.counting = False
    out = summarise_counters(counters)
    out["debug_frame_equals_production"] = bool(np.array_equal(counted.rgba, production))
    out["debug_frame_wall_ms"] = round(counted_ms, 1)
    return out


def frame_costs(inst: Instrumented, key, tf, size, repeat, bare_ns, best_ns) -> dict:
    """Every mode's production and no-skipping frames, an `emission` frame of the same TF and a
    transparent-TF frame, interleaved; then the counters and the derived costs per mode."""
    series = {"emission_same_tf": lambda i: request(tf, "emission", size, i),
              "emission_post_classified": lambda i: (request(tf, "emission", size, i), {"preintegrate": False}),
              "transparent_tf": lambda i: request(TRANSPARENT, "emission", size, i)}
    for mode in MODES:
        series[mode] = lambda i, m=mode: request(tf, m, size, i)
        series[f"{mode}_no_skipping"] = lambda i, m=mode: request(tf, m, size, i, skip_empty=False)
    timed = interleaved_frames(inst, key, series, repeat)
    fixed = timed["transparent_tf"]
    emission = timed["emission_same_tf"]
    out = {"emission_same_tf": emission, "transparent_tf": fixed,
           "emission_post_classified": timed["emission_post_classified"],
           "preintegration_table_share_of_emission": round(
               1 - 1 / paired(emission, timed["emission_post_classified"]), 3),
           "emission_counters": counted_frame(inst, key, request(tf, "emission", size, 0))}
    for mode in MODES:
        prod = timed[mode]
        c = counted_frame(inst, key, request(tf, mode, size, 0))
        work_ms = prod["raycast_ms"] - fixed["raycast_ms"]
        per_sample_ns = work_ms * 1e6 / max(c["samples_fetched"], 1)
        per_lane_slot_ns = work_ms * 1e6 / max(8 * c["simd_vector_iterations"], 1)
        out[mode] = {
            "production": prod, "no_skipping": timed[f"{mode}_no_skipping"], "counters": c,
            "derived": {
                "ray_setup_and_store_ms": fixed["raycast_ms"],
                "march_and_classify_ms": round(emission["raycast_ms"] - fixed["raycast_ms"], 2),
                "shading_and_light_ms": round(prod["raycast_ms"] - emission["raycast_ms"], 2),
                "shading_share_of_raycast": round(1 - 1 / paired(prod, emission), 3),
                "outside_raycast_ms": round(prod["wall_ms"] - prod["raycast_ms"], 2),
                "skipping_speedup": round(paired(timed[f"{mode}_no_skipping"], prod), 2),
                "ns_per_sample_fetched": round(per_sample_ns, 2),
                "ns_per_sample_over_bare_trilinear": round(per_sample_ns / bare_ns, 2),
                "ns_per_sample_over_best_bare_fetch": round(per_sample_ns / best_ns, 2),
                "ns_per_lane_slot": round(per_lane_slot_ns, 2),
                "ns_per_lane_slot_over_bare_trilinear": round(per_lane_slot_ns / bare_ns, 2),
            }}
    return out


def finer_occupancy(volume, tf, skip_block: int) -> dict:
    """How much of the occupied skip blocks' volume finer blocks would find empty (numpy, the
    renderer's block rule, without the table margin): a share of the volume, not of the samples
    fetched (see the module docstring)."""
    from voxlight.gpu.blocks import BlockTable

    occupied = BlockTable.build(volume.data, skip_block).occupancy(tf)
    out = {"skip_block": skip_block, "occupied_fraction": round(float(occupied.mean()), 3)}
    for b in (skip_block // 2, skip_block // 4):
        f = skip_block // b
        fine = BlockTable.build(volume.data, b).occupancy(tf)
        padded = np.zeros(tuple(n * f for n in occupied.shape), bool)
        padded[: fine.shape[0], : fine.shape[1], : fine.shape[2]] = fine
        sub = padded.reshape(occupied.shape[0], f, occupied.shape[1], f, occupied.shape[2], f).mean(axis=(1, 3, 5))
        out[f"empty_{b}_cubed_share_of_occupied_volume"] = round(float(1 - sub[occupied].mean()), 3)
    return out


def baseline_check(current: Instrumented, baseline: Instrumented, key, tf, size, repeat) -> dict:
    """Production frames of both shader sources, interleaved: paired ratio baseline / current."""
    out = {}
    for mode in MODES:
        for inst in (current, baseline):
            inst.render(key, request(tf, mode, size, 0))
        pairs = []
        for i in range(1, repeat + 1):
            ms = []
            for inst in (current, baseline):
                inst.raycast_ms.clear()
                inst.render(key, request(tf, mode, size, i))
                ms.append(sum(inst.raycast_ms))
            pairs.append(ms)
        out[mode] = {"current_raycast_ms": round(statistics.median(p[0] for p in pairs), 2),
                     "baseline_raycast_ms": round(statistics.median(p[1] for p in pairs), 2),
                     "paired_ratio_baseline_over_current": round(statistics.median(p[1] / p[0] for p in pairs), 3)}
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="256x256, 3 frames")
    p.add_argument("--size", type=int, default=None, help="image edge (default 512; 256 with --quick)")
    p.add_argument("--repeat", type=int, default=None, help="timed frames per figure (default 5; 3 with --quick)")
    p.add_argument("--baseline-shaders", type=Path, default=None, metavar="DIR",
                   help="a shaders/ folder to time the production frames against (interleaved)")
    p.add_argument("--out", default=None, help="result name (default frame_cost_cpu[_quick])")
    args = p.parse_args(argv)
    size = args.size or (256 if args.quick else 512)
    repeat = args.repeat or (3 if args.quick else 5)
    t0 = time.perf_counter()
    load = {"start": round(os.getloadavg()[0], 2)}

    renderer = Renderer(memory_budget_bytes=4 << 30)
    inst = Instrumented(renderer)
    tf = preset("CT-Bone")
    volume = ct_head()
    renderer.add_volume("head", volume)
    vgpu = renderer.gpu("head")
    bare = sampling_rate(renderer.ctx, renderer.programs, vgpu)
    bare_ns = 1e9 / bare["trilinear_samples_per_s"]
    ceiling = format_rates(renderer.ctx, renderer.programs, vgpu)
    best_ns = min(bare_ns, 1e9 / ceiling["best"]["samples_per_s"])  # the fastest bare fetch either measured
    t = time.perf_counter()
    for mode in MODES:
        renderer.render("head", dataclasses.replace(request(tf, mode, 64), converge=True))
    converge_s = time.perf_counter() - t
    result = {"benchmark": "frame_cost", "machine": machine(renderer.ctx), "image": f"{size}x{size}",
              "volume": "CT head 256x256x113, CT-Bone", "illumination_voxels": renderer.illumination_voxels,
              "bare_trilinear_samples_per_s": round(bare["trilinear_samples_per_s"]),
              "bare_ns_per_sample": round(bare_ns, 3), "ceiling": ceiling, "best_bare_ns_per_sample": round(best_ns, 3),
              "illumination_converge_s": round(converge_s, 1),
              }
    result["modes"] = frame_costs(inst, "head", tf, size, repeat, bare_ns, best_ns)
    result["finer_occupancy"] = finer_occupancy(volume, tf, int(vgpu.skip_blocks.block))
    for mode in MODES:
        print(mode, result["modes"][mode]["production"]["raycast_ms"], result["modes"][mode]["derived"],
              file=sys.stderr, flush=True)
    if args.baseline_shaders is not None:
        base_renderer = Renderer(memory_budget_bytes=4 << 30, ctx=renderer.ctx)
        base = Instrumented(base_renderer, shader_dir=args.baseline_shaders)
        base_renderer.add_volume("head", volume)
        for mode in MODES:
            base_renderer.render("head", dataclasses.replace(request(tf, mode, 64), converge=True))
        result["baseline_shaders"] = {"dir": str(args.baseline_shaders),
                                      **baseline_check(inst, base, "head", tf, size, max(repeat, 5))}
        base_renderer.close()
    renderer.close()
    load["end"] = round(os.getloadavg()[0], 2)
    result["load_average_1min"] = load
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    emit(result, args.out or ("frame_cost_cpu_quick" if args.quick else "frame_cost_cpu"))


if __name__ == "__main__":
    main()
