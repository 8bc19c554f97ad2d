"""What a gradient opacity costs the ray caster: one-pass camera frames of a converged view of the
CT head (CT-Muscle, 256^2) with the TF alone, with a gradient opacity of 1 everywhere (the same
picture: the cost of its fetch and factor) and with [[0,0],[60,0],[200,1]] HU/mm (the flat soft
tissue gone: the rays also go deeper), alternated frame by frame (ABC CBA), medians of the ray
caster's time:

    .venv/bin/python bench/gradient_opacity_cost.py [repeats]
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np

from voxlight.camera import Camera
from voxlight.gpu.renderer import Renderer
from voxlight.io import load_volume
from voxlight.request import RenderRequest
from voxlight.transfer import TransferFunction, preset

HEAD = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "ct_head_cthead" / "cthead.nii.gz"


def main(repeats: int = 6) -> None:
    r = Renderer()
    r.add_volume("head", load_volume(HEAD))
    plain = preset("CT-Muscle")
    tfs = {"plain": plain,
           "ones": TransferFunction.from_json({**plain.to_json(), "gradient_opacity": [[0, 1]]}),
           "edges": TransferFunction.from_json({**plain.to_json(), "gradient_opacity": [[0, 0], [60, 0], [200, 1]]})}
    for mode in ("diffuse", "lao", "scattering"):
        for tf in tfs.values():  # each TF's illumination converged first: the frames below cast only
            r.render("head", RenderRequest(tf=tf, mode=mode, width=256, height=256, converge=True))
        times = {k: [] for k in tfs}
        for rep in range(repeats):
            for name in (list(tfs) if rep % 2 == 0 else list(tfs)[::-1]):
                req = RenderRequest(tf=tfs[name], mode=mode, width=256, height=256, interactive=True, refine_steps=0,
                                    camera=Camera(azimuth=30 + rep, elevation=10))
                times[name].append(r.render("head", req).timings_ms["raycast"])
        medians = {k: float(np.median(v)) for k, v in times.items()}
        print(f"{mode:11s} " + "  ".join(f"{k} {v:6.1f} ms" for k, v in medians.items())
              + f"   ones/plain {medians['ones'] / medians['plain']:.2f}  load {os.getloadavg()[0]:.1f}")
    r.close()


if __name__ == "__main__":
    main(*(int(a) for a in sys.argv[1:]))
