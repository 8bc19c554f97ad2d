"""No patient data in answers or logs (issue 13, defect 7).

Every upload here carries a patient's name and number where a careless message
would echo it: in zip member names, in a DICOM header field that should hold
numbers, in a raw+JSON sidecar, and in a file that is not what its name says;
the access log gets them in query strings.  (The default volume *name* rule is
the issue 12 work; its test lives there.)

You should see: each upload refused with a 4xx that names the problem (the
field, the format) but never the name or number, and the access log showing
width=32 but session=*** and preset=***.
"""

from __future__ import annotations

import io
import json
import zipfile

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from test_service import _dicom_series, _phantom

PATIENT = ("Doe^Jane", "PHI-12345")


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("phi")
    s = ServiceProcess(d / "data", d / "server.log", idle_refine="false")
    s.log_level = "info"  # with access lines
    s.start()
    yield s
    s.stop()


def _no_phi(text: str) -> None:
    for word in (*PATIENT, "Doe", "Jane", "12345"):
        assert word not in text, text


def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def _post(server, data: bytes, filename: str = "upload.zip") -> httpx.Response:
    return httpx.post(server.url + "/volumes", files={"file": (filename, data)}, timeout=60)


def test_a_dicom_field_holding_a_name_is_named_not_echoed(server, tmp_path):
    import pydicom

    folder = tmp_path / "s"
    _dicom_series(folder, _phantom((8, 8, 4)))
    members = {}
    for i, f in enumerate(sorted(folder.iterdir())):
        ds = pydicom.dcmread(f)
        if i == 1:  # a slice whose position holds text
            ds["ImagePositionPatient"].VR = "LO"
            ds.ImagePositionPatient = f"{PATIENT[0]} {PATIENT[1]}"
        out = io.BytesIO()
        ds.save_as(out, enforce_file_format=True)
        members[f"{PATIENT[0]}_{PATIENT[1]}/IM{i:04d}"] = out.getvalue()
    r = _post(server, _zip(members))
    assert r.status_code == 400, r.text
    assert "ImagePositionPatient" in r.json()["detail"]
    _no_phi(r.text)


def test_a_corrupt_member_is_refused_without_its_name(server):
    r = _post(server, _zip({f"{PATIENT[0]}_{PATIENT[1]}.nii.gz": b"\x1f\x8b not really gzip"}))
    assert 400 <= r.status_code < 500 and "nii.gz" in r.json()["detail"], r.text
    _no_phi(r.text)
    r = _post(server, _zip({"a.mhd": f"ObjectType = Image\nNDims = 3\nDimSize = 4 4 4\nElementType = MET_SHORT\n"
                                     f"ElementDataFile = {PATIENT[0]}.raw\n".encode()}))
    assert 400 <= r.status_code < 500, r.text
    _no_phi(r.text)


def test_a_sidecar_value_is_not_echoed(server):
    sidecar = {"data_file": "v.raw", "dims_xyz": [4, 4, 4], "dtype": "int16", "spacing_mm": [1, 1, PATIENT[0]],
               "modality": "CT"}
    r = _post(server, _zip({"v.raw": np.zeros(64, "<i2").tobytes(), "v.json": json.dumps(sidecar).encode()}))
    assert r.status_code == 400 and "spacing" in r.json()["detail"], r.text
    _no_phi(r.text)


def test_the_access_log_masks_query_values(server):
    with httpx.Client(base_url=server.url, timeout=60) as c:
        r = c.get("/volumes/demo/render", params={"width": 32, "height": 32, "session": f"{PATIENT[1]}",
                                                  "preset": PATIENT[0]})
        assert r.status_code == 422  # its detail names the preset back to the client that sent it
        ok = c.get("/volumes/demo/render", params={"width": 32, "height": 32, "session": PATIENT[1]})
        assert ok.status_code == 200
    log = server.log_path.read_text(errors="replace")
    assert "width=32&height=32&session=***" in log, log[-2000:]
    _no_phi(log)
