"""Illumination benchmark: pass timings, memory (block atlas vs dense) and
sample throughput as a fraction of the bare trilinear sampling rate of the
same context (bench/sampling_rate.py), for the CT head and CT-like 256^3 and
512^3 phantoms with the CT-Bone preset.  Writes
bench/results/illumination_<tag>.json and the convergence plot
docs/convergence.png (difference to converged vs step and vs time, CT head).

    python bench/illumination.py            # full run (~8 min on 2 llvmpipe cores)
    python bench/illumination.py --quick    # no 512^3, fewer directions

All timings wrap the dispatches in ctx.finish().  Sample throughput ("samples
per second", and its ratio to the bare trilinear rate) counts the cells the
passes evaluate, i.e. the atlas blocks' interior cells (Layout.stored_voxels;
the one-cell aprons are copied afterwards by shaders/illum_apron.comp, whose
time is included), times the nominal samples per ray (no early termination).  The CT head is refined to
convergence (one direction per step, difference-to-converged curves); on the
256^3 phantom 2 LAO / 1 scattering directions and on the 512^3 phantom one of
each are timed and convergence is extrapolated (marked "estimated").
Brute-force shadow references: up to 256^3 (CT head), 128^3 (256^3 phantom),
64^3 (512^3 phantom).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import ROOT, ct_head, emit, machine, synthetic_ct  # noqa: E402
from sampling_rate import sampling_rate  # noqa: E402

from voxlight.gpu.context import create_context  # noqa: E402
from voxlight.gpu.illumination import passes  # noqa: E402
from voxlight.gpu.illumination.cache import IlluminationCache  # noqa: E402
from voxlight.cache_keys import default_segment_mm, shadow_grid_dims  # noqa: E402
from voxlight.gpu.illumination.layout import atlas_layout, dense_layout  # noqa: E402
from voxlight.gpu.shaderlib import ProgramCache  # noqa: E402
from voxlight.gpu.volume_gpu import VolumeGPU  # noqa: E402
from voxlight.request import IlluminationParams  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

LIGHT = np.array([0.5, -0.6, 0.62])
LIGHT = LIGHT / np.linalg.norm(LIGHT)


def ms(t0: float) -> float:
    return round((time.perf_counter() - t0) * 1e3, 2)


def memory(ctx, vgpu, tf) -> dict:
    dense_cells = int(np.prod(vgpu.shape))
    occ = vgpu.blocks.occupancy(tf)
    out = {"blocks": int(occ.size), "non_empty_blocks": int(occ.sum()), "dense_cells": dense_cells}
    for name, budget in (("full", None), ("lod_1/8", dense_cells // 8)):
        lod = vgpu.blocks.levels_of_detail(tf, budget, spacing=vgpu.spacing)
        lay = atlas_layout(ctx, vgpu.blocks.block, lod, vgpu.shape, spacing=vgpu.spacing)
        strides = {"x".join(str(v) for v in g.stride): g.count for g in lay.groups}
        index = lay.nbytes
        out[name] = {
            "atlas_dims": list(lay.dims), "atlas_cells": lay.cells, "stored_voxels": lay.stored_voxels,
            "blocks_per_stride": strides, "index_and_targets_bytes": index,
            "lao_bytes": lay.cells * 2 + index, "lao_emission_bytes": lay.cells * 8 + index,
            "scatter_bytes": lay.cells * 2,
            "dense_lao_bytes": dense_cells * 2, "dense_lao_emission_bytes": dense_cells * 8,
            "atlas_over_dense": round((lay.cells * 2 + index) / (dense_cells * 2), 4),
        }
        lay.release()
    return out


def mean_exit_steps(vgpu, dims, light, step) -> float:
    """Mean of ceil(d / step) over a grid (d: distance to the box along the light)."""
    ext = np.asarray(vgpu.extent_mm, np.float64)
    axes = [(np.arange(n) + 0.5) / n for n in dims]
    d = np.full(tuple(reversed(dims)), np.inf)
    for i in range(3):
        if abs(light[i]) < 1e-12:
            continue
        p = axes[i]
        s = ((1 - p) if light[i] > 0 else -p) * ext[i] / light[i]
        shape = [1, 1, 1]
        shape[2 - i] = len(p)
        d = np.minimum(d, s.reshape(shape))
    return float(np.mean(np.maximum(1, np.ceil(d / step))))


def shadow_bench(ctx, programs, vgpu, tf, sizes, brute_max, seg_lengths, step, rate) -> dict:
    out = {}
    default_l = default_segment_mm(vgpu.extent_mm, step)
    for size in sizes:
        dims = shadow_grid_dims(vgpu.shape, vgpu.extent_mm, size)
        grid = dense_layout(ctx, dims)
        seg_tex = grid.texture(ctx, 1, "f4")
        sh = grid.texture(ctx, 1, "f2")
        brute = None
        n = int(np.prod(dims))
        row = {"dims": list(dims), "segment_mm_default": round(default_l, 3)}
        if size <= brute_max:
            br = grid.texture(ctx, 1, "f2")
            passes.shadow_brute(programs, vgpu, tf, grid, br, LIGHT, step)  # warm-up/compile
            ctx.finish()
            t0 = time.perf_counter()
            passes.shadow_brute(programs, vgpu, tf, grid, br, LIGHT, step)
            ctx.finish()
            row["brute_ms"] = ms(t0)
            samples = n * mean_exit_steps(vgpu, dims, LIGHT, step)
            row["brute_samples_per_s"] = samples / (row["brute_ms"] / 1e3)
            row["brute_fraction_of_trilinear"] = round(row["brute_samples_per_s"] / rate, 3)
            brute = passes.read_field(br)
            br.release()
        lengths = seg_lengths if (size == 128 and brute is not None) else [default_l]
        row["piecewise"] = []
        for l in lengths:
            passes.shadow_segments(programs, vgpu, tf, grid, seg_tex, LIGHT, l, step)
            ctx.finish()
            t0 = time.perf_counter()
            passes.shadow_segments(programs, vgpu, tf, grid, seg_tex, LIGHT, l, step)
            ctx.finish()
            t_local = ms(t0)
            t0 = time.perf_counter()
            passes.shadow_composite(programs, vgpu, grid, seg_tex, sh, LIGHT, l)
            ctx.finish()
            t_global = ms(t0)
            seg_samples = n * math.ceil(l / step)  # upper bound (segments near the exit are clipped)
            fetches = n * mean_exit_steps(vgpu, dims, LIGHT, l)
            entry = {"segment_mm": round(l, 3), "local_ms": t_local, "global_ms": t_global,
                     "total_ms": round(t_local + t_global, 2),
                     "local_samples_per_s": seg_samples / (t_local / 1e3),
                     "local_fraction_of_trilinear": round(seg_samples / (t_local / 1e3) / rate, 3),
                     "global_fetches_per_s": fetches / (t_global / 1e3),
                     "global_fraction_of_trilinear": round(fetches / (t_global / 1e3) / rate, 3)}
            if brute is not None:
                err = np.abs(passes.read_field(sh) - brute)
                entry.update(max_abs_error=round(float(err.max()), 4), mean_abs_error=round(float(err.mean()), 5),
                             speedup_vs_brute=round(row["brute_ms"] / (t_local + t_global), 2))
            row["piecewise"].append(entry)
        # the slice sweep (the cache's default): one fetch of the slice before and the extinction
        # along one slice's path per cell
        passes.shadow_sweep(programs, vgpu, tf, grid, sh, LIGHT, step)
        ctx.finish()
        t0 = time.perf_counter()
        passes.shadow_sweep(programs, vgpu, tf, grid, sh, LIGHT, step)
        ctx.finish()
        entry = {"total_ms": ms(t0)}
        if brute is not None:
            err = np.abs(passes.read_field(sh) - brute)
            entry.update(max_abs_error=round(float(err.max()), 4), mean_abs_error=round(float(err.mean()), 5),
                         speedup_vs_brute=round(row["brute_ms"] / entry["total_ms"], 2))
        row["sweep"] = entry
        for o in (seg_tex, sh, grid):
            o.release()
        out[str(size)] = row
    return out


def illumination_bench(ctx, programs, name, volume, tf, args, rate, measure, brute_max) -> dict:
    """measure: None = refine to convergence (with readbacks for the curves), or (LAO, scattering)
    directions to time, convergence then extrapolated."""
    full_convergence = measure is None
    t0 = time.perf_counter()
    vgpu = VolumeGPU(ctx, volume)
    vgpu.tf_textures(tf)
    res = {"shape": list(vgpu.shape), "spacing_mm": [float(s) for s in vgpu.spacing], "upload_ms": ms(t0)}
    res["memory"] = memory(ctx, vgpu, tf)
    step = float(np.min(vgpu.spacing))
    k, m = (args.lao_directions, args.scatter_directions) if full_convergence else measure
    params = IlluminationParams(lao_directions=args.lao_directions, scatter_directions=args.scatter_directions,
                                shadow_size=64)
    cache = IlluminationCache(ctx, programs, 8 << 30, lao_directions_per_step=1, scatter_directions_per_step=1)
    # compile everything once on a tiny run so the first timed step is not a compile
    st = cache.state(vgpu, tf, params, LIGHT, frozenset({"lao", "scatter"}))
    lp = st._lao.params
    nsamples = passes.ray_samples(lp["radius_mm"] - lp["offset_mm"], lp["step_mm"])  # LAO rays start offset_mm out
    sc_nsamples = passes.ray_samples(st._scatter.radius_mm, st._scatter.step_mm)
    # The passes evaluate the atlas blocks' interior cells only (their aprons are copied by
    # shaders/illum_apron.comp, whose time is in the step timings): the throughput counts those.
    cells = st.layout.stored_voxels
    lao_curve, sc_curve = [], []
    lao_t = sc_t = 0.0
    frames_lao, frames_sc = [], []
    steps = max(k, m)
    for i in range(steps):
        st.refine()
        comp = st.last_timings_ms
        if "lao" in comp:
            lao_t += comp["lao"]
            lao_curve.append([i + 1, round(lao_t, 1)])
            if full_convergence:
                frames_lao.append(passes.read_field(st.lao_texture))
        if "scatter" in comp:
            sc_t += comp["scatter"]
            sc_curve.append([i + 1, round(sc_t, 1)])
            if full_convergence:
                frames_sc.append(passes.read_field(st.scatter_texture))
        if "shadow_sweep" in comp:
            res["shadow64_in_cache_ms"] = {"sweep": round(comp["shadow_sweep"], 2)}
    lao_ms = lao_curve[0][1]
    per_dir = [b[1] - a[1] for a, b in zip([[0, 0.0]] + lao_curve[:-1], lao_curve)]
    per_dir_ms = float(np.median(per_dir))
    lao_samples = cells * nsamples
    res["lao"] = {
        "directions": args.lao_directions, "radius_mm": lp["radius_mm"], "offset_mm": lp["offset_mm"],
        "samples_per_ray": nsamples, "atlas_cells": st.layout.cells, "computed_cells": cells,
        "samples_counted": "computed (interior) cells x samples per ray, no early termination; "
                           "time includes the apron copy",
        "ms_per_direction": round(per_dir_ms, 2), "first_direction_ms": round(lao_ms, 2),
        "ms_per_step_4_directions": round(4 * per_dir_ms, 2),
        "ms_to_convergence": round(lao_t, 1) if full_convergence else round(per_dir_ms * args.lao_directions, 1),
        "convergence_estimated": not full_convergence,
        "samples_per_s": lao_samples / (per_dir_ms / 1e3),
        "fraction_of_trilinear": round(lao_samples / (per_dir_ms / 1e3) / rate["trilinear_samples_per_s"], 3),
        "fraction_of_tf_sampling": round(lao_samples / (per_dir_ms / 1e3) / rate["tf_samples_per_s"], 3),
    }
    sc_dir = [b[1] - a[1] for a, b in zip([[0, 0.0]] + sc_curve[:-1], sc_curve)]
    sc_ms = float(np.median(sc_dir))
    sc_samples = cells * (sc_nsamples + 1)
    res["scatter"] = {
        "directions": args.scatter_directions, "ms_per_step": round(sc_ms, 2),
        "samples_counted": "computed (interior) cells x (samples per ray + 1 shadow fetch); "
                           "time includes the apron copy",
        "ms_to_convergence": round(sc_t, 1) if full_convergence else round(sc_ms * args.scatter_directions, 1),
        "convergence_estimated": not full_convergence,
        "samples_per_s": sc_samples / (sc_ms / 1e3),
        "fraction_of_trilinear": round(sc_samples / (sc_ms / 1e3) / rate["trilinear_samples_per_s"], 3),
    }
    if full_convergence:
        def curve(frames, times):
            final = frames[-1]
            return [{"step": s, "ms": t, "mean_abs_diff": float(np.abs(f - final).mean()),
                     "max_abs_diff": float(np.abs(f - final).max())} for (s, t), f in zip(times, frames)]
        res["convergence"] = {"lao": curve(frames_lao, lao_curve), "scatter": curve(frames_sc, sc_curve)}
    cache.clear()
    sizes = (32, 64, 128, 256)
    res["shadow"] = shadow_bench(ctx, programs, vgpu, tf, sizes, brute_max, args.segment_lengths, step,
                                 rate["trilinear_samples_per_s"])
    vgpu.release()
    ctx.gc()
    return res


def plot(convergence: dict, path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for name, label in (("lao", "LAO (1 direction/step)"), ("scatter", "scattering (1 direction/step)")):
        c = convergence[name]
        steps = [r["step"] for r in c][:-1]
        diff = [r["mean_abs_diff"] for r in c][:-1]
        times = [r["ms"] / 1e3 for r in c][:-1]
        axes[0].semilogy(steps, diff, "o-", ms=3, label=label)
        axes[1].semilogy(times, diff, "o-", ms=3, label=label)
    axes[0].set_xlabel("refinement step")
    axes[1].set_xlabel("cumulative pass time (s)")
    for ax in axes:
        ax.set_ylabel("mean |value - converged|")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip 512^3; 16 LAO / 8 scattering directions")
    ap.add_argument("--lao-directions", type=int, default=32)
    ap.add_argument("--scatter-directions", type=int, default=16)
    ap.add_argument("--brute-max", type=int, default=256, help="largest shadow size with a brute-force reference")
    ap.add_argument("--segment-lengths", type=float, nargs="+", default=[2.0, 4.0, 8.0, 16.0, 32.0])
    ap.add_argument("--tag", default="cpu")
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    if args.quick:
        args.lao_directions = min(args.lao_directions, 16)
        args.scatter_directions = min(args.scatter_directions, 8)
        args.brute_max = min(args.brute_max, 128)
    t_all = time.perf_counter()
    ctx = create_context()
    programs = ProgramCache(ctx)
    tf = preset("CT-Bone")
    head = ct_head()
    from voxlight.gpu.volume_gpu import VolumeGPU as _V
    vg = _V(ctx, head)
    rate = sampling_rate(ctx, programs, vg, tf)
    vg.release()
    result = {"machine": machine(ctx), "tf": "CT-Bone", "light_dir": LIGHT.round(4).tolist(),
              "sampling_rate": rate, "volumes": {}}
    cases = [("ct_head", lambda: head, None, args.brute_max),
             ("synthetic_256", lambda: synthetic_ct(256), (2, 1), min(128, args.brute_max))]
    if not args.quick:
        cases.append(("synthetic_512", lambda: synthetic_ct(512), (1, 1), 64))
    for name, make, measure, brute_max in cases:
        t0 = time.perf_counter()
        print(f"[illumination bench] {name} ...", file=sys.stderr, flush=True)
        result["volumes"][name] = illumination_bench(ctx, programs, name, make(), tf, args, rate, measure,
                                                     brute_max)
        result["volumes"][name]["bench_wall_s"] = round(time.perf_counter() - t0, 1)
    assert ctx.error == "GL_NO_ERROR", ctx.error
    result["wall_s"] = round(time.perf_counter() - t_all, 1)
    result["args"] = {k: v for k, v in vars(args).items()}
    if not args.no_plot:
        plot(result["volumes"]["ct_head"]["convergence"],
             ROOT / "docs" / ("convergence_quick.png" if args.quick else "convergence.png"),
             f"CT head (256x256x113), CT-Bone: difference to converged ({result['machine'].get('gl_renderer')})")
    programs.release()
    emit(result, f"illumination_{args.tag}{'_quick' if args.quick else ''}")


if __name__ == "__main__":
    main()
