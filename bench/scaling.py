"""Scaling of frame time, illumination time and GPU memory with volume size
(128^3 ... 512^3 and the poster's lion-sized 512x512x1100), shadow-volume
size, output size and the fraction of non-empty blocks.  Plots (matplotlib)
go to docs/scaling.png, JSON to bench/results/scaling_cpu.json.

    .venv/bin/python bench/scaling.py [--quick]   # --quick: up to 256^3, fewer points
    .venv/bin/python bench/scaling.py --large [--largest 2000]
    .venv/bin/python bench/scaling.py --service 1100   # through `voxlight serve`: issue 20's table

--large (issue 20): from 64^3 to 512x512x2000, the benchmark's phantom (cubes, then the 512^3
one stretched along z) and the CT head of ../shared/data upsampled to 512x512 x 1100 and 2000,
each opened as the service opens it (default renderer settings, 250 ms refinement budget a
frame, 50 ms idle slices): time to the first frame, to the stored level, a cached camera frame,
converged scattering and its cached camera frame, GPU bytes and the process's RSS;
JSON to bench/results/scaling_large_cpu.json, and docs/scaling.png is redrawn with it (its other
panels from scaling_cpu.json).  The largest sizes hold about 3 GiB at once.

Every figure is the median of a few frames after a warm-up, measured in this
one run on the renderer the context reports (Mesa llvmpipe here).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, ServiceProcess, ct_head, emit, machine, synthetic_ct, timed  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import IlluminationParams, RefinePolicy, RenderRequest  # noqa: E402
from voxlight.transfer import TransferFunction, preset  # noqa: E402
from voxlight.volume import Volume  # noqa: E402


def lion_sized(nz: int = 1100, n: int = 512, base: Volume | None = None) -> Volume:
    """A 512x512x1100 CT-like volume: the 512^3 phantom stretched along z."""
    base = base or synthetic_ct(n)
    idx = np.minimum((np.arange(nz) * n) // nz, n - 1)
    return Volume(np.ascontiguousarray(base.data[idx]), base.spacing, "CT", name="lion-sized")


def head_upsampled(nz: int, n: int = 512) -> Volume:
    """The CT head (256x256x113, 1 x 1 x 2 mm) upsampled to n x n x nz over the same box: linear
    along z, nearest in-plane (a slice at a time: no float copy of the whole volume)."""
    head = ct_head()
    d = head.data
    nz0, ny0, nx0 = d.shape
    out = np.empty((nz, n, n), np.int16)
    zs = np.clip((np.arange(nz) + 0.5) * nz0 / nz - 0.5, 0, nz0 - 1)
    yi = np.minimum((np.arange(n) * ny0) // n, ny0 - 1)
    xi = np.minimum((np.arange(n) * nx0) // n, nx0 - 1)
    for z, at in enumerate(zs):
        z0 = int(at)
        z1, f = min(z0 + 1, nz0 - 1), float(at - z0)
        out[z] = np.rint((1 - f) * d[z0][yi][:, xi] + f * d[z1][yi][:, xi])
    sx, sy, sz = head.spacing
    return Volume(out, (sx * nx0 / n, sy * ny0 / n, sz * nz0 / nz), "CT", name=f"CT head {n}x{n}x{nz}")


def frame_time(r, key, tf, mode="diffuse", size=512, repeat=3, **kw):
    n = [0]

    def one():
        n[0] += 1
        r.render(key, RenderRequest(tf=tf, mode=mode, width=size, height=size, seed=n[0], refine_steps=0,
                                    camera=Camera(azimuth=20 + 3 * n[0], elevation=10, fit="volume"), **kw))
    return timed(one, repeat=repeat)["median_ms"]


def shadow_build_ms(r, key, tf, shadow_size, light_az):
    """Refinement time of the first frame after a light change in `global` mode (the shadow
    volume's build).  A frame at another light first builds what a light change keeps (the
    TF's pre-classified extinction volume, the layouts), so only the light change is timed."""
    def req(az):
        return RenderRequest(tf=tf, mode="global", width=64, height=64, light=Light(az),
                             illumination=IlluminationParams(shadow_size=shadow_size), refine_steps=1)
    r.render(key, req(light_az + 90.0))
    return r.render(key, req(light_az)).timings_ms["illumination"]


def lao_step_ms(r, key, tf):
    params = IlluminationParams(lao_directions=32)
    r.render(key, RenderRequest(tf=tf, mode="lao", width=32, height=32, illumination=params, refine_steps=1))
    t = time.perf_counter()
    r.render(key, RenderRequest(tf=tf, mode="lao", width=32, height=32, illumination=params, refine_steps=1))
    return (time.perf_counter() - t) * 1e3  # one refinement step (4 directions) + a tiny frame


FRAME_BUDGET_MS = 250.0  # the service's VOXLIGHT_FRAME_BUDGET_MS and VOXLIGHT_IDLE_BUDGET_MS
IDLE_BUDGET_MS = 50.0


def rss_mb() -> float:
    """This process's resident memory now (MB)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def large_row(r, volume, source: str) -> dict:
    """One volume opened as the service opens it (see the module docstring)."""
    tf = preset("CT-Bone")
    n = [0]
    step = RefinePolicy(step_ms=FRAME_BUDGET_MS)  # the service's step budget (VOXLIGHT_FRAME_BUDGET_MS)

    def req(mode, **kw):
        n[0] += 1
        return RenderRequest(tf=tf, mode=mode, width=512, height=512, seed=n[0],
                             camera=Camera(azimuth=20 + 7 * n[0], elevation=10), **kw)

    row = {"source": source, "shape": list(volume.shape), "voxels": int(np.prod(volume.shape)),
           "volume_mb": round(volume.data.nbytes / 2**20, 1), "rss_before_mb": round(rss_mb(), 1)}
    t = time.perf_counter()
    r.add_volume("v", volume)
    first = r.render("v", req("diffuse"), step)
    row["first_frame_s"] = round(time.perf_counter() - t, 2)
    row["first_level"] = list(r.gpu("v").shape)
    row["first_frame_timings_ms"] = {k: round(v, 1) for k, v in first.timings_ms.items()}
    t = time.perf_counter()
    slices = 0
    while r._volumes["v"].pending is not None:  # idle time uploads the stored level
        r.refine_idle(IDLE_BUDGET_MS)
        slices += 1
    row["stored_level_s"] = round(time.perf_counter() - t, 2)
    row["stored_level"] = list(r.gpu("v").shape)
    row["stored_level_idle_slices"] = slices
    t = time.perf_counter()
    r.render("v", req("diffuse"), step)  # the stored level's first frame: its gradient around what the TF shows
    row["stored_first_frame_s"] = round(time.perf_counter() - t, 2)
    row["camera_frame_ms"] = timed(lambda: r.render("v", req("diffuse", interactive=True), step), repeat=3)["median_ms"]
    t = time.perf_counter()
    conv = r.render("v", req("scattering", converge=True))
    row["scattering_converged_s"] = round(time.perf_counter() - t, 2)
    row["scattering_converged_timings_ms"] = {k: round(v, 1) for k, v in conv.timings_ms.items()}
    row["scattering_camera_frame_ms"] = timed(lambda: r.render("v", req("scattering", interactive=True), step),
                                              repeat=2)["median_ms"]
    row["gpu_bytes"] = r.stats()["gpu_bytes"]
    row["rss_mb"] = round(rss_mb(), 1)
    print(row, file=sys.stderr, flush=True)
    r.remove_volume("v")
    gc.collect()
    return row


def large(largest: int) -> dict:
    r = Renderer()  # the service's defaults: the 2 GiB budget, the LOD budget of this rasteriser
    out = {"benchmark": "scaling_large", "machine": machine(r.ctx), "memory_budget": r.memory_budget,
           "load_before": os.getloadavg(), "rows": []}
    r.add_volume("warm", synthetic_ct(64))  # shaders compiled before the first row is timed
    for mode in ("diffuse", "scattering"):
        r.render("warm", RenderRequest(tf=preset("CT-Bone"), mode=mode, width=64, height=64, converge=True))
    r.remove_volume("warm")
    for size in (64, 128, 256, 512):
        out["rows"].append(large_row(r, synthetic_ct(size), "phantom"))
    base = synthetic_ct(512)
    for nz in (1100, largest):
        volume = lion_sized(nz, base=base)
        out["rows"].append(large_row(r, volume, "phantom"))
        del volume
    del base
    gc.collect()
    for nz in (113, 1100, largest):
        volume = ct_head() if nz == 113 else head_upsampled(nz)
        out["rows"].append(large_row(r, volume, "CT head"))
        del volume
        gc.collect()
    out["load_after"] = os.getloadavg()
    r.close()
    return out


def process_rss_mb(pid: int) -> float:
    """A process's resident memory now (MB)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def service_open(nz: int) -> dict:
    """The CT head upsampled to 512x512x<nz> opened through `voxlight serve` with its defaults, as
    issue 20's table measured it: the upload (an uncompressed NIfTI), the first `diffuse` frame
    512², `converge=true` (the stored level in, then the averaged passes), camera frames, the first
    `scattering` frame, `converge=true` and a cached camera frame; RSS of both processes."""
    import tempfile

    import httpx
    import nibabel as nib

    from http_latency import upload

    out = {"benchmark": "scaling_service", "shape": [512, 512, nz], "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="voxlight-large-") as tmp:
        volume = head_upsampled(nz)
        path = Path(tmp) / "head.nii"  # LPS data, RAS affine: the loader brings it back unchanged
        affine = np.diag([-volume.spacing[0], -volume.spacing[1], volume.spacing[2], 1.0])
        nib.save(nib.Nifti1Image(np.ascontiguousarray(volume.data.transpose(2, 1, 0)), affine), str(path))
        out["file_mb"] = round(path.stat().st_size / 2**20, 1)
        del volume
        gc.collect()
        with ServiceProcess(Path(tmp) / "data") as server, httpx.Client(base_url=server.url, timeout=900) as c:
            t = time.perf_counter()
            vid = upload(server.url, path, timeout=900)
            out["upload_s"] = round(time.perf_counter() - t, 2)

            def frame(mode, azimuth=30.0, **extra):
                q = {"mode": mode, "preset": "CT-Bone", "width": 512, "height": 512, "azimuth": azimuth,
                     "elevation": 10, **{k: str(v).lower() if isinstance(v, bool) else v for k, v in extra.items()}}
                t = time.perf_counter()
                r = c.get(f"/volumes/{vid}/render", params=q)
                r.raise_for_status()
                return round(time.perf_counter() - t, 2), r.headers.get("server-timing", "")

            out["first_diffuse_frame_s"], out["first_diffuse_timing"] = frame("diffuse")
            out["diffuse_converged_s"], _ = frame("diffuse", converge=True)
            cameras = [frame("diffuse", 40.0 + 5 * k, interactive=True) for k in range(3)]
            out["diffuse_camera_frames_s"] = [s for s, _ in cameras]
            out["diffuse_camera_timing"] = cameras[-1][1]
            out["first_scattering_frame_s"], out["first_scattering_timing"] = frame("scattering")
            out["scattering_converged_s"], out["scattering_converged_timing"] = frame("scattering", converge=True)
            cameras = [frame("scattering", 60.0 + 5 * k, interactive=True) for k in range(3)]
            out["scattering_camera_frames_s"] = [s for s, _ in cameras]
            out["scattering_camera_timing"] = cameras[-1][1]
            children = [pid for task in Path(f"/proc/{server.proc.pid}/task").iterdir()  # any thread's
                        for pid in (task / "children").read_text().split()]
            out["service_rss_mb"] = round(process_rss_mb(server.proc.pid), 1)
            out["render_process_rss_mb"] = [round(process_rss_mb(int(pid)), 1) for pid in children]
    out["load_after"] = os.getloadavg()
    print(out, file=sys.stderr, flush=True)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--large", action="store_true", help="the issue-20 sweep to 512x512x2000 (see above)")
    p.add_argument("--largest", type=int, default=2000, help="slices of the largest --large volumes")
    p.add_argument("--service", type=int, metavar="SLICES",
                   help="open the CT head upsampled to 512x512xSLICES through voxlight serve (issue 20's table)")
    args = p.parse_args(argv)
    if args.service:
        emit(service_open(args.service), f"scaling_service_{args.service}_cpu")
        return
    if args.large:
        out = large(args.largest)
        emit(out, "scaling_large_cpu")
        previous = ROOT / "bench" / "results" / "scaling_cpu.json"
        plot(json.loads(previous.read_text()), ROOT / "docs" / "scaling.png", out)
        return
    tf = preset("CT-Bone")
    r = Renderer(memory_budget_bytes=16 << 30)
    out = {"benchmark": "scaling", "machine": machine(r.ctx), "illumination_voxels": r.illumination_voxels}

    # --- volume size -----------------------------------------------------
    sizes = [128, 192, 256] if args.quick else [128, 256, 384, 512]
    def size_row(volume, repeat=3):
        r.add_volume("v", volume)
        row = {"shape": list(volume.shape), "voxels": int(np.prod(volume.shape)),
               "diffuse_frame_ms": frame_time(r, "v", tf, repeat=repeat),
               "shadow_64_ms": round(shadow_build_ms(r, "v", tf, 64, 10.0), 1),
               "lao_step_ms": round(lao_step_ms(r, "v", tf), 1),
               "gpu_bytes": r.stats()["gpu_bytes"]}
        print(row, file=sys.stderr, flush=True)
        r.remove_volume("v")
        return row

    rows = [size_row(synthetic_ct(n)) for n in sizes]
    if not args.quick:
        rows.append(size_row(lion_sized(), repeat=2))
    out["volume_size"] = rows

    # --- shadow size, output size, non-empty fraction on 256^3 ------------
    r.add_volume("v", synthetic_ct(192 if args.quick else 256))
    out["shadow_size"] = [{"shadow_size": s, "build_ms": round(shadow_build_ms(r, "v", tf, s, 20.0 + s), 1)}
                          for s in ((32, 64, 128) if args.quick else (32, 64, 128, 256))]
    out["output_size"] = [{"size": s, "diffuse_frame_ms": frame_time(r, "v", tf, size=s)}
                          for s in ((128, 256, 512) if args.quick else (128, 256, 512, 768, 1024))]
    fractions = []
    vgpu = r.gpu("v")
    for threshold in (-900, -300, 100, 400, 900, 1400):
        # A step TF: everything above `threshold` is visible, so the occupied
        # fraction falls as the threshold rises.
        step_tf = TransferFunction([[-1024, 1, 1, 1, 0], [threshold, 1, 1, 1, 0],
                                    [threshold + 50, 0.9, 0.8, 0.7, 0.05], [3071, 1, 1, 1, 0.05]])
        occ = vgpu.tf_textures(step_tf)[3]
        fractions.append({"threshold_hu": threshold, "occupied_fraction": round(float(occ.mean()), 4),
                          "emission_frame_ms": frame_time(r, "v", step_tf, mode="emission"),
                          "emission_frame_noskip_ms": frame_time(r, "v", step_tf, mode="emission",
                                                                 skip_empty=False)})
        print(fractions[-1], file=sys.stderr, flush=True)
    out["occupancy"] = fractions
    r.close()
    emit(out, "scaling_cpu_quick" if args.quick else "scaling_cpu")
    plot(out, ROOT / "docs" / ("scaling_quick.png" if args.quick else "scaling.png"))


def plot(out, path, large_out=None):
    """docs/scaling.png: the --large sweep's time and memory against size (when given) and the
    size, shadow, output and occupancy panels of the default run."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(3 if large_out else 2, 2, figsize=(11, 12 if large_out else 8))
    if large_out:
        plot_large(ax[2, 0], ax[2, 1], large_out)
    vs = out["volume_size"]
    mvox = [v["voxels"] / 1e6 for v in vs]
    a = ax[0, 0]
    a.plot(mvox, [v["diffuse_frame_ms"] for v in vs], "o-", label="diffuse frame 512²")
    a.plot(mvox, [v["shadow_64_ms"] for v in vs], "s-", label="shadow volume 64³ (light change)")
    a.plot(mvox, [v["lao_step_ms"] for v in vs], "^-", label="LAO step (4 directions)")
    a.set_xlabel("volume size (M voxels)"); a.set_ylabel("ms"); a.set_title("time vs volume size")
    a.legend(fontsize=8); a.grid(alpha=0.3)
    a2 = a.twinx()
    a2.plot(mvox, [v["gpu_bytes"] / 2**20 for v in vs], "k:", label="GPU MiB")
    a2.set_ylabel("GPU memory (MiB, dotted)")
    a = ax[0, 1]
    ss = out["shadow_size"]
    a.plot([s["shadow_size"] for s in ss], [s["build_ms"] for s in ss], "o-")
    a.set_xscale("log", base=2); a.set_yscale("log")
    a.set_xlabel("shadow volume edge (voxels)"); a.set_ylabel("ms"); a.set_title("shadow build vs shadow size")
    a.grid(alpha=0.3)
    a = ax[1, 0]
    os_ = out["output_size"]
    a.plot([(s["size"] ** 2) / 1e6 for s in os_], [s["diffuse_frame_ms"] for s in os_], "o-")
    a.set_xlabel("output pixels (M)"); a.set_ylabel("ms"); a.set_title("diffuse frame vs output size")
    a.grid(alpha=0.3)
    a = ax[1, 1]
    occ = out["occupancy"]
    a.plot([o["occupied_fraction"] for o in occ], [o["emission_frame_ms"] for o in occ], "o-", label="skipping")
    a.plot([o["occupied_fraction"] for o in occ], [o["emission_frame_noskip_ms"] for o in occ], "s--",
           label="no skipping")
    a.set_xlabel("non-empty block fraction"); a.set_ylabel("ms"); a.set_title("frame vs non-empty fraction")
    a.legend(fontsize=8); a.grid(alpha=0.3)
    fig.suptitle(f"voxlight scaling on {out['machine'].get('gl_renderer')}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)


def plot_large(a, b, out) -> None:
    """The --large sweep: seconds (log) and memory against M voxels, one line a source."""
    for source, marker in (("phantom", "o"), ("CT head", "s")):
        rows = [row for row in out["rows"] if row["source"] == source]
        mvox = [row["voxels"] / 1e6 for row in rows]
        for key, label, style in (("first_frame_s", "first frame", "-"),
                                  ("camera_frame_ms", "cached camera frame", "--"),
                                  ("scattering_converged_s", "converged scattering", ":")):
            scale = 1e-3 if key.endswith("_ms") else 1.0
            a.plot(mvox, [row[key] * scale for row in rows], marker=marker, linestyle=style,
                   label=f"{label} ({source})")
        b.plot(mvox, [row["gpu_bytes"] / 2**20 for row in rows], marker=marker, label=f"GPU MiB ({source})")
        b.plot(mvox, [row["rss_mb"] for row in rows], marker=marker, linestyle="--", label=f"RSS MB ({source})")
    budget = out["memory_budget"] / 2**20
    b.axhline(budget, color="k", linewidth=0.8, label="GPU memory budget")
    for axis, title, unit in ((a, "issue 20: time vs volume size (512², 250 ms budget)", "s"),
                              (b, "issue 20: memory vs volume size", "MiB / MB")):
        axis.set_xscale("log")
        axis.set_xlabel("volume size (M voxels)")
        axis.set_ylabel(unit)
        axis.set_title(title, fontsize=10)
        axis.grid(alpha=0.3)
        axis.legend(fontsize=7)
    a.set_yscale("log")


if __name__ == "__main__":
    main()
