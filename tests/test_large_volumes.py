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


def _levels_by_loop(table, tf, budget_voxels, spacing):
    """gpu.blocks.BlockTable.levels_of_detail as it was before issue 20 (a Python loop over the
    blocks with the neighbour check): the reference of the vectorised one."""
    from voxlight.gpu.blocks import LODS, axis_strides, dilated

    occ = table.occupancy(tf)
    lod = np.where(occ, 1, 0).astype(np.int32)
    cells = {lv: int(np.prod([table.block // s for s in axis_strides(lv, spacing)])) for lv in LODS}
    significance = tf.max_alpha_in(table.vmin.ravel(), table.vmax.ravel()).reshape(occ.shape)
    outer = occ & dilated(np.pad(~occ, 1, constant_values=True))[1:-1, 1:-1, 1:-1]
    idx = np.flatnonzero(occ.ravel())[np.lexsort((significance[occ], outer[occ]))]
    flat = lod.ravel()
    total = len(idx) * cells[1]
    z, y, x = np.meshgrid(*[np.arange(n) for n in occ.shape], indexing="ij")
    neighbours = []
    for axis, coord in enumerate((z, y, x)):
        for d in (-1, 1):
            moved = [z, y, x]
            moved[axis] = np.clip(coord + d, 0, occ.shape[axis] - 1)
            neighbours.append(np.ravel_multi_index(tuple(moved), occ.shape).ravel())
    neighbours = np.stack(neighbours, axis=1)
    for balanced in (True, False):
        for level in LODS[1:]:
            for i in idx:
                if total <= budget_voxels:
                    return flat.reshape(lod.shape)
                if flat[i] >= level:
                    continue
                if balanced:
                    near = flat[neighbours[i]]
                    if np.any((near > 0) & (near * 2 < level)):
                        continue
                total += cells[level] - cells[int(flat[i])]
                flat[i] = level
    return flat.reshape(lod.shape)


def test_levels_of_detail_are_the_loops_on_random_cases():
    from voxlight.gpu.blocks import BlockTable
    from voxlight.transfer import TransferFunction

    rng = np.random.default_rng(20)
    for case in range(40):
        grid = tuple(int(n) for n in rng.integers(1, 9, 3))
        lo = rng.uniform(-1000, 1500, grid).astype(np.float32)
        table = BlockTable(16, lo, lo + rng.uniform(0, 600, grid).astype(np.float32))
        start = float(rng.uniform(-800, 800))
        tf = TransferFunction([[-1024, 1, 1, 1, 0], [start, 1, 1, 1, 0],
                               [start + 200, 1, 0.8, 0.7, float(rng.uniform(0.01, 0.5))],
                               [start + 400, 1, 1, 1, float(rng.uniform(0, 0.5))], [3071, 1, 1, 1, 0]])
        spacing = [(1.0, 1.0, 1.0), (1.0, 1.0, 2.0), (0.5, 0.5, 5.0)][case % 3]
        occupied = int(table.occupancy(tf).sum())
        for budget in (0, 1, occupied * 16 ** 3 // int(rng.integers(1, 700)), occupied * 16 ** 3, None):
            fast = table.levels_of_detail(tf, budget, spacing=spacing)
            slow = table.occupancy(tf).astype(np.int32) if budget is None else \
                _levels_by_loop(table, tf, budget, spacing)
            assert np.array_equal(fast, slow), (case, grid, budget, spacing)


def test_levels_of_detail_of_128k_blocks_take_well_under_a_second():
    import time

    from voxlight.gpu.blocks import BlockTable
    from voxlight.transfer import preset

    rng = np.random.default_rng(1)
    grid = (32, 64, 64)  # 131072 blocks: a 1024 x 1024 x 512 volume's
    lo = rng.uniform(-1000, 1200, grid).astype(np.float32)
    table = BlockTable(16, lo, lo + 300)
    occupied = int(table.occupancy(preset("CT-Bone")).sum())
    t = time.perf_counter()
    table.levels_of_detail(preset("CT-Bone"), occupied * 16 ** 3 // 100)
    assert time.perf_counter() - t < 0.25
