"""Image regression on real data (../shared/data) against stored references
rendered on Mesa llvmpipe; a failing comparison leaves an amplified diff in
tests/artifacts/."""

from __future__ import annotations

import pytest

from voxlight.camera import Camera
from voxlight.request import RenderRequest, Shading
from voxlight.transfer import preset

from imagecmp import assert_image_close

CASES = {
    "ct_head_bone_diffuse": ("ct_head_cthead/cthead.nii.gz", "CT-Bone", Camera(azimuth=0, elevation=0)),
    "ct_head_bone_diffuse_oblique": ("ct_head_cthead/cthead.nii.gz", "CT-Bone", Camera(azimuth=60, elevation=20)),
    "mr_head_default_diffuse": ("mr_head_seg3d/MR.nii.gz", "MR-Default", Camera(azimuth=0, elevation=0)),
}


@pytest.fixture(scope="module")
def loaded(shared_data, renderer):
    from voxlight.io import load_volume

    keys = {}
    for rel in {c[0] for c in CASES.values()}:
        key = f"img:{rel}"
        renderer.add_volume(key, load_volume(shared_data / rel))
        keys[rel] = key
    return keys


@pytest.mark.parametrize("name", sorted(CASES))
def test_real_volume_matches_reference(name, loaded, renderer):
    rel, preset_name, camera = CASES[name]
    tf = preset(preset_name)
    req = RenderRequest(tf=tf, mode="diffuse", width=160, height=160, camera=camera, seed=1,
                        light_azimuth=30, light_elevation=30,
                        shading=Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular,
                                        shininess=tf.specular_power))
    frame = renderer.render(loaded[rel], req)
    assert frame.rgba[..., :3].mean() > 10, "the volume must be visible"
    assert_image_close(name, frame.rgba)
