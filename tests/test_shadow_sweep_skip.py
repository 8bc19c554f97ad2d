"""The shadow sweep leaves out the extinction of paths in air (passes.sigma_reach,
clear_path_blocks; shaders/shadow_sweep.comp): the shadow it gives is the one of marching every
path, and the table says how far each skip block lies from any extinction."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
from illum_reference import tf_sigma  # noqa: E402

from voxlight.gpu.illumination import passes  # noqa: E402
from voxlight.gpu.illumination.layout import dense_layout  # noqa: E402
from voxlight.gpu.volume_gpu import VolumeGPU  # noqa: E402
from voxlight.volume import Volume  # noqa: E402

# air below 30, a dense medium from 100 (1/mm)
TF = tf_sigma([(0, 1, 1, 1, 0.0), (30, 1, 1, 1, 0.0), (100, 1, 1, 1, 0.8), (200, 1, 1, 1, 0.8)])


@pytest.fixture
def make(renderer):
    made = []

    def make_volume(data, spacing=(1.0, 1.0, 1.0)):
        vg = VolumeGPU(renderer.ctx, Volume(np.ascontiguousarray(data, np.float32), tuple(spacing)))
        made.append(vg)
        return vg

    renderer.ctx.error  # reset
    yield renderer.ctx, renderer.programs, make_volume
    for vg in made:
        vg.release()
    assert renderer.ctx.error == "GL_NO_ERROR"


def test_sigma_reach_is_the_block_distance_to_extinction(make):
    ctx, programs, make_volume = make
    data = np.zeros((32, 32, 32), np.float32)  # (z, y, x): four 8^3 blocks an axis
    data[10:14, 10:14, 19:22] = 150  # inside block (z, y, x) = (1, 1, 2), clear of its aprons
    vg = make_volume(data)
    reach = np.frombuffer(passes.sigma_reach(programs, vg, TF).read(), np.uint8).reshape(4, 4, 4)
    z, y, x = np.mgrid[:4, :4, :4]
    want = np.maximum(np.maximum(abs(z - 1), abs(y - 1)), abs(x - 2))
    assert np.array_equal(reach, want)
    nothing = tf_sigma([(0, 1, 1, 1, 0.0), (1000, 1, 1, 1, 0.0)])
    assert (np.frombuffer(passes.sigma_reach(programs, vg, nothing).read(), np.uint8) == 255).all()


@pytest.mark.parametrize("light", [(0.95, 0.2, 0.24), (0.55, -0.35, 0.76), (-0.9, 0.25, 0.36), (0.1, 0.2, -0.97)])
def test_sweep_skipping_air_gives_the_shadow_of_marching_every_path(make, light, monkeypatch):
    ctx, programs, make_volume = make
    data = np.zeros((24, 40, 40), np.float32)
    data[9:15, 14:26, 15:17] = 150  # a dense plate, its faces on and off the block boundaries
    # a plate a voxel past the x = 16 block boundary: block x 8-15 and its apron hold no extinction,
    # yet a path from its last cells towards +x reads the plate (a skip one block too early shows)
    data[4:20, 4:12, 17:19] = 150
    data[5, 30:33, 8:12] = 120  # a thin sheet one voxel thick
    vg = make_volume(data, spacing=(1.0, 1.0, 2.5))  # a path crosses more x/y voxels than z ones
    light = np.asarray(light, np.float64) / np.linalg.norm(light)
    grid = dense_layout(ctx, vg.shape)
    step = float(np.min(vg.spacing))
    shadows = []
    for never in (False, True):
        if never:
            monkeypatch.setattr(passes, "clear_path_blocks", lambda *a: 1 << 20)
        tex = grid.texture(ctx, 1, "f2")
        passes.shadow_sweep(programs, vg, TF, grid, tex, light, step)
        shadows.append(np.frombuffer(tex.read(), np.float16).astype(np.float32))
        tex.release()
    skipped, marched = shadows
    assert marched.min() < 0.2  # the plate casts a shadow
    # the same but for a half-float rounding (the branch compiles the march a little differently)
    assert np.abs(skipped - marched).max() <= 1e-3
