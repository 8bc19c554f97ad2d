"""What a segmentation costs a frame (BENCHMARKS.md, issue 23 item 8): TotalSegmentator's test CT
(122x101x112, 61 labels) and a 512x512x300 phantom CT with three ball labels, CT-Bone, 256^2, one
averaged pass: the frame without the segmentation, the first frame with it (the label map's index,
its smoothed field and textures, the TF's tables with the labels' blocks), the same frame again, a
label switched off (a new field, a new medium), a label recoloured (nothing rebuilt), and a
converged lao_diffuse frame with and without the labels (their extinction in the LAO's medium).

    .venv/bin/python bench/segmentation_cost.py
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from voxlight.camera import Camera
from voxlight.gpu.renderer import Renderer
from voxlight.io import load_volume
from voxlight.request import RenderRequest
from voxlight.segmentation import LabelView, label_volume, labels_key, parse_label_styles
from voxlight.transfer import preset
from voxlight.volume import Volume

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "ct_abdomen_totalseg"


def phantom() -> tuple[Volume, Volume]:
    z, y, x = np.ogrid[:300, :512, :512]
    r2 = (z - 150) ** 2 + (y - 256) ** 2 + (x - 256) ** 2
    ct = np.where(r2 < 120 ** 2, 40, -1000).astype(np.int16)
    ct[np.abs(r2 - 110 ** 2) < 1500] = 900  # a bone shell
    ids = np.zeros(ct.shape, np.int16)
    for i, (cz, cy, cx, r) in enumerate([(150, 256, 256, 50), (100, 220, 300, 30), (200, 300, 200, 40)]):
        ids[(z - cz) ** 2 + (y - cy) ** 2 + (x - cx) ** 2 < r * r] = i + 1
    ct_volume = Volume(ct, (0.8, 0.8, 1.0), "CT")
    return ct_volume, label_volume(Volume(ids, (0.8, 0.8, 1.0), "OT"), ct_volume)


def case(name: str, ct: Volume, labels: Volume) -> None:
    r = Renderer(averaged_frames=1)
    r.add_volume("v", ct)
    r.add_volume(labels_key("v", "s"), labels)

    turn = iter(range(1000))

    def ms(view: LabelView, mode: str = "diffuse", **kw) -> float:
        camera = Camera(azimuth=30.0 + next(turn))  # a view of its own: a frame is cast, not the average shown
        t = time.perf_counter()
        r.render("v", RenderRequest(tf=preset("CT-Bone"), mode=mode, width=256, height=256, camera=camera,
                                    labels=view, **kw))
        return (time.perf_counter() - t) * 1e3

    none, labelled = LabelView(), LabelView("s")
    off, recoloured = LabelView("s", parse_label_styles("2:off")), LabelView("s", parse_label_styles("2:off,1:ff0000"))
    ms(none, converge=True)  # the volume's upload (a large one's stored level too), the TF's tables, the gradient
    ms(none)
    rows = [("without", ms(none)), ("with: first", ms(labelled)), ("with: again", ms(labelled)),
            ("a label off", ms(off)), ("a label recoloured", ms(recoloured)),
            ("lao_diffuse converged, without", ms(none, "lao_diffuse", converge=True)),
            ("lao_diffuse converged, with", ms(labelled, "lao_diffuse", converge=True))]
    for what, t in rows:
        print(f"{name:18s} {what:32s} {t:7.0f} ms")
    r.close()


def main() -> None:
    print(f"load {os.getloadavg()[0]:.2f}")
    ct = load_volume(DATA / "example_ct.nii.gz")
    case("TotalSegmentator", ct, label_volume(load_volume(DATA / "example_ct_seg_model_output.nii.gz"), ct))
    case("512x512x300", *phantom())
    print(f"load {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
