"""Image regression on real data (../shared/data) against stored references
rendered on Mesa llvmpipe; a failing comparison leaves an amplified diff in
tests/artifacts/."""

from __future__ import annotations

import pytest

from voxlight.camera import Camera, Light
from voxlight.request import RenderRequest, Shading
from voxlight.transfer import preset

from imagecmp import assert_image_close

CASES = {
    "ct_head_bone_diffuse": ("ct_head_cthead/cthead.nii.gz", "CT-Bone", Camera(azimuth=0, elevation=0, fit="volume")),
    "ct_head_bone_diffuse_oblique": ("ct_head_cthead/cthead.nii.gz", "CT-Bone", Camera(azimuth=60, elevation=20, fit="volume")),
    "mr_head_default_diffuse": ("mr_head_seg3d/MR.nii.gz", "MR-Default", Camera(azimuth=0, elevation=0, fit="volume")),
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
                        light=Light(30, 30),
                        shading=Shading(ambient=tf.ambient, diffuse=tf.diffuse, specular=tf.specular,
                                        shininess=tf.specular_power))
    frame = renderer.render(loaded[rel], req)
    assert frame.rgba[..., :3].mean() > 10, "the volume must be visible"
    assert_image_close(name, frame.rgba)


ILLUMINATED = ("emission", "lao", "lao_diffuse", "global", "scattering")


@pytest.mark.parametrize("mode", ILLUMINATED)
def test_ct_head_illumination_modes_match_references(mode, loaded, renderer):
    """Each illumination mode on the CT head, refined to convergence with few
    directions so the test stays quick; the images must differ between modes."""
    from voxlight.request import IlluminationParams

    rel = "ct_head_cthead/cthead.nii.gz"
    tf = preset("CT-Bone")
    req = RenderRequest(tf=tf, mode=mode, width=128, height=128, camera=Camera(azimuth=20, zoom=1.4, fit="volume"), seed=1,
                        light=Light(60, 40), converge=True,
                        illumination=IlluminationParams(lao_directions=8, scatter_directions=4))
    frame = renderer.render(loaded[rel], req)
    assert frame.refinement.converged
    assert frame.rgba[..., :3].mean() > 8, "the head must be visible"
    assert_image_close(f"ct_head_{mode}", frame.rgba)


def test_illumination_modes_look_different(loaded, renderer):
    from voxlight.encode import read_image
    from imagecmp import REFERENCES

    images = {m: read_image(str(REFERENCES / f"ct_head_{m}.png")).astype(int) for m in ILLUMINATED}
    for a in ILLUMINATED:
        for b in ILLUMINATED:
            if a < b:
                assert abs(images[a] - images[b]).mean() > 1.0, f"{a} and {b} look the same"
