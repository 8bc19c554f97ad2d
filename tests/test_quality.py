"""Image quality beyond pixel regressions: the brightness of the illuminated modes against
`diffuse` (LAO is normalised per state, gpu.renderer.Renderer._normalised_shading), on real
volumes (../shared/data)."""

from __future__ import annotations

import numpy as np
import pytest

from voxlight.camera import Camera, Light
from voxlight.gpu.renderer import LUMA
from voxlight.request import RenderRequest, Shading
from voxlight.transfer import preset


@pytest.fixture(scope="module")
def mr_head(shared_data, renderer):
    from voxlight.io import load_volume

    key = "quality:mr_head"
    renderer.add_volume(key, load_volume(shared_data / "mr_head_seg3d" / "MR.nii.gz"))
    yield key
    renderer.remove_volume(key)


def frame(renderer, key, mode, camera, size=128):
    tf = preset("MR-Default")
    req = RenderRequest(tf=tf, mode=mode, width=size, height=size, camera=camera, light=Light(45, 30),
                        converge=True, seed=1,
                        shading=Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular,
                                        shininess=tf.specular_power))
    return renderer.render(key, req).rgba[..., :3].astype(np.float64)


@pytest.mark.parametrize("camera", [Camera(), Camera(azimuth=30, elevation=10), Camera(azimuth=200, elevation=-10)],
                         ids=["anterior", "oblique", "posterior"])
def test_lao_keeps_the_brightness_of_diffuse_on_an_mr_head(renderer, mr_head, camera):
    """The converged lao_diffuse frame of the MR head is within 15 % of the diffuse frame's mean
    luminance (it was about half before the LAO gain was measured), and still differs from it
    (the depth cues).  lao alone (ambient light only, no diffuse term) within 25 %."""
    diffuse = frame(renderer, mr_head, "diffuse", camera)
    lum = float((diffuse @ LUMA).mean())
    assert lum > 10, "the head must be visible"
    for mode, tolerance in (("lao_diffuse", 0.15), ("lao", 0.25)):
        img = frame(renderer, mr_head, mode, camera)
        ratio = float((img @ LUMA).mean()) / lum
        assert abs(ratio - 1.0) <= tolerance, (mode, ratio)
        assert np.abs(img - diffuse).mean() > 2.0, f"{mode} must add its own shading"


def test_exposure_scales_the_rendered_light_not_the_background(renderer):
    from voxlight.demo import demo_volume

    renderer.add_volume("quality:exposure", demo_volume(48))
    try:
        def render(exposure):
            req = RenderRequest(tf=preset("CT-Bone"), mode="lao_diffuse", width=48, height=48, converge=True,
                                background=(0.2, 0.2, 0.2, 1.0), shading=Shading(exposure=exposure))
            return renderer.render("quality:exposure", req).rgba.astype(np.float64)
        base, half, double = render(1.0), render(0.5), render(2.0)
        background = base[0, 0, :3]
        assert np.allclose(half[0, 0, :3], background) and np.allclose(double[0, 0, :3], background)
        covered = base[..., :3].max(axis=2) > 80  # the head, well above the background
        assert covered.sum() > 100
        # colour = light * exposure + (1 - alpha) * background, the head nearly opaque
        assert half[..., :3][covered].mean() < 0.7 * base[..., :3][covered].mean()
        unsaturated = covered & (base[..., :3].max(axis=2) < 110)
        assert (double[..., :3][unsaturated].mean() > 1.5 * base[..., :3][unsaturated].mean())
    finally:
        renderer.remove_volume("quality:exposure")
