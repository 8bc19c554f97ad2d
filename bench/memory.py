"""GPU memory per volume and per cached illumination state: the sizing figures of
deploy/README.md ("Operations"), from the renderer's own byte counts (the
`gpu_bytes` of /stats).

    .venv/bin/python bench/memory.py [--full-resolution] [--sizes 256 512]

For each volume: the bytes of the volume alone (first `diffuse` frame: value
texture, block tables, gradient), then what each converged illumination state
adds (CT-Bone, default parameters): its entry in the illumination cache, and
everything it added to gpu_bytes (with the TF's pre-classified extinction
volume, built once per TF, and the pre-lit volume a converged state bakes).  By default the renderer runs as the service does on this machine (the
llvmpipe level-of-detail budget); --full-resolution lifts the budget, as on a GPU.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import CT_HEAD, ct_head, emit, machine, synthetic_ct  # noqa: E402

from voxlight.camera import Camera  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

MiB = 1 << 20
MODES = ("lao", "global", "scattering")  # lao_diffuse shares lao's state


def sizes(renderer: Renderer, key: str, volume) -> dict:
    tf = preset("CT-Bone")
    base = renderer.gpu_bytes()
    renderer.add_volume(key, volume)

    def frame(mode: str) -> None:
        renderer.render(key, RenderRequest(tf=tf, mode=mode, width=256, height=256, converge=True,
                                           camera=Camera(azimuth=30, elevation=10)))

    frame("diffuse")
    out = {"shape": list(volume.shape), "voxels_M": round(volume.data.size / 1e6, 2),
           "volume_MiB": round((renderer.gpu_bytes() - base) / MiB, 1), "states_MiB": {}}
    for mode in MODES:
        before_cache = renderer.stats()["cache"].get("bytes", 0)
        before = renderer.gpu_bytes()
        frame(mode)
        out["states_MiB"][mode] = {  # the cached state alone, and all the state added to gpu_bytes
            "illumination_cache": round((renderer.stats()["cache"]["bytes"] - before_cache) / MiB, 1),
            "gpu_bytes_added": round((renderer.gpu_bytes() - before) / MiB, 1)}
    out["total_MiB"] = round((renderer.gpu_bytes() - base) / MiB, 1)
    renderer.remove_volume(key)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--full-resolution", action="store_true", help="no level-of-detail budget (as on a GPU)")
    p.add_argument("--sizes", type=int, nargs="*", default=[256], help="synthetic CT volumes of size³")
    args = p.parse_args(argv)
    kwargs = {"illumination_voxels": 1 << 40} if args.full_resolution else {}
    renderer = Renderer(memory_budget_bytes=8 << 30, **kwargs)
    result = {"machine": machine(renderer.ctx), "full_resolution": args.full_resolution,
              "illumination_voxels": renderer.illumination_voxels, "volumes": {}}
    if CT_HEAD.is_file():
        result["volumes"]["ct_head"] = sizes(renderer, "ct", ct_head())
    for n in args.sizes:
        result["volumes"][f"synthetic_{n}"] = sizes(renderer, f"s{n}", synthetic_ct(n))
    renderer.close()
    emit(result, "memory_full" if args.full_resolution else "memory")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
