"""Default framing: zoom 1 fits what the transfer function makes visible (Camera fit "visible"),
not the whole volume box; fit "volume" keeps the old framing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from voxlight.camera import FOV_Y_DEG, FRAME_MARGIN, Camera, Framing
from voxlight.gpu.blocks import main_components
from voxlight.request import RenderRequest
from voxlight.transfer import TransferFunction, preset, preset_names
from voxlight.volume import Volume


def test_fit_volume_keeps_the_old_framing():
    extent = np.array([256.0, 256.0, 226.0])
    radius = 0.5 * float(np.linalg.norm(extent))
    for cam in (Camera(azimuth=30, elevation=10, fit="volume"), Camera(azimuth=30, elevation=10)):
        rays = cam.rays(extent, 64, 64)  # no framing known: the volume box either way
        dist = radius / math.tan(math.radians(FOV_Y_DEG) / 2)
        assert np.allclose(rays["eye"], -rays["forward"] * dist)
    framing = Framing((10.0, -20.0, 5.0), 60.0, 50.0)
    a = Camera(azimuth=30, fit="volume").rays(extent, 64, 64, framing)
    b = Camera(azimuth=30, fit="volume").rays(extent, 64, 64)
    assert np.allclose(a["eye"], b["eye"])
    with pytest.raises(ValueError, match="fit"):
        Camera(fit="nearest")


@pytest.mark.parametrize("projection", ["perspective", "orthographic"])
def test_fit_visible_fits_the_outline_with_a_small_margin(projection):
    extent = np.array([256.0, 256.0, 226.0])
    framing = Framing((30.0, -10.0, 20.0), 70.0, 60.0)
    eyes = []
    for az, el in ((0, 0), (90, 0), (35, 0), (20, 40)):
        cam = Camera(azimuth=az, elevation=el, projection=projection)
        rays = cam.rays(extent, 80, 64, framing)
        pts = framing.outline()
        right, up, fwd = rays["right"], rays["up"], rays["forward"]
        if projection == "perspective":
            rel = pts - rays["eye"]
            x, y = rel @ right / (rel @ fwd), rel @ up / (rel @ fwd)
        else:
            rel = pts - rays["eye"]
            x, y = rel @ right, rel @ up
        fx, fy = np.abs(x) / rays["half_w"], np.abs(y) / rays["half_h"]
        reach = float(np.maximum(fx, fy).max())
        assert reach <= 1.0 and reach > 0.9 / FRAME_MARGIN, (az, el, reach)  # inside, and tight
        if el == 0:
            eyes.append(float(np.linalg.norm(rays["eye"] - np.array(framing.centre))))
    # (the rims are sampled at 24 points: 0.1 % apart between azimuths)
    assert max(eyes) - min(eyes) < 5e-3 * max(eyes), "turning the azimuth keeps the scale"


def test_main_components_drop_small_isolated_parts():
    grid = np.zeros((8, 16, 16), bool)
    grid[1:7, 2:9, 2:9] = True   # the head
    grid[2:6, 2:6, 12:15] = True  # a second bone, apart: kept
    grid[3, 14, 15] = True        # a table line: dropped
    main = main_components(grid)
    assert main[1:7, 2:9, 2:9].all() and main[2:6, 2:6, 12:15].all()
    assert not main[3, 14, 15]
    assert not main_components(np.zeros((2, 2, 2), bool)).any()


def head_with_table(n=96):
    """A 'head' (ellipsoid of soft tissue with a bony shell) off-centre in a wide field of view,
    and a thin rod (a CT table seen end on) far to one side."""
    z, y, x = np.mgrid[:n, :n, :n].astype(np.float32)
    data = np.full((n, n, n), -1000.0, np.float32)
    r = np.sqrt(((x - 35) / 22) ** 2 + ((y - 45) / 26) ** 2 + ((z - 50) / 24) ** 2)
    data[r < 1.0] = 40.0
    data[(r < 1.0) & (r > 0.85)] = 900.0
    data[44:52, 80:82, 88:90] = 700.0  # a short thin rod (the table seen end on) at the far x side
    return Volume(data, (2.0, 2.0, 2.0), "CT")


def coverage(rgba, threshold=8):
    mask = rgba[..., :3].max(axis=2) > threshold
    ys, xs = np.nonzero(mask)
    return mask, ys, xs


def test_default_framing_centres_and_fills_with_the_visible_anatomy(renderer):
    renderer.add_volume("framing", head_with_table())
    tf = preset("CT-Bone")
    try:
        for az in (0, 60, 90):
            def render(fit):
                req = RenderRequest(tf=tf, mode="emission", width=96, height=96, jitter=False,
                                    camera=Camera(azimuth=az, fit=fit))
                return renderer.render("framing", req).rgba
            visible, old = render("visible"), render("volume")
            _, ys, xs = coverage(visible)
            head = np.abs(xs - xs.mean()) < 40  # the head's pixels (the table may show at a side)
            assert not (visible[0, :, :3].max() > 8 or visible[-1, :, :3].max() > 8), "nothing cut at the top or bottom"
            h = (ys.max() - ys.min() + 1) / 96
            assert 0.55 <= h <= 0.97, (az, h)  # (8^3 blocks of 2 mm: a coarse outline of this small head)
            _, ys_old, _ = coverage(old)
            assert (ys.max() - ys.min()) > 1.2 * (ys_old.max() - ys_old.min()), "larger than the old framing"
            assert abs(ys[head].mean() - 47.5) < 8, "centred vertically"
    finally:
        renderer.remove_volume("framing")


def test_every_preset_frames_the_demo_within_the_view(renderer):
    """zoom 1 with every preset that shows something of the demo volume: nothing is cut at the
    frame's edges and the content fills at least half the frame's height or width."""
    from voxlight.demo import demo_volume

    renderer.add_volume("framing-demo", demo_volume(64))
    try:
        seen = 0
        for name in preset_names():
            tf = preset(name)
            req = RenderRequest(tf=tf, mode="emission", width=64, height=64, jitter=False,
                                camera=Camera(azimuth=30, elevation=10))
            rgba = renderer.render("framing-demo", req).rgba
            mask, ys, xs = coverage(rgba, 12)
            if mask.sum() < 20:
                continue  # the preset shows nothing of this CT (an MR or PET preset)
            seen += 1
            border = np.concatenate([mask[0], mask[-1], mask[:, 0], mask[:, -1]])
            assert border.sum() <= 2, (name, int(border.sum()))
            fill = max(ys.max() - ys.min() + 1, xs.max() - xs.min() + 1) / 64
            assert fill >= 0.5, (name, fill)
        assert seen >= 8
    finally:
        renderer.remove_volume("framing-demo")
