"""Camera frames of a converged, pre-lit view, for paired before/after comparisons (issue 18's
speed budget): the CT head at 512^2, CT-Bone and CT-AAA, in diffuse, lao_diffuse, global and
scattering; each view converged and baked first, then the median of 5 one-pass camera frames
with the camera moved a degree each.  Rendered by whichever voxlight the interpreter imports
(bench/opaque_strip.py says how to run an older checkout), so alternate the two trees:

    for i in 1 2 3; do PYTHONPATH=/tmp/pkg .venv/bin/python bench/camera_frames.py; \\
                       .venv/bin/python bench/camera_frames.py; done

Prints one JSON line: {"<preset>/<mode>": median ms}.
"""

import dataclasses
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import ct_head  # noqa: E402

from voxlight.camera import Camera, Light  # noqa: E402
from voxlight.gpu.renderer import Renderer  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402
from voxlight.transfer import preset  # noqa: E402


def main() -> int:
    try:
        r = Renderer(memory_budget_bytes=2 << 30, averaged_frames=1)
    except TypeError:  # a checkout before averaged frames
        r = Renderer(memory_budget_bytes=2 << 30)
    r.add_volume("h", ct_head())
    out = {}
    for tf_name in ("CT-Bone", "CT-AAA"):
        tf = preset(tf_name)
        for mode in ("diffuse", "lao_diffuse", "global", "scattering"):
            base = RenderRequest(tf=tf, mode=mode, width=512, height=512, light=Light(60, 30),
                                 camera=Camera(azimuth=30, elevation=10, fit="volume"))
            r.render("h", dataclasses.replace(base, converge=True))
            for _ in range(40):  # idle time: the pre-lit bake
                if not r.refine_idle(200):
                    break
            times = []
            for k in range(5):
                req = dataclasses.replace(base, camera=Camera(azimuth=31 + k, elevation=10, fit="volume"),
                                          refine_steps=0, seed=k + 2)
                t = time.perf_counter()
                r.render("h", req)
                times.append((time.perf_counter() - t) * 1e3)
            out[f"{tf_name}/{mode}"] = statistics.median(times)
    r.close()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
