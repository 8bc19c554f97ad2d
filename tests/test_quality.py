"""Image quality beyond pixel regressions: the brightness of the illuminated modes against
`diffuse` (LAO is normalised per state, gpu.renderer.Renderer._normalised_shading), on real
volumes (../shared/data)."""

from __future__ import annotations

import numpy as np
import pytest

from voxlight.camera import Camera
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
    req = RenderRequest(tf=tf, mode=mode, width=size, height=size, camera=camera, light_azimuth=45,
                        light_elevation=30, converge=True, seed=1,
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
