"""A strip of opaque-preset pictures (issue 18): the smooth sphere phantom and the CT head with
CT-AAA in lao_diffuse, global and scattering, converged, with the service's defaults, written as
one PNG; rendered by whichever voxlight the interpreter imports, so that the same command on an
older checkout gives the picture before a change:

    .venv/bin/python bench/opaque_strip.py docs/opaque_after.png
    # an older tree, e.g. the commit before issue 18 (its package assembled as it installs):
    git worktree add /tmp/before 0d4eec7 && mkdir -p /tmp/pkg && cp -r /tmp/before/voxlight /tmp/pkg/ \\
      && for d in gpu service shaders; do cp -r /tmp/before/$d /tmp/pkg/voxlight/$d; done \\
      && printf 'import sys\\nsys.meta_path[:] = [f for f in sys.meta_path if "editable" not in type(f).__module__]\\n' \\
         > /tmp/pkg/sitecustomize.py
    PYTHONPATH=/tmp/pkg .venv/bin/python bench/opaque_strip.py /tmp/opaque_before.png
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import ct_head, lit  # noqa: E402

from voxlight.camera import Camera  # noqa: E402
from voxlight.encode import write_image  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest, Shading  # noqa: E402
from voxlight.transfer import preset  # noqa: E402

SIZE = 256
MODES = ("lao_diffuse", "global", "scattering")


def sphere_volume():
    """voxlight.phantoms.sphere, written out here so that an older checkout renders the same one."""
    from voxlight.volume import Volume

    n, radius, edge = 160, 60.0, 3.0
    c = np.arange(n, dtype=np.float32) - (n - 1) / 2
    r = np.sqrt(c[:, None, None] ** 2 + c[None, :, None] ** 2 + c[None, None, :] ** 2)
    inside = np.clip(0.5 - (r - radius) / edge, 0.0, 1.0)
    return Volume(data=(-1000.0 + 2000.0 * inside).astype(np.int16), spacing=(1.0, 1.0, 1.0), modality="CT")


def frame(renderer, key, mode, camera, light):
    tf = preset("CT-AAA")
    shading = Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular, shininess=tf.specular_power)
    req = RenderRequest(tf=tf, mode=mode, width=SIZE, height=SIZE, camera=camera, **lit(*light), converge=True,
                        shading=shading, seed=1)
    return renderer.render(key, dataclasses.replace(req)).rgba[..., :3]


def main(argv=None) -> int:
    out = Path((argv or sys.argv[1:])[0])
    r = Renderer()
    r.add_volume("sphere", sphere_volume())
    top = [frame(r, "sphere", m, Camera(azimuth=0, elevation=0, zoom=1.6, fit="volume"), (30, 30)) for m in MODES]
    r.remove_volume("sphere")
    r.add_volume("head", ct_head())
    bottom = [frame(r, "head", m, Camera(azimuth=30, elevation=10), (75, 35)) for m in MODES]
    r.close()
    grid = np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)
    write_image(str(out), np.dstack([grid, np.full(grid.shape[:2], 255, np.uint8)]))
    print(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
