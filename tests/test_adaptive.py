"""Image-space adaptive sampling (gpu/adaptive.py, RenderRequest.adaptive_tolerance): the
decision and interpolation in numpy, and the GPU frame against the full frame it claims to equal."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlight.camera import Camera, Light
from voxlight.gpu import adaptive
from voxlight.request import RenderRequest
from voxlight.transfer import preset

from imagecmp import assert_images_close
from test_raycast import SOFT_TF, blobs


def expected_adaptive(full_up: np.ndarray, tolerance: int) -> tuple[np.ndarray, np.ndarray]:
    """What the adaptive frame must be, from the full frame (y up): its coarse pixels, the
    interpolation, and the full frame's own pixels wherever the rule casts.  Also the cast mask."""
    h, w = full_up.shape[:2]
    image, todo = adaptive.upsample(w, h, np.ascontiguousarray(full_up[::2, ::2]), tolerance)
    cast = np.zeros((h, w), bool)
    cast[todo >> 16, todo & 0xFFFF] = True
    cast[::2, ::2] = True
    image[cast] = full_up[cast]
    return image, cast


@pytest.mark.parametrize("w,h", [(16, 16), (17, 19), (24, 17)])
def test_flat_image_interpolates_everything_but_the_unpaired_border(w, h):
    ch, cw = adaptive.coarse_shape(w, h)
    coarse = np.full((ch, cw, 4), (10, 200, 30, 255), np.uint8)
    image, todo = adaptive.upsample(w, h, coarse, 0)
    assert (image[: h - (h % 2 == 0), : w - (w % 2 == 0)] == (10, 200, 30, 255)).all()
    x, y = todo & 0xFFFF, todo >> 16
    # only the last column / row of an even size lacks its second coarse neighbour
    assert set(zip(x.tolist(), y.tolist())) == {(px, py) for py in range(h) for px in range(w)
                                                if (w % 2 == 0 and px == w - 1) or (h % 2 == 0 and py == h - 1)}
    assert len(np.unique(todo)) == len(todo)


def test_an_edge_is_cast_and_smooth_ramps_are_interpolated():
    w = h = 33
    ch, cw = adaptive.coarse_shape(w, h)
    coarse = np.zeros((ch, cw, 4), np.uint8)
    coarse[..., 0] = 3 * np.arange(cw)[None, :]  # a ramp of 3 levels per coarse step: agrees within 3
    coarse[..., 3] = 255
    coarse[ch // 2:, :, 1] = 255  # a step in green between coarse rows 8 and 9
    image, todo = adaptive.upsample(w, h, coarse, 3)
    rows = set((todo >> 16).tolist())
    assert rows == {2 * (ch // 2) - 2, 2 * (ch // 2) - 1, 2 * (ch // 2)}  # the rows of the cells across it
    # the ramp, halfway between coarse columns: the mean of its ends, rounded up
    assert image[0, 1, 0] == 2 and image[0, 3, 0] == 5
    image4, todo4 = adaptive.upsample(w, h, coarse, 2)  # the ramp itself now disagrees
    assert len(todo4) > len(todo)


def test_pixel_lists_keep_each_simd_vector_together():
    w, h = 40, 24
    order = adaptive.tile_order(w, h)
    assert sorted(order.tolist()) == list(range(w * h))
    x, y = order % w, order // w
    for v in range(0, len(order), 8):  # each 8 consecutive pixels: a 4x2 block
        assert np.ptp(x[v:v + 8]) == 3 and np.ptp(y[v:v + 8]) == 1
    colours = np.arange(len(adaptive.coarse_pixels(w, h)), dtype=np.uint32) * 0x01010101
    grid = adaptive.coarse_image(w, h, colours)
    p = adaptive.coarse_pixels(w, h)
    assert (grid[(p >> 16) // 2, (p & 0xFFFF) // 2, 0] == (colours & 0xFF)).all()


def render_pair(renderer, key, volume, tolerance, **kw):
    if not renderer.has_volume(key):
        renderer.add_volume(key, volume)
    # drag frames: one pass each (a still's repeat would be the mean of two, tests/test_accumulation.py)
    req = RenderRequest(**{"tf": SOFT_TF, "mode": "diffuse", "width": 64, "height": 64, "interactive": True, **kw})
    full = renderer.render(key, dataclasses.replace(req, adaptive_tolerance=0)).rgba
    fast = renderer.render(key, dataclasses.replace(req, adaptive_tolerance=tolerance)).rgba
    return full, fast


@pytest.mark.parametrize("mode,size", [("diffuse", (71, 64)), ("emission", (64, 57)), ("lao", (48, 48))])
def test_adaptive_frame_is_the_full_frame_where_it_casts(renderer, mode, size):
    """Every pixel the rule casts equals the full frame's (same ray, same jitter); the rest is the
    interpolation of the coarse pixels, exactly as gpu/adaptive.py specifies."""
    w, h = size
    full, fast = render_pair(renderer, "adaptive-blobs", blobs(), 6, mode=mode, width=w, height=h,
                             camera=Camera(azimuth=30, elevation=20), refine_steps=64)
    expected, cast = expected_adaptive(full[::-1], 6)
    assert 0.25 < cast.mean() < 0.9, f"the test frame should have smooth and detailed parts ({cast.mean():.2f})"
    diff = np.abs(fast[::-1].astype(int) - expected).max(axis=2)
    assert diff.max() == 0, f"{(diff > 0).sum()} pixels differ from the rule, up to {diff.max()} levels"
    assert_images_close(f"adaptive-blobs-{mode}", full, fast, mean_tol=0.5, p99_tol=8)


def test_adaptive_ct_head_within_tolerance_of_the_full_frame(renderer, shared_data):
    """The CT head at the peer benchmark's view: the adaptive frame casts under half the rays
    and stays within a small tolerance of the full frame (diff image on failure)."""
    from voxlight.io import load_volume

    path = shared_data / "ct_head_cthead" / "cthead.nii.gz"
    if not renderer.has_volume("adaptive-head"):
        renderer.add_volume("adaptive-head", load_volume(str(path)))
    tf = preset("CT-Bone")
    req = RenderRequest(tf=tf, mode="diffuse", width=256, height=256, light=Light(-50, 35),
                        camera=Camera(azimuth=20, elevation=10, fit="volume"))
    full = renderer.render("adaptive-head", dataclasses.replace(req, adaptive_tolerance=0)).rgba
    assert req.adaptive_tolerance == 0, "every ray is cast by default"
    # (a drag frame: one pass, where a still's repeat would be the mean of two, tests/test_accumulation.py)
    np.testing.assert_array_equal(renderer.render("adaptive-head", dataclasses.replace(req, interactive=True)).rgba,
                                  full)
    fast = renderer.render("adaptive-head", dataclasses.replace(req, adaptive_tolerance=4)).rgba
    expected, cast = expected_adaptive(full[::-1], 4)
    assert np.array_equal(fast[::-1], expected)
    assert cast.mean() < 0.5
    assert_images_close("adaptive-ct-head", full, fast, mean_tol=0.3, p99_tol=6)


def test_tolerance_zero_casts_every_ray(renderer):
    full, exact = render_pair(renderer, "adaptive-blobs", blobs(), 0, camera=Camera(azimuth=10))
    assert np.array_equal(full, exact)
