"""The ceiling benchmark (bench/sampling_rate.py): its table has every texture format and
work-group shape, and an RGBA fetch is counted with all four of its components read."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import sampling_rate  # noqa: E402

from voxlight.demo import demo_volume  # noqa: E402
from voxlight.gpu.volume_gpu import VolumeGPU  # noqa: E402


def test_the_ceiling_table_covers_every_format_and_shape(renderer):
    vgpu = VolumeGPU(renderer.ctx, demo_volume(24))
    try:
        table = sampling_rate.format_rates(renderer.ctx, renderer.programs, vgpu, grid=8, samples=4, rounds=1)
    finally:
        vgpu.release()
    shapes = {"x".join(map(str, s)) for s in sampling_rate.WORK_GROUPS}
    assert set(table["samples_per_s"]) == set(sampling_rate.FORMATS)
    for rates in table["samples_per_s"].values():
        assert set(rates) == shapes and min(rates.values()) > 0
    best = table["best"]
    assert best["samples_per_s"] == max(max(r.values()) for r in table["samples_per_s"].values())
    assert best["samples_per_s"] == table["samples_per_s"][best["format"]][best["work_group"]]


def test_each_format_holds_the_values_and_an_rgba_fetch_sums_its_four_components(renderer):
    ctx, programs = renderer.ctx, renderer.programs
    vgpu = VolumeGPU(ctx, demo_volume(24))
    values = np.frombuffer(vgpu.texture.read(), np.uint16).reshape(tuple(reversed(vgpu.shape)))
    dims = (6, 6, 6)
    sums = []
    try:
        for name, (components, _) in sampling_rate.FORMATS.items():
            tex = sampling_rate.format_texture(ctx, values, vgpu.shape, name)
            try:
                sampling_rate._march(ctx, programs, tex, dims, 8, 1, {"CHANNELS": components}, sums=sums)
            finally:
                tex.release()
    finally:
        vgpu.release()
    by_format = dict(zip(sampling_rate.FORMATS, sums))
    reference = by_format["r32f"]
    assert reference.max() > 1.0, "the march must cross the phantom"
    for name, (components, dtype) in sampling_rate.FORMATS.items():
        quantum = 8 * components / 255 if dtype == "nu1" else 8 * components * 2e-3
        # an RGBA texture holds the value in all four components: four times the sum
        assert np.allclose(by_format[name], components * reference, atol=quantum), name
