"""The same DICOM series is one volume (issue 24): an upload of a series the service holds (the
same Series Instance UID and the same instances), its DICOMweb fetch and the copy that
`voxlight render --server` uploads resolve to one id, and the CLI's copy is removed after use.

You should see: a second upload of a series answered 200 with the first one's id (a subset of
its instances is another volume, 201); a DICOMweb open of an uploaded series answered with the
upload's volume without an instance transferred, and an upload of a fetched series answered
with the fetched one; `render --server` deleting the copy it uploaded (kept with `keep`), and
leaving a series the service held before alone.
"""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

import httpx
import pytest

from dicom_series import small_stack
from hostile_pacs import HostilePacs
from service_process import ServiceProcess
from voxlight.service.dicomweb import volume_id

pytestmark = pytest.mark.http
SMALL = {"width": 32, "height": 32, "mode": "diffuse"}


def zipped(files) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for f in files:
            zf.write(f, Path(f).name)
    return buf.getvalue()


def upload(c: httpx.Client, files) -> httpx.Response:
    return c.post("/volumes", files={"file": ("series.zip", zipped(files), "application/zip")})


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return small_stack(tmp_path_factory.mktemp("stack"), seed="same-series", n=5)


@pytest.fixture()
def pacs(stack):
    p = HostilePacs(stack)
    yield p
    p.stop()


def serve(tmp_path, pacs):
    return ServiceProcess(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                          dicomweb_sources=json.dumps({"pacs": {"url": pacs.url}}))


def test_an_upload_of_a_stored_series_is_that_volume(tmp_path, stack, pacs):
    with serve(tmp_path, pacs) as s, httpx.Client(base_url=s.url, timeout=60) as c:
        first = upload(c, stack["files"])
        assert first.status_code == 201, first.text
        again = upload(c, list(reversed(stack["files"])))
        assert again.status_code == 200 and again.json()["id"] == first.json()["id"], again.text
        assert first.json()["header"]["series_key"] == again.json()["header"]["series_key"]
        part = upload(c, stack["files"][:4])  # not the same instances: another volume
        assert part.status_code == 201 and part.json()["id"] != first.json()["id"]
        assert len([v for v in c.get("/volumes").json() if v["id"] != "demo"]) == 2


def test_a_dicomweb_open_and_an_upload_of_one_series_resolve_to_one_id(tmp_path, stack, pacs):
    path = f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}"
    with serve(tmp_path, pacs) as s, httpx.Client(base_url=s.url, timeout=60) as c:
        uploaded = upload(c, stack["files"]).json()["id"]
        opened = c.post(path, params={"wait": 30})
        assert opened.status_code in (200, 201) and opened.json()["id"] == uploaded, opened.text
        assert not [p for p in pacs.paths if "/instances/" in p], "nothing transferred for a stored series"
        asked = len(pacs.paths)
        listed = c.get(f"/dicomweb/pacs/studies/{pacs.study}/series").json()
        assert listed[0]["volume_id"] == uploaded and listed[0]["state"] == "ready"  # the id it is stored under
        dw_id = volume_id("pacs", pacs.study, pacs.series)
        assert c.get(f"/volumes/{dw_id}").json()["id"] == uploaded  # its DICOMweb id names the upload
        again = c.post(path, params={"wait": 30})
        assert again.status_code == 200 and again.json()["id"] == uploaded
        assert not [p for p in pacs.paths[asked:] if p.endswith("/metadata")], "a later open asks the PACS nothing"
        assert c.get(f"/volumes/{uploaded}/render", params=SMALL).status_code == 200
        assert c.delete(f"/volumes/{uploaded}").status_code == 204
        fetched = c.post(path, params={"wait": 30})  # not stored now: fetched under its DICOMweb id
        assert fetched.status_code == 201 and fetched.json()["id"].startswith("dw-"), fetched.text
        vid = fetched.json()["id"]
        for _ in range(100):  # it is written to disk just after its 201
            if (s.data_dir / vid / "meta.json").exists():
                break
            import time

            time.sleep(0.05)
        again = upload(c, stack["files"])
        assert again.status_code == 200 and again.json()["id"] == vid, again.text


def test_a_replica_joining_a_fetch_that_finds_the_series_stored_answers_with_the_record(tmp_path, stack, pacs):
    """Replica A's fetch finds the series stored already (an upload); replica B, which joined it while
    the metadata arrived, answers 200 with that volume at once, not 202 and the record on a later poll."""
    import threading
    import time

    path = f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}"
    sources = json.dumps({"pacs": {"url": pacs.url}})
    a = ServiceProcess(tmp_path / "data", tmp_path / "a.log", fake_renderer=True, idle_refine="false",
                       dicomweb_sources=sources)
    b = ServiceProcess(tmp_path / "data", tmp_path / "b.log", fake_renderer=True, idle_refine="false",
                       dicomweb_sources=sources)
    with a, b, httpx.Client(base_url=a.url, timeout=60) as ca, httpx.Client(base_url=b.url, timeout=60) as cb:
        uploaded = upload(ca, stack["files"]).json()["id"]
        pacs.mode["metadata"], pacs.trickle_s = "trickle", 0.05  # A's fetch holds in its metadata
        opened = ca.post(path, params={"wait": 0})
        assert opened.status_code == 202, opened.text
        vid = opened.json()["id"]
        for _ in range(100):  # B sees A's fetch (its marker)
            if cb.get(f"/volumes/{vid}").json().get("state") == "fetching":
                break
            time.sleep(0.05)
        answers = []
        join = threading.Thread(target=lambda: answers.append(cb.post(path, params={"wait": 30})))
        join.start()
        time.sleep(0.5)
        pacs.trickle_s = 0  # let the metadata go: A finds the series stored, nothing transferred
        join.join(60)
        joined = answers[0]
        assert joined.status_code == 200, (joined.status_code, joined.text)
        assert joined.json()["id"] == uploaded and joined.json()["state"] == "ready"
        assert not [p for p in pacs.paths if "/instances/" in p]


def test_the_clis_copy_is_removed_after_use_unless_kept(tmp_path, stack, pacs, capsys):
    from voxlight.client import render_via_server

    folder = Path(stack["files"][0]).parent
    with serve(tmp_path, pacs) as s, httpx.Client(base_url=s.url, timeout=60) as c:
        assert render_via_server(s.url, str(folder), str(tmp_path / "a.png"), SMALL) == 0
        vid = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["volume"]
        assert c.get(f"/volumes/{vid}").status_code == 404, "the uploaded copy is deleted after use"
        assert render_via_server(s.url, str(folder), str(tmp_path / "b.png"), SMALL, keep=True) == 0
        kept = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["volume"]
        assert kept == vid and c.get(f"/volumes/{kept}").status_code == 200
        # the series is stored now: a later --server run renders it and leaves it alone
        assert render_via_server(s.url, str(folder), str(tmp_path / "c.png"), SMALL) == 0
        assert c.get(f"/volumes/{kept}").status_code == 200
