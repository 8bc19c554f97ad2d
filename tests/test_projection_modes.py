"""The projection modes mip, minip and average (voxlight/modes.py Mode.composite) against
numpy along the rays of an orthographic anterior view, and the MIP presets through them.

You should see: with a TF whose opacity ramps linearly over the value range (white), a `mip`
frame is numpy's max along y of the normalised voxels, `minip` the min, `average` the mean;
CT-MIP in `mip` shows grey levels (not a white silhouette) that window/level moves.
"""

from __future__ import annotations

import numpy as np
import pytest

import raycast_reference as ref
from test_raycast import blobs
from voxlight.camera import Camera
from voxlight.modes import MODES
from voxlight.request import RenderRequest
from voxlight.transfer import TransferFunction, preset
from voxlight.volume import Volume


def cast(renderer, key, vol, **kw) -> np.ndarray:
    if not renderer.has_volume(key):
        renderer.add_volume(key, vol)
    req = RenderRequest(**{"width": 64, "height": 64, "interactive": True, "adaptive_tolerance": 0, **kw})
    return renderer.render(key, req).rgba


def ramp(vol: Volume) -> TransferFunction:
    """White, opacity 0 at the smallest value to 0.5 per mm at the largest: projected() shows
    the normalised value itself (opacity over the TF's largest)."""
    lo, hi = vol.value_range
    return TransferFunction([[lo, 1, 1, 1, 0.0], [hi, 1, 1, 1, 0.5]])


def test_projection_modes_are_numpy_max_min_and_mean_along_the_rays(renderer):
    vol = blobs(seed=2)
    nx, ny, nz = vol.shape
    common = dict(tf=ramp(vol), width=nx, height=nz, camera=ref.fitting_camera(vol), jitter=False, skip_empty=False)
    t = ref.normalised(vol)
    got = {m: cast(renderer, "blobs2", vol, mode=m, **common)[..., 0] / 255 for m in ("mip", "minip", "average")}
    np.testing.assert_allclose(got["mip"], t.max(axis=1)[::-1], atol=1.5 / 255)
    np.testing.assert_allclose(got["minip"], t.min(axis=1)[::-1], atol=1.5 / 255)
    np.testing.assert_allclose(got["average"], ref.average(vol), atol=1.5 / 255)
    assert got["minip"].mean() < got["average"].mean() < got["mip"].mean()


def test_the_mip_presets_show_grey_levels_that_window_level_moves(renderer):
    from voxlight.demo import demo_volume

    vol = demo_volume(64)
    tf = preset("CT-MIP")
    mip = cast(renderer, "demo64", vol, mode="mip", tf=tf, camera=Camera(azimuth=30, elevation=10))[..., :3]
    grey = mip[..., 0][mip[..., 0] > 0]
    # the skull is white (over 700 HU, the ramp's top), soft tissue and the face grey
    assert len(np.unique(grey)) > 40 and ((grey > 20) & (grey < 230)).mean() > 0.1, "grey levels, not a silhouette"
    narrow = cast(renderer, "demo64", vol, mode="mip", tf=tf.windowed(300.0, 0.5),
                  camera=Camera(azimuth=30, elevation=10))[..., :3]
    shown = mip.max(axis=-1) > 0
    assert np.abs(narrow.astype(int) - mip)[shown].mean() > 10, "window/level changes a MIP"


def test_a_projection_mode_has_no_terms():
    from voxlight.modes import Mode

    assert {MODES[m].composite for m in ("mip", "minip", "average")} == {"mip", "minip", "average"}
    with pytest.raises(ValueError, match="projection"):
        Mode("bad", 99, frozenset({"lao"}), "bad", "a projection with LAO", composite="mip")


def test_the_mip_presets_name_their_mode(tmp_path):
    from fastapi.testclient import TestClient

    from fake_renderer import FakeRenderer
    from voxlight.service.app import create_app
    from voxlight.service.settings import Settings

    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=FakeRenderer)
    with TestClient(app) as c:
        listed = {p["name"]: p["mode"] for p in c.get("/presets").json()}
        modes = {m["name"]: m for m in c.get("/modes").json()}
    assert listed["CT-MIP"] == listed["MR-MIP"] == "mip" and listed["CT-Bone"] is None
    assert modes["mip"]["composite"] == "mip" and modes["diffuse"]["composite"] == "dvr"
