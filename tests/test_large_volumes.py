"""Large volumes (issue 20): the default limits take a 512 x 512 x 2000 study; the textures of a
large volume stay within the GPU memory budget; its first frame comes from a coarse level.

The studies are made small for CI by scaling the limits down with them (SCALE)."""

from __future__ import annotations

import io

import nibabel as nib
import numpy as np
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from voxlight.service.app import create_app
from voxlight.service.settings import Settings

STUDY = (512, 512, 2000)  # x, y, z: a whole-body CT angiography, 1 GiB of int16
OLD_MAX_VOXELS = 512 * 512 * 1024  # the limit before issue 20: the poster's 512 x 512 x 1100 was refused
SCALE = 1 << 12  # a study made in a test has 1/SCALE of the voxels, under limits scaled alike


def test_the_default_limits_take_a_512x512x2000_int16_study():
    s = Settings()
    voxels = int(np.prod(STUDY))
    assert s.max_voxels >= voxels > OLD_MAX_VOXELS
    assert s.max_upload_bytes >= 2 * voxels + 352, "an uncompressed int16 NIfTI of it"
    assert s.max_extracted_bytes >= STUDY[2] * (2 * STUDY[0] * STUDY[1] + 8192), "its DICOM series, zipped"
    assert s.max_request_bytes > s.max_upload_bytes


def _nifti(shape_xyz) -> bytes:
    data = np.full(shape_xyz, -1000, np.int16)
    data[8:-8, 8:-8, 4:-4] = 40
    img = nib.Nifti1Image(data, np.diag([0.8, 0.8, 0.6, 1.0]))
    return img.to_bytes()


@pytest.fixture()
def scaled(tmp_path):
    """A service whose voxel and upload limits are the defaults' 1/SCALE."""
    fields = Settings.model_fields
    settings = Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False,
                        max_voxels=fields["max_voxels"].default // SCALE,
                        max_upload_bytes=fields["max_upload_bytes"].default // SCALE)
    with TestClient(create_app(settings, make_renderer=FakeRenderer), raise_server_exceptions=False) as c:
        yield c, settings


def _upload(client, body: bytes, name: str):
    return client.post("/volumes", files={"file": (name, io.BytesIO(body), "application/octet-stream")})


def test_a_study_above_the_old_limit_is_accepted_and_one_above_the_limit_is_413(scaled):
    client, settings = scaled
    study = (64, 40, 50)  # the 512 x 512 x 2000 study's voxels / SCALE
    assert np.prod(study) * SCALE == np.prod(STUDY) and np.prod(study) > OLD_MAX_VOXELS // SCALE
    r = _upload(client, _nifti(study), "body.nii")
    assert r.status_code == 201, r.text
    assert r.json()["shape"] == list(study)
    assert client.get(f"/volumes/{r.json()['id']}/render", params={"width": 32, "height": 32}).status_code == 200

    over = (64, 64, settings.max_voxels // (64 * 64) + 1)
    r = _upload(client, _nifti(over), "larger.nii")
    assert r.status_code == 413, r.text
    detail = r.json()["detail"]
    assert str(int(np.prod(over))) in detail and str(settings.max_voxels) in detail, detail
    assert client.get("/healthz").status_code == 200
