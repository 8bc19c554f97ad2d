"""Frames that a refactoring must leave byte for byte as they were: every shading mode partly
refined, converged and as a drag frame under two lights, LAO with emission, the reference
renders' exact shadows, and five frames of two volumes in a 6 MiB budget with their gpu_bytes
and evictions by kind; written to an .npz by whichever voxlight the interpreter imports, so the
same command with an older tree's package (assembled as bench/opaque_strip.py's docstring shows)
gives the frames before a change:

    PYTHONPATH=/tmp/pkg_before .venv/bin/python bench/identical_frames.py /tmp/before.npz
    .venv/bin/python bench/identical_frames.py /tmp/after.npz
    .venv/bin/python bench/identical_frames.py --compare /tmp/before.npz /tmp/after.npz
"""

from __future__ import annotations

import sys

import numpy as np

from common import lit  # bench/common.py (the script's folder is on the path)
from voxlight.camera import Camera
from voxlight.gpu.renderer import Renderer
from voxlight.request import IlluminationParams, RenderRequest
from voxlight.transfer import preset
from voxlight.volume import Volume


def main(path: str) -> None:
    n = 40
    z, y, x = np.mgrid[:n, :n, :n]
    r = np.sqrt((x - 18.0) ** 2 + (y - 20.0) ** 2 + (z - 21.0) ** 2)
    data = np.where(r < 12, 700, -1000) + np.where(((x - 28) ** 2 + (y - 14) ** 2 + (z - 12) ** 2) < 16, 1500, 0)
    rng = np.random.default_rng(3)
    data = (data + rng.normal(0, 40, data.shape)).astype(np.int16)
    vol = Volume(data, (1.0, 1.0, 1.5), "CT")
    out = {}
    rend = Renderer(memory_budget_bytes=1 << 30)
    rend.add_volume("v", vol)
    tf = preset("CT-Bone")
    il = IlluminationParams(lao_directions=8, scatter_directions=4, shadow_size=24)
    for mode in ("emission", "diffuse", "lao", "lao_diffuse", "global", "scattering"):
        for light in ((30.0, 20.0), (120.0, -10.0)):
            base = dict(tf=tf, mode=mode, width=64, height=64, camera=Camera(azimuth=20, elevation=15),
                        **lit(*light), illumination=il, seed=1)
            for i in range(2):
                f = rend.render("v", RenderRequest(**base, refine_steps=1))
                out[f"{mode}_{light[0]}_step{i}"] = f.rgba
            f = rend.render("v", RenderRequest(**base, converge=True))
            out[f"{mode}_{light[0]}_conv"] = f.rgba
            out[f"{mode}_{light[0]}_conv_ref"] = np.array([f.refinement.step, f.refinement.total])
            f = rend.render("v", RenderRequest(**{**base, "camera": Camera(azimuth=70, elevation=-5)}, converge=True,
                                               interactive=True))
            out[f"{mode}_{light[0]}_drag"] = f.rgba
        if mode == "lao":
            em = IlluminationParams(lao_directions=8, emission=True, emission_strength=2.0)
            f = rend.render("v", RenderRequest(tf=tf, mode=mode, width=64, height=64, illumination=em, converge=True,
                                               seed=1))
            out["lao_emission"] = f.rgba
    # the state's internals that the cache reports
    out["stats"] = np.array([rend.stats()["cache"]["hits"], rend.stats()["cache"]["misses"],
                             rend.stats()["cache"]["evictions"]])
    rend.close()
    # the reference renders' exact shadows (their own program variant)
    exact = Renderer(memory_budget_bytes=1 << 30, exact_shadows=True)
    exact.add_volume("v", vol)
    for mode in ("global", "scattering"):
        f = exact.render("v", RenderRequest(tf=tf, mode=mode, width=32, height=32, illumination=il, converge=True,
                                            seed=1))
        out[f"exact_{mode}"] = f.rgba
    exact.close()
    # a budget that holds about one state: what the memory budget releases, and in which order
    small = Renderer(memory_budget_bytes=6 << 20)
    small.add_volume("v", vol)
    small.add_volume("w", Volume(np.ascontiguousarray(data[:, ::-1]), (1.0, 1.0, 1.5), "CT"))
    for i, (key, mode) in enumerate([("v", "scattering"), ("w", "lao"), ("v", "global"), ("w", "scattering"),
                                      ("v", "lao_diffuse")]):
        f = small.render(key, RenderRequest(tf=tf, mode=mode, width=48, height=48, illumination=il, converge=True,
                                            seed=1))
        out[f"small_{i}"] = f.rgba
        st = small.stats()
        out[f"small_{i}_stats"] = np.array([st["gpu_bytes"], st["volume_evictions"], st["cache"]["evictions"],
                                            *[st["evictions"].get(k, 0) for k in ("volume", "gradient", "tf", "illum",
                                                                                  "bake")]])
    small.close()
    np.savez_compressed(path, **out)
    print(len(out), "arrays")


def compare(before: str, after: str) -> int:
    a, b = np.load(before), np.load(after)
    if set(a.files) != set(b.files):
        print("different arrays:", sorted(set(a.files) ^ set(b.files)))
        return 1
    differ = [k for k in a.files if not np.array_equal(a[k], b[k])]
    print(f"identical: {len(a.files) - len(differ)} of {len(a.files)}; differ: {differ}")
    return 1 if differ else 0


if __name__ == "__main__":
    if sys.argv[1] == "--compare":
        sys.exit(compare(sys.argv[2], sys.argv[3]))
    main(sys.argv[1])
