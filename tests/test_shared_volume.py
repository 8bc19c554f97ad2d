"""A DICOMweb fetch's voxels reach the render process without going through its pipe (issue 20,
"DICOMweb cold open"): the fetch decodes each instance into shared memory (voxlight.shared_array),
and its Volume pickles as a reference that another process maps copy-on-write, where a 210 MB
volume took 1-2.6 s through the pipe on these 2 cores."""

from __future__ import annotations

import json
import multiprocessing as mp
import pickle

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dicom_series import small_stack
from fake_renderer import FakeRenderer
from hostile_pacs import HostilePacs
from voxlight.shared_array import shared_empty, shared_ref
from voxlight.volume import Volume


def _sum_and_scribble(conn) -> None:
    """In a spawned process: the voxels' sum, value range and label as unpickled, then a write."""
    volume = conn.recv()
    total = int(volume.data.astype(np.int64).sum())
    volume.data[0, 0, 0] = 1234  # copy-on-write: the sender's array keeps its value
    conn.send((total, volume.value_range, volume.header.get("description"), int(volume.data[0, 0, 0])))


def _through_a_spawned_process(volume: Volume):
    ctx = mp.get_context("spawn")  # as the render process is started
    here, there = ctx.Pipe()
    proc = ctx.Process(target=_sum_and_scribble, args=(there,))
    proc.start()
    try:
        here.send(volume)
        assert here.poll(60)
        return here.recv()
    finally:
        proc.join(30)


def test_a_volume_in_shared_memory_travels_as_a_reference():
    data = shared_empty((40, 64, 64), np.int16)
    data[...] = np.arange(data.size, dtype=np.int64).reshape(data.shape) % 3000 - 1000
    volume = Volume(data=data, spacing=(0.5, 0.5, 1.0), modality="CT", header={"description": "shared"})
    assert shared_ref(volume.data) is not None
    assert len(pickle.dumps(volume)) < 4096  # not its 327 kB of voxels
    first = int(data[0, 0, 0])
    total, value_range, description, scribbled = _through_a_spawned_process(volume)
    assert total == int(data.astype(np.int64).sum()) and value_range == volume.value_range
    assert description == "shared" and scribbled == 1234
    assert int(volume.data[0, 0, 0]) == first  # the other process's write stayed there
    again = pickle.loads(pickle.dumps(volume))  # in this process: the same memory
    assert np.shares_memory(again.data, volume.data)


def test_other_volumes_and_parts_of_a_shared_array_still_travel_as_bytes():
    plain = Volume(data=np.full((8, 16, 16), 7, np.int16), spacing=(1.0, 1.0, 1.0), modality="CT")
    assert shared_ref(plain.data) is None and len(pickle.dumps(plain)) > plain.data.nbytes
    whole = shared_empty((8, 16, 16), np.int16)
    whole[...] = 3
    part = Volume(data=whole[2:6], spacing=(1.0, 1.0, 1.0), modality="CT")  # a view is not the whole file
    assert shared_ref(part.data) is None
    back = pickle.loads(pickle.dumps(part))
    assert back.shape == (16, 16, 4) and int(back.data.sum()) == 3 * 4 * 16 * 16


@pytest.fixture()
def pacs(tmp_path):
    p = HostilePacs(small_stack(tmp_path / "stack", seed="shared-volume", n=6))
    yield p
    p.stop()


def _fetched(tmp_path, pacs) -> Volume:
    from voxlight.service.app import create_app
    from voxlight.service.settings import Settings

    settings = Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False,
                        dicomweb_sources=json.dumps({"pacs": {"url": pacs.url}}))
    app = create_app(settings, make_renderer=FakeRenderer)
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 30})
        assert r.status_code == 201, r.text
        return app.state.voxlight.store.lookup(r.json()["id"]).volume


def test_a_fetched_series_is_decoded_into_shared_memory(tmp_path, pacs):
    volume = _fetched(tmp_path, pacs)
    assert shared_ref(volume.data) is not None and len(pickle.dumps(volume)) < 4096
    total, value_range, _, _ = _through_a_spawned_process(volume)
    assert total == int(volume.data.astype(np.int64).sum()) and value_range == volume.value_range


def _coronal_stack(out, seed: str, n: int = 5) -> dict:
    """Coronal slices (rows along x, columns towards the feet, stacked along y): the volume in LPS
    is their stack transposed, a copy of the decoded slices."""
    from dicom_series import _save, _slice, _uid

    study, series = _uid(seed + "-study"), _uid(seed + "-series")
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for k in range(n):
        px = np.full((32, 40), -1000, np.int16)
        px[4:20, 6:30] = 50 * k
        files.append(_save(_slice(_uid(f"{seed}-{k}"), study=study, series=series, k=k, rows=32, cols=40,
                                  pixels=px, position=(0, 3.0 * k, 0), orientation=(1, 0, 0, 0, 0, -1),
                                  spacing=(1.0, 1.0), thickness=3.0, image_type=("ORIGINAL", "PRIMARY")),
                           out / f"IM{k:04d}.dcm"))
    return {"study": study, "series": series, "files": files}


def test_a_reoriented_series_is_also_handed_over_in_shared_memory(tmp_path):
    pacs = HostilePacs(_coronal_stack(tmp_path / "coronal", "shared-coronal"))
    try:
        volume = _fetched(tmp_path, pacs)
    finally:
        pacs.stop()
    assert volume.shape == (40, 5, 32)  # (x, y, z): the slices' columns, the stack, their rows
    assert shared_ref(volume.data) is not None and len(pickle.dumps(volume)) < 4096
    total, _, _, _ = _through_a_spawned_process(volume)
    assert total == int(volume.data.astype(np.int64).sum())


def _stored_upload(tmp_path, volume: Volume):
    from voxlight.service.store import VolumeStore

    store = VolumeStore(tmp_path / "data", max_voxels=1 << 24, max_extracted_bytes=1 << 24)
    (tmp_path / "data").mkdir()
    return store, store.save(volume, fmt="nifti", name="upload", source="upload")


def test_an_uploaded_volume_is_served_from_its_stored_file_and_travels_as_a_reference(tmp_path, monkeypatch):
    data = (np.arange(30 * 48 * 40, dtype=np.int64).reshape(30, 48, 40) % 2000 - 1000).astype(np.int16)
    store, rec = _stored_upload(tmp_path, Volume(data=data.copy(), spacing=(0.5, 0.5, 1.0), modality="CT"))
    assert not rec.volume.data.flags.writeable  # the stored file, mapped: no heap copy in the service
    assert shared_ref(rec.volume.data) is not None and len(pickle.dumps(rec.volume)) < 4096
    assert np.array_equal(rec.volume.data, data)
    total, value_range, _, scribbled = _through_a_spawned_process(rec.volume)
    assert total == int(data.astype(np.int64).sum()) and value_range == (-1000.0, 999.0) and scribbled == 1234
    assert int(rec.volume.data[0, 0, 0]) == int(data[0, 0, 0])  # the render process's write stayed there

    # read back after a restart: mapped too, its range and fingerprint from meta.json, not the voxels
    import voxlight.illumination_store as illumination_store
    from voxlight.service.store import VolumeStore

    fingerprint = illumination_store.volume_fingerprint(rec.volume)
    again = VolumeStore(tmp_path / "data", max_voxels=1 << 24, max_extracted_bytes=1 << 24)
    back = again.lookup(rec.id).volume
    monkeypatch.setattr(illumination_store.hashlib, "blake2b", None)  # hashing the voxels would fail
    assert back.value_range == (-1000.0, 999.0) and illumination_store.volume_fingerprint(back) == fingerprint
    assert shared_ref(back.data) is not None and np.array_equal(back.data, data)


def test_the_fingerprint_is_computed_once_travels_with_the_volume_and_a_levels_follows_from_it(monkeypatch):
    import voxlight.illumination_store as illumination_store
    from voxlight.gpu.levels import downsampled
    from voxlight.illumination_store import volume_fingerprint

    data = (np.arange(16 * 32 * 32, dtype=np.int64).reshape(16, 32, 32) % 500).astype(np.int16)
    volume = Volume(data=data, spacing=(1.0, 1.0, 1.0), modality="CT")
    other = Volume(data=data.copy(), spacing=(1.0, 1.0, 1.0), modality="CT")
    other.data[3, 4, 5] += 1
    fingerprint = volume_fingerprint(volume)
    assert fingerprint != volume_fingerprint(other)
    level, level_of_other = downsampled(volume, (2, 2, 2)), downsampled(other, (2, 2, 2))
    hashed = []
    real = illumination_store.hashlib.blake2b

    def counting(*args, **kw):
        h = real(*args, **kw)
        update = h.update

        class Counted:
            def update(self, b):
                hashed.append(len(memoryview(b).cast("B")))
                update(b)

            def hexdigest(self):
                return h.hexdigest()
        return Counted()

    monkeypatch.setattr(illumination_store.hashlib, "blake2b", counting)
    # a level's fingerprint follows from its volume's (another volume's level: another), hashing no voxel
    assert volume_fingerprint(level) != volume_fingerprint(level_of_other)
    assert volume_fingerprint(level) != fingerprint and max(hashed) < 1024
    assert volume_fingerprint(downsampled(volume, (2, 2, 2))) == volume_fingerprint(level)
    hashed.clear()
    assert pickle.loads(pickle.dumps(volume)).__dict__[illumination_store.FINGERPRINT] == fingerprint
    assert volume_fingerprint(volume) == fingerprint and not hashed  # kept on the volume
