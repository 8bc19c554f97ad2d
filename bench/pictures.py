"""Render the pictures in docs/: the CT head in all six modes, LAO vs diffuse
side by side (as on the poster).

    .venv/bin/python bench/pictures.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import ROOT, ct_head  # noqa: E402

from voxlight.camera import Camera  # noqa: E402
from voxlight.encode import write_image  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.modes import MODE_NAMES as MODES  # noqa: E402
from voxlight.request import IlluminationParams, RenderRequest, Shading  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

DOCS = ROOT / "docs"
SIZE = 384


def label_free_grid(images, columns):
    rows = [np.concatenate(images[i:i + columns], axis=1) for i in range(0, len(images), columns)]
    return np.concatenate(rows, axis=0)


def head_pictures():
    r = Renderer()
    r.add_volume("head", ct_head())
    tf = preset("CT-Bone")
    shading = Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular, shininess=tf.specular_power)
    images = {}
    for mode in MODES:
        req = RenderRequest(tf=tf, mode=mode, width=SIZE, height=SIZE, camera=Camera(azimuth=20, zoom=1.45),
                            light_azimuth=60, light_elevation=40, converge=True, shading=shading, seed=1,
                            illumination=IlluminationParams(lao_directions=32, scatter_directions=16, shadow_size=96))
        images[mode] = r.render("head", req).rgba
        print("rendered", mode, flush=True)
    write_image(str(DOCS / "ct_head_modes.png"), label_free_grid([images[m] for m in MODES], 3))
    write_image(str(DOCS / "lao_vs_diffuse.png"), np.concatenate([images["diffuse"], images["lao"]], axis=1))
    r.close()


if __name__ == "__main__":
    head_pictures()
