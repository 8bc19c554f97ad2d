"""What a crash leaves, and what a retry after it gets (issue 13, defects 6 and 10).

Each crash is real: a child process runs the store and is ended by `os._exit`
(like `kill -9`: nothing is cleaned up) at the moment named.

You should see: a zip unpacked inside the upload's work space (never in the
system's temporary directory), a dead process's work space removed at the next
start-up on this machine while a live process's work space is kept, and an
upload retried with its Idempotency-Key answered with the first upload's
record, also after a crash between the volume's rename and its 201.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from test_service import _dicom_series, _phantom, _zip
from voxlight.service.app import create_app
from voxlight.service.settings import Settings
from voxlight.service.store import VolumeStore

TESTS = Path(__file__).resolve().parent


def _store(data: Path) -> VolumeStore:
    s = VolumeStore(data, max_voxels=1 << 24, max_extracted_bytes=1 << 30)
    s.load_all()
    return s


def _series_zip(tmp: Path) -> Path:
    _dicom_series(tmp / "series", _phantom())
    return _zip(tmp / "series.zip", tmp / "series")


def _child(script: str, tmp: Path, **env) -> subprocess.Popen:
    code = textwrap.dedent(script)
    return subprocess.Popen([sys.executable, "-c", code], cwd=TESTS,
                            env={**os.environ, "PYTHONPATH": str(TESTS), **env})


def _files(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.is_file()]


def test_a_crash_during_zip_ingest_leaves_no_dicom_after_restart(tmp_path):
    archive = _series_zip(tmp_path)
    data, systmp = tmp_path / "data", tmp_path / "systmp"
    systmp.mkdir()
    child = _child(f"""
        import os, shutil
        from pathlib import Path
        import voxlight.io.loader as loader
        from voxlight.service.store import VolumeStore

        def crash(folder, *a, **k):  # the zip is unpacked: die before anything cleans up
            assert any(folder.rglob("*.dcm"))
            os._exit(9)

        loader._load_folder = crash
        store = VolumeStore(Path({str(data)!r}), max_voxels=1 << 24, max_extracted_bytes=1 << 30)
        store.load_all()
        ws = store.workspace()
        shutil.copy({str(archive)!r}, ws / "upload.bin")
        store.ingest(ws / "upload.bin", "series.zip")
    """, tmp_path, TMPDIR=str(systmp))
    assert child.wait(60) == 9
    assert _files(systmp) == [], "the zip was unpacked into the system's temporary directory"
    left = [p for p in _files(data) if p.suffix == ".dcm"]
    assert left  # the crash left the unpacked series in the work space ...
    _store(data)  # ... and the next start-up removes it (the work space's owner is dead)
    assert _files(data / ".incoming") == []


def test_a_live_work_space_is_kept_and_a_dead_one_removed_at_once(tmp_path):
    data = tmp_path / "data"
    live = _child(f"""
        import time
        from pathlib import Path
        from voxlight.service.store import VolumeStore
        store = VolumeStore(Path({str(data)!r}), max_voxels=1 << 24, max_extracted_bytes=1 << 30)
        store.load_all()
        ws = store.workspace()
        (ws / "upload.bin").write_bytes(b"a patient's slices")
        print(ws, flush=True)
        time.sleep(120)
    """, tmp_path)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not list((data / ".incoming").glob("*/upload.bin")):
            time.sleep(0.05)
        (ws,) = [p.parent for p in (data / ".incoming").glob("*/upload.bin")]
        other = _store(data)  # another replica starting: the upload in progress is left alone
        assert (ws / "upload.bin").is_file()
        other.release_workspace(other.workspace())  # an upload here sweeps too: still kept
        assert (ws / "upload.bin").is_file()
        live.send_signal(signal.SIGKILL)
        live.wait(10)
        _store(data)  # the owner died a moment ago: removed now, not after STALE_WORKSPACE_S
        assert not ws.exists()
    finally:
        live.kill()
        live.wait(10)


# --------------------------------------------------------------------------- Idempotency-Key
@pytest.fixture()
def client(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=FakeRenderer)
    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


def _nifti(value: int) -> bytes:
    import nibabel as nib

    a = np.full((12, 12, 12), -1000, np.int16)
    a[4:8, 4:8, 4:8] = value
    return nib.Nifti1Image(a, np.eye(4)).to_bytes()


def test_a_retried_upload_with_its_key_gets_the_first_record(client):
    one, two = _nifti(300), _nifti(900)
    key = {"Idempotency-Key": "upload-7f3c2e"}
    first = client.post("/volumes", files={"file": ("a.nii", one)}, headers=key)
    again = client.post("/volumes", files={"file": ("a.nii", one)}, headers=key)
    assert first.status_code == again.status_code == 201, (first.text, again.text)
    assert again.json() == first.json()
    assert [v["id"] for v in client.get("/volumes").json()] == [first.json()["id"]]
    other = client.post("/volumes", files={"file": ("a.nii", two)}, headers=key)
    assert other.status_code == 422 and "different file" in other.json()["detail"]
    fresh = client.post("/volumes", files={"file": ("a.nii", one)}, headers={"Idempotency-Key": "another"})
    assert fresh.status_code == 201 and fresh.json()["id"] != first.json()["id"]
    bad = client.post("/volumes", files={"file": ("a.nii", one)}, headers={"Idempotency-Key": "a b"})
    assert bad.status_code == 400 and "Idempotency-Key" in bad.json()["detail"]
    # once the first is deleted, the key stores the file again
    assert client.delete(f"/volumes/{first.json()['id']}").status_code == 204
    after = client.post("/volumes", files={"file": ("a.nii", one)}, headers=key)
    assert after.status_code == 201 and after.json()["id"] != first.json()["id"]


def test_a_crash_between_rename_and_answer_is_not_stored_twice(tmp_path):
    data = tmp_path / "data"
    upload = tmp_path / "a.nii"
    upload.write_bytes(_nifti(500))
    child = _child(f"""
        import os, shutil
        from pathlib import Path
        import voxlight.service.store as store_mod
        from voxlight.service.store import VolumeStore

        data = Path({str(data)!r})
        real_rename = os.rename

        def rename_then_die(src, dst):
            real_rename(src, dst)
            if Path(dst).parent == data and store_mod.valid_id(Path(dst).name):
                os._exit(9)  # the volume is complete on disk; its 201 never went out

        store_mod.os.rename = rename_then_die
        store = VolumeStore(data, max_voxels=1 << 24, max_extracted_bytes=1 << 30)
        store.load_all()
        ws = store.workspace()
        shutil.copy({str(upload)!r}, ws / "upload.bin")
        store.ingest(ws / "upload.bin", "a.nii", idempotency_key="retry-me")
    """, tmp_path)
    assert child.wait(60) == 9
    stored = [d.name for d in data.iterdir() if not d.name.startswith(".")]
    assert len(stored) == 1  # it was complete: an acknowledged-or-not upload is never half there
    store = _store(data)  # the restart, then the client's retry
    ws = store.workspace()
    (ws / "upload.bin").write_bytes(upload.read_bytes())
    rec = store.ingest(ws / "upload.bin", "a.nii", idempotency_key="retry-me")
    assert rec.id == stored[0]
    assert [d.name for d in data.iterdir() if not d.name.startswith(".")] == stored
