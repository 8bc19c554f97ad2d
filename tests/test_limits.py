"""Bounded bodies, transfer functions and ingest (issue 13, defect 3).

You should see, against the real server: a JSON body over VOXLIGHT_MAX_BODY_BYTES
answered 413 before it is read (by Content-Length, and chunked as soon as it
passes the limit), a transfer function over the documented maximum of points a
422 naming it, a zip that expands to a 300 MB `.dcm` of zeros refused in a
second or two from its first bytes (it was no answer within 120 s), and an
upload that takes longer than VOXLIGHT_INGEST_TIMEOUT_S refused with 413.
"""

from __future__ import annotations

import json
import time
import zipfile
from pathlib import Path

import pytest

from service_process import ServiceProcess
from test_service import _dicom_series, _phantom, _zip
from voxlight.service.store import UploadError, VolumeStore
from voxlight.transfer import MAX_POINTS

SMALL = {"width": 32, "height": 32}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("limits")
    s = ServiceProcess(d / "data", d / "server.log", idle_refine="false", max_body_bytes=1 << 20).start()
    yield s
    s.stop()


def _tf(n: int) -> dict:
    return {"points": [[-1000 + i, 1, 1, 1, 0.01] for i in range(n)]}


def test_a_json_body_over_the_limit_is_413_before_it_is_read(client):
    body = json.dumps({**SMALL, "tf": _tf(120_000)}).encode()
    assert len(body) > 1 << 21
    t0 = time.perf_counter()
    r = client.post("/volumes/demo/render", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "limit of 1048576 bytes" in r.json()["detail"], r.text
    assert time.perf_counter() - t0 < 5

    def chunks():  # no Content-Length: stopped once past the limit
        for i in range(0, len(body), 65536):
            yield body[i:i + 65536]

    r = client.post("/volumes/demo/render", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "exceeds the limit" in r.json()["detail"], r.text
    assert client.get("/healthz").status_code == 200
    ok = client.post("/volumes/demo/render", json={**SMALL, "tf": _tf(MAX_POINTS)})
    assert ok.status_code == 200, ok.text


def test_a_transfer_function_over_the_maximum_of_points_is_422(client):
    r = client.post("/volumes/demo/render", json={**SMALL, "tf": _tf(MAX_POINTS + 1)})
    assert r.status_code == 422, r.text
    assert f"at most {MAX_POINTS} control points" in r.json()["detail"]


def test_a_zip_of_zeros_is_refused_from_its_first_bytes(client, tmp_path):
    bomb = tmp_path / "zeros.zip"
    zero = bytes(1 << 20)
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as zf, zf.open("slice.dcm", "w", force_zip64=True) as f:
        for _ in range(300):
            f.write(zero)
    assert bomb.stat().st_size < 1 << 20
    t0 = time.perf_counter()
    with open(bomb, "rb") as fh:
        r = client.post("/volumes", files={"file": ("series.zip", fh)}, timeout=60)
    took = time.perf_counter() - t0
    assert r.status_code == 400 and "no dicom image files" in r.json()["detail"].lower(), r.text
    assert took < 15, took


def test_an_upload_that_takes_too_long_to_read_is_413(tmp_path):
    folder = tmp_path / "dicom"
    _dicom_series(folder, _phantom())
    archive = _zip(tmp_path / "series.zip", folder)
    store = VolumeStore(tmp_path / "data", max_voxels=1 << 24, max_extracted_bytes=1 << 30, ingest_timeout_s=1e-4)
    store.load_all()
    ws = store.workspace()
    (ws / "upload.bin").write_bytes(archive.read_bytes())
    with pytest.raises(UploadError) as err:
        store.ingest(ws / "upload.bin", "series.zip")
    assert err.value.status == 413 and "longer than the limit of 0.0001 s" in err.value.detail
    assert not ws.exists()  # its work space is gone
    patient = VolumeStore(tmp_path / "data2", max_voxels=1 << 24, max_extracted_bytes=1 << 30,
                          ingest_timeout_s=60)
    patient.load_all()
    ws = patient.workspace()
    (ws / "upload.bin").write_bytes(archive.read_bytes())
    assert patient.ingest(ws / "upload.bin", "series.zip").volume.shape == (20, 24, 28)


def test_the_dicom_sniff_takes_real_slices_and_refuses_others(tmp_path):
    from voxlight.io.dicom import looks_like_dicom

    folder = tmp_path / "d"
    _dicom_series(folder, _phantom((8, 8, 2)))
    for f in folder.iterdir():
        assert looks_like_dicom(f.read_bytes()[:132])
        assert looks_like_dicom(f.read_bytes()[128 + 4:][:132])  # the same data set without its preamble
    assert not looks_like_dicom(bytes(132))
    assert not looks_like_dicom(b"PK\x03\x04" + bytes(128))
    assert not looks_like_dicom(Path(__file__).read_bytes()[:132])
