"""Render the pictures of README.md in docs/: the CT head in all six modes, LAO vs
diffuse side by side (as on the poster), the CT head in scattering with CT-Bone and with
the opaque CT-AAA and the MR head in lao_diffuse (the README's first row), and the embedded
demo head in scattering.  Every
frame uses the service's defaults (framing, illumination parameters, exposure) and is
refined to convergence.  (docs/viewer.png comes from the browser test with
VOXLIGHT_UPDATE_DOCS=1; docs/quality_worst.png from bench/quality.py.)

    .venv/bin/python bench/pictures.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, SHARED_DATA, ct_head  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.encode import write_image  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.modes import MODE_NAMES as MODES  # noqa: E402
from voxlight.request import RenderRequest, Shading  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

DOCS = ROOT / "docs"
SIZE = 384


def label_free_grid(images, columns):
    rows = [np.concatenate(images[i:i + columns], axis=1) for i in range(0, len(images), columns)]
    return np.concatenate(rows, axis=0)


def request(tf_name: str, mode: str, size: int, camera: Camera, light: tuple[float, float]) -> RenderRequest:
    tf = preset(tf_name)
    shading = Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular, shininess=tf.specular_power)
    return RenderRequest(tf=tf, mode=mode, width=size, height=size, camera=camera, light=Light(light[0], light[1]),
                         converge=True, shading=shading, seed=1)


def main():
    from voxlight.demo import demo_volume
    from voxlight.io import load_volume

    r = Renderer()
    r.add_volume("head", ct_head())
    images = {}
    for mode in MODES:
        images[mode] = r.render("head", request("CT-Bone", mode, SIZE, Camera(azimuth=20), (60, 40))).rgba
        print("rendered", mode, flush=True)
    write_image(str(DOCS / "ct_head_modes.png"), label_free_grid([images[m] for m in MODES], 3))
    write_image(str(DOCS / "lao_vs_diffuse.png"), np.concatenate([images["diffuse"], images["lao"]], axis=1))
    for tf_name, name in (("CT-Bone", "ct_head_scattering.png"), ("CT-AAA", "ct_head_aaa_scattering.png")):
        write_image(str(DOCS / name),
                    r.render("head", request(tf_name, "scattering", 512, Camera(azimuth=30, elevation=10),
                                             (75, 35))).rgba)
    r.remove_volume("head")
    r.add_volume("mr", load_volume(SHARED_DATA / "mr_head_seg3d" / "MR.nii.gz"))
    write_image(str(DOCS / "mr_head_lao_diffuse.png"),
                r.render("mr", request("MR-Default", "lao_diffuse", 512, Camera(azimuth=30, elevation=10),
                                       (75, 35))).rgba)
    r.remove_volume("mr")
    r.add_volume("demo", demo_volume())  # what the viewer opens on (service/static/viewer.js)
    write_image(str(DOCS / "demo_scattering.png"),
                r.render("demo", request("CT-Bone", "scattering", 512, Camera(azimuth=30, elevation=10),
                                         (75, 35))).rgba)
    r.close()


if __name__ == "__main__":
    main()
