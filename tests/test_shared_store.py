"""One data directory shared by several replicas (deploy/README.md, "The shared store").

Each `VolumeStore` here stands for one replica: they share nothing but the
directory, as the replicas of `make cluster` or of the Kubernetes StatefulSet do.
The last test runs two real service processes on one directory.

You should see: another replica's upload seen whole or not at all, listed
without reading its voxels; a delete on one replica seen by the others on their
next touch of that id (and handed to their renderer to release); a replaced
volume read anew; two replicas storing the same id at once leaving one intact
volume; a replica's start-up leaving another's upload in progress alone.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight.service.store import OWNER_FILE, STALE_WORKSPACE_S, VolumeStore
from voxlight.volume import Volume


def replica(data: Path, removed: list | None = None) -> VolumeStore:
    s = VolumeStore(data, max_voxels=1 << 24, max_extracted_bytes=1 << 30,
                    on_removed=removed.append if removed is not None else None)
    s.load_all()
    return s


def volume(value: int, shape=(24, 20, 16)) -> Volume:
    data = np.full(shape, value, np.int16)
    data[0, 0, 0] = -1000  # a range, as a real scan has
    return Volume(data=data, spacing=(1.0, 1.0, 1.0), modality="CT")


def test_another_replicas_upload_is_seen_and_read_on_first_use(tmp_path):
    a, b = replica(tmp_path), replica(tmp_path)
    rec = a.save(volume(100), fmt="test", name="one", source="test")
    assert b.get(rec.id) is None
    b.refresh()  # GET /volumes: listed without its voxels
    listed = b.get(rec.id)
    assert listed is not None and listed.volume is None and listed.describe()["name"] == "one"
    seen = b.lookup(rec.id)  # a render: the voxels are read now
    np.testing.assert_array_equal(seen.volume.data, rec.volume.data)
    c = replica(tmp_path)  # a replica starting later knows it without reading it
    assert c.get(rec.id).volume is None and c.lookup(rec.id).volume.shape == rec.volume.shape


def test_a_volumes_illumination_states_go_with_it_on_any_replica(tmp_path):
    """The folder of a volume's stored illumination states (voxlight/illumination_store.py) is made
    when the volume is first used and removed with the volume, by whichever replica deletes it;
    a start-up removes the folders of volumes that are gone."""
    a, b = replica(tmp_path), replica(tmp_path)
    rec = a.save(volume(300), fmt="test", name="x", source="test")
    states = tmp_path / ".illumination" / rec.id
    assert states.is_dir()
    (states / "part.npz").write_bytes(b"a state")
    assert b.lookup(rec.id) is not None and b.delete(rec.id)
    assert not states.exists(), "deleted with the volume, by the other replica"
    orphan = tmp_path / ".illumination" / "gone-volume"
    orphan.mkdir()
    replica(tmp_path)  # a start-up
    assert not orphan.exists() and (tmp_path / ".illumination").is_dir()


def test_delete_on_one_replica_is_seen_by_the_others(tmp_path):
    removed_a: list[str] = []
    a, b = replica(tmp_path, removed_a), replica(tmp_path)
    rec = a.save(volume(200), fmt="test", name="x", source="test")
    assert a.lookup(rec.id) is not None and b.lookup(rec.id) is not None
    assert b.delete(rec.id)  # b stores nothing of its own: it deletes from the shared directory
    assert a.get(rec.id) is not None and removed_a == []  # a has not touched the id yet
    assert a.lookup(rec.id) is None and removed_a == [rec.id]  # its renderer releases it
    assert not a.delete(rec.id) and not b.delete(rec.id)
    other = a.save(volume(300), fmt="test", name="y", source="test")
    assert b.delete(other.id)  # never used on b at all
    a.refresh()  # a listing drops it too
    assert a.get(other.id) is None and removed_a == [rec.id, other.id]


def test_a_volume_replaced_elsewhere_is_read_again(tmp_path):
    removed: list[str] = []
    a, b = replica(tmp_path, removed), replica(tmp_path)
    vid = "series-0001"  # an id derived from where the volume came from (e.g. DICOMweb UIDs)
    a.save(volume(100), fmt="test", name="v1", source="test", volume_id=vid)
    assert a.lookup(vid).volume.data[5, 5, 5] == 100
    b.delete(vid)
    b.save(volume(900), fmt="test", name="v2", source="test", volume_id=vid)
    again = a.lookup(vid)
    assert again.volume.data[5, 5, 5] == 900 and again.meta["name"] == "v2" and removed == [vid]


def test_two_replicas_storing_the_same_volume_at_once(tmp_path):
    stores = [replica(tmp_path) for _ in range(4)]
    vid = "same-series"
    barrier = threading.Barrier(len(stores))
    results, errors = [None] * len(stores), []

    def store(i):
        try:
            barrier.wait()
            results[i] = stores[i].save(volume(700, (64, 64, 64)), fmt="test", name=f"from {i}",
                                        source="test", volume_id=vid)
        except Exception as exc:  # noqa: BLE001
            errors.append(exc)

    threads = [threading.Thread(target=store, args=(i,)) for i in range(len(stores))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    names = {r.meta["name"] for r in results}
    assert len(names) == 1  # every replica answers with the one that was stored first
    fresh = replica(tmp_path).lookup(vid)
    assert fresh.meta["name"] in names and np.all(fresh.volume.data[1:] == 700)
    assert sorted(p.name for p in tmp_path.iterdir()) == [".illumination", ".incoming", vid]
    assert list((tmp_path / ".incoming").iterdir()) == []  # the losers' copies are gone


def test_uploads_appear_whole_to_other_replicas(tmp_path):
    """A reader polling during another replica's writes never sees part of a volume."""
    writer, reader = replica(tmp_path), replica(tmp_path)
    done, seen, bad = threading.Event(), set(), []

    def poll():
        while not done.is_set():
            reader.refresh()
            for rec in reader.list():
                if rec.id in seen:
                    continue
                full = reader.lookup(rec.id)
                if full is None:
                    bad.append(f"{rec.id} listed but not readable")
                    continue
                value = int(full.meta["name"])
                if not (full.volume.shape == (96, 96, 96) and np.all(full.volume.data[1:] == value)):
                    bad.append(f"{rec.id} incomplete")
                seen.add(rec.id)

    t = threading.Thread(target=poll)
    t.start()
    ids = [writer.save(volume(v, (96, 96, 96)), fmt="test", name=str(v), source="test").id
           for v in range(1, 13)]
    done.set()
    t.join()
    assert bad == []
    reader.refresh()
    assert {r.id for r in reader.list()} >= set(ids)


def test_start_up_leaves_another_replicas_upload_alone(tmp_path):
    a = replica(tmp_path)
    live = a.workspace()
    (live / "upload.bin").write_bytes(b"uploading")
    dead = a.workspace()
    (dead / "upload.bin").write_bytes(b"left by a replica on this machine that died")
    os.close(a._owned.pop(dead))  # its process ended: the owner lock is free (tests/test_crash_safety.py kills one)
    foreign_old, foreign_new = a.workspace(), a.workspace()
    old = time.time() - STALE_WORKSPACE_S - 60
    for ws in (foreign_old, foreign_new):  # of a replica on another machine: judged by age
        os.close(a._owned.pop(ws))
        (ws / OWNER_FILE).write_text("4242 another-host\n")
        (ws / "upload.bin").write_bytes(b"another machine's upload")
    for p in (foreign_old / "upload.bin", foreign_old / OWNER_FILE, foreign_old):
        os.utime(p, (old, old))
    replica(tmp_path)  # another replica (re)starts on the same directory
    assert (live / "upload.bin").read_bytes() == b"uploading"
    assert not dead.exists() and not foreign_old.exists()
    assert (foreign_new / "upload.bin").is_file()


@pytest.mark.http
def test_replica_releases_a_volume_deleted_by_another(tmp_path):
    """Two real replicas on one directory: B renders A's upload, A deletes it, and
    B's renderer lets go of it on B's next touch of the id."""
    import nibabel as nib

    data = tmp_path / "data"
    a = ServiceProcess(data, tmp_path / "a.log", idle_refine="false").start()
    b = ServiceProcess(data, tmp_path / "b.log", idle_refine="false").start()
    try:
        x = np.linspace(-1, 1, 32)
        ball = np.where((x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2) < 0.5,
                        500, -1000).astype(np.int16)
        nib.save(nib.Nifti1Image(ball, np.eye(4)), str(tmp_path / "ball.nii.gz"))
        with open(tmp_path / "ball.nii.gz", "rb") as f:
            vid = httpx.post(a.url + "/volumes", files={"file": ("ball.nii.gz", f)}, timeout=60).json()["id"]
        frame = {"mode": "lao", "width": 32, "height": 32}
        assert httpx.get(f"{b.url}/volumes/{vid}/render", params=frame, timeout=60).status_code == 200
        before = httpx.get(b.url + "/stats", timeout=10).json()["renderer"]
        assert httpx.delete(f"{a.url}/volumes/{vid}", timeout=10).status_code == 204
        r = httpx.get(f"{b.url}/volumes/{vid}/render", params=frame, timeout=60)
        assert r.status_code == 404 and "unknown volume" in r.json()["detail"]
        deadline = time.monotonic() + 10
        while True:
            after = httpx.get(b.url + "/stats", timeout=10).json()["renderer"]
            if after["volumes"] < before["volumes"]:
                break
            assert time.monotonic() < deadline, (before, after)
            time.sleep(0.1)
        assert after["gpu_bytes"] < before["gpu_bytes"]
    finally:
        a.stop()
        b.stop()
