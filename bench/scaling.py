"""Scaling of frame time, illumination time and GPU memory with volume size
(128^3 ... 512^3 and the poster's lion-sized 512x512x1100), shadow-volume
size, output size and the fraction of non-empty blocks.  Plots (matplotlib)
go to docs/scaling.png, JSON to bench/results/scaling_cpu.json.

    .venv/bin/python bench/scaling.py [--quick]   # --quick: up to 256^3, fewer points

Every figure is the median of a few frames after a warm-up, measured in this
one run on the renderer the context reports (Mesa llvmpipe here).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, emit, machine, synthetic_ct, timed  # noqa: E402

from voxlight.camera import Camera  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import IlluminationParams, RenderRequest  # noqa: E402
from voxlight.transfer import TransferFunction, preset  # noqa: E402
from voxlight.volume import Volume  # noqa: E402


def lion_sized(nz: int = 1100, n: int = 512) -> Volume:
    """A 512x512x1100 CT-like volume: the 512^3 phantom stretched along z."""
    base = synthetic_ct(n)
    idx = np.minimum((np.arange(nz) * n) // nz, n - 1)
    return Volume(np.ascontiguousarray(base.data[idx]), base.spacing, "CT", name="lion-sized")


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
        return RenderRequest(tf=tf, mode="global", width=64, height=64, light_azimuth=az,
                             illumination=IlluminationParams(shadow_size=shadow_size), refine_steps=1)
    r.render(key, req(light_az + 90.0))
    return r.render(key, req(light_az)).timings_ms["illumination"]


def lao_step_ms(r, key, tf):
    params = IlluminationParams(lao_directions=32)
    r.render(key, RenderRequest(tf=tf, mode="lao", width=32, height=32, illumination=params, refine_steps=1))
    t = time.perf_counter()
    r.render(key, RenderRequest(tf=tf, mode="lao", width=32, height=32, illumination=params, refine_steps=1))
    return (time.perf_counter() - t) * 1e3  # one refinement step (4 directions) + a tiny frame


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    args = p.parse_args(argv)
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


def plot(out, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 8))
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


if __name__ == "__main__":
    main()
