"""A volume's trip to the render process and its first frame there, its voxels pickled through
the pipe (an upload's volume before issue 20's second round) against in shared memory (a DICOMweb
fetch's, voxlight.shared_array) and mapped from a stored .npy file (an upload's since then):

    .venv/bin/python bench/volume_handoff.py [--size 512 512 400] [--rounds 3]

A sphere phantom (int16, `--size` x y z) is added to a real `RendererProcess` (the service's
render process, default renderer config) and rendered once (`diffuse`, CT-Bone, 512x512): the
`add_volume` call is the trip, the render includes the volume's open (its first level, the
texture upload) and the ray cast.  The kinds alternate within each round, so all see the same
load; the load average before and after is printed.  The .npy file is written before each round
(its pages in the page cache, as the store has just written them).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np


def main(argv=None) -> int:
    from voxlight.request import RenderRequest
    from voxlight.service.render_process import RendererProcess
    from voxlight.service.settings import Settings, renderer_config
    import tempfile
    from pathlib import Path

    from voxlight.shared_array import shared_copy, shared_file
    from voxlight.transfer import preset
    from voxlight.volume import Volume

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, nargs=3, default=(512, 512, 400), metavar=("X", "Y", "Z"))
    p.add_argument("--rounds", type=int, default=3)
    args = p.parse_args(argv)
    nx, ny, nz = args.size
    z, y, x = np.ogrid[:nz, :ny, :nx]
    inside = ((x - nx / 2) / (0.4 * nx)) ** 2 + ((y - ny / 2) / (0.4 * ny)) ** 2 + ((z - nz / 2) / (0.4 * nz)) ** 2 < 1
    phantom = np.where(inside, 300, -1000).astype(np.int16)
    request = RenderRequest(tf=preset("CT-Bone"), width=512, height=512, mode="diffuse")
    load = os.getloadavg()
    renderer = RendererProcess("voxlight.gpu.renderer:Renderer", renderer_config(Settings(demo=False)))
    kinds = ("pipe", "shared", "file")
    times = {kind: {"add_volume_ms": [], "first_frame_ms": []} for kind in kinds}
    stored = Path(tempfile.mkdtemp(prefix="voxlight-handoff-")) / "volume.npy"
    try:
        for rnd in range(args.rounds):
            np.save(stored, phantom)
            for kind in (kinds if rnd % 2 == 0 else kinds[::-1]):
                data = {"pipe": phantom.copy, "shared": lambda: shared_copy(phantom),
                        "file": lambda: shared_file(stored)}[kind]()
                key = f"{kind}-{rnd}"
                t0 = time.perf_counter()
                renderer.add_volume(key, Volume(data=data, spacing=(0.7, 0.7, 1.0), modality="CT"))
                t1 = time.perf_counter()
                renderer.render(key, request)
                t2 = time.perf_counter()
                renderer.remove_volume(key)
                times[kind]["add_volume_ms"].append(round((t1 - t0) * 1e3, 1))
                times[kind]["first_frame_ms"].append(round((t2 - t1) * 1e3, 1))
    finally:
        renderer.close()
        stored.unlink(missing_ok=True)
        stored.parent.rmdir()
    print(f"{nx}x{ny}x{nz} int16 ({phantom.nbytes / 1e6:.0f} MB), load {load[0]:.1f} -> {os.getloadavg()[0]:.1f}")
    for kind, t in times.items():
        print(f"{kind:6} add_volume ms {t['add_volume_ms']} (median {statistics.median(t['add_volume_ms']):.0f}); "
              f"first frame ms {t['first_frame_ms']} (median {statistics.median(t['first_frame_ms']):.0f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
