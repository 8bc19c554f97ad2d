"""Series straight from a real Orthanc PACS over DICOMweb (QIDO-RS / WADO-RS).

You should see: the studies and series of a real Orthanc (Debian's `orthanc` +
`orthanc-dicomweb`, started here on a free loopback port with its own storage
and configuration) listed through voxlight; a series opened by source + UIDs
equal to the same files loaded as an upload (CT head written from the NIfTI,
and the TotalSegmentator JPEG 2000 slices); a second open answered from the
store without a request to Orthanc (counted in Orthanc's own log); concurrent
opens causing one fetch; `fetching` reported with progress and renders of a
fetching volume answered 503 + Retry-After; series that are not volumes, unknown
UIDs, unknown sources and URLs where a source name belongs refused with a JSON
4xx; PACS faults (down, slow, 500, 401, truncated multipart, an undecodable
instance, Orthanc killed mid-fetch) answered 502/504 with nothing half-stored,
and a later retry working; passthrough checked against an Orthanc with
authentication (right and wrong credentials, with and without voxlight's own
API key); and no patient name, ID, birth date or UID in the service log.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from dicom_series import PHI, series_from_nifti, single_xray, small_stack, synthetic_series, totalseg_series
from orthanc import FaultProxy, Orthanc, dicomweb_plugin, free_port, orthanc_binary
from test_service import Server, assert_problem

pytestmark = pytest.mark.http
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
USER, PASSWORD = "alice", "s3cret-pw"
SMALL = {"width": 48, "height": 48}


def _need_orthanc():
    if orthanc_binary() and dicomweb_plugin():
        return
    msg = "Orthanc with its DICOMweb plugin is not installed (apt-get install orthanc orthanc-dicomweb)"
    if IN_CI:
        pytest.fail(msg)
    pytest.skip(msg)


def basic(user: str, pw: str) -> str:
    return "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def series(shared_data, tmp_path_factory):
    d = tmp_path_factory.mktemp("series")
    out = {
        "head": series_from_nifti(shared_data / "ct_head_cthead" / "cthead.nii.gz", d / "head"),
        "j2k": totalseg_series(shared_data / "ct_abdomen_totalseg" / "dicom", d / "j2k"),
        "xray": single_xray(d / "xray"),
        "localizer": small_stack(d / "loc", seed="loc", extra="localizer"),
        "oblique": small_stack(d / "obl", seed="obl", extra="oblique"),
        "stack": small_stack(d / "stack", seed="stack"),
        "concurrent": small_stack(d / "conc", seed="conc", n=16),
        "slow": small_stack(d / "slow", seed="slow", n=16),
        "faulty": small_stack(d / "faulty", seed="faulty"),
        "big": synthetic_series(d / "big", 512, 512, 32, seed="big"),
        "broken": small_stack(d / "broken", seed="broken"),
    }
    import pydicom  # one instance of "broken" has half its pixel data: it cannot be decoded

    f = out["broken"]["files"][5]
    ds = pydicom.dcmread(str(f))
    ds.PixelData = ds.PixelData[: len(ds.PixelData) // 2]
    ds.save_as(str(f), enforce_file_format=True)
    return out


@pytest.fixture(scope="module")
def orthanc(series, tmp_path_factory):
    _need_orthanc()
    o = Orthanc(tmp_path_factory.mktemp("orthanc")).start()
    try:
        o.upload([f for s in series.values() for f in s["files"]])
        yield o
    finally:
        o.stop()


@pytest.fixture(scope="module")
def auth_orthanc(series, tmp_path_factory):
    _need_orthanc()
    o = Orthanc(tmp_path_factory.mktemp("orthanc-auth"), users={USER: PASSWORD}).start()
    try:
        o.upload(series["stack"]["files"] + series["head"]["files"][:4])
        yield o
    finally:
        o.stop()


@pytest.fixture(scope="module")
def proxy(orthanc):
    p = FaultProxy(orthanc.url).start()
    yield p
    p.stop()


def _sources(orthanc, auth_orthanc, proxy) -> dict:
    return {
        "pacs": {"url": orthanc.dicomweb},
        "flaky": {"url": proxy.url + "/dicom-web"},
        "down": {"url": f"http://127.0.0.1:{free_port()}/dicom-web"},
        "secure": {"url": auth_orthanc.dicomweb, "auth": "basic", "user_env": "VOXTEST_PACS_USER",
                   "password_env": "VOXTEST_PACS_PASSWORD"},
        "wrongpw": {"url": auth_orthanc.dicomweb, "auth": "basic", "user_env": "VOXTEST_PACS_USER",
                    "password_env": "VOXTEST_PACS_WRONG"},
        "noauth": {"url": auth_orthanc.dicomweb},
        "pt": {"url": auth_orthanc.dicomweb, "auth": "passthrough"},
    }


@pytest.fixture(scope="module")
def pacs_env():
    env = {"VOXTEST_PACS_USER": USER, "VOXTEST_PACS_PASSWORD": PASSWORD, "VOXTEST_PACS_WRONG": "nope"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield env
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def server(orthanc, auth_orthanc, proxy, pacs_env, tmp_path_factory):
    d = tmp_path_factory.mktemp("dicomweb-service")
    s = Server(d / "data", d / "server.log", idle_refine="false", max_voxels=8_000_000,
               dicomweb_sources=json.dumps(_sources(orthanc, auth_orthanc, proxy)),
               dicomweb_timeout_s=3, dicomweb_parallel=4, dicomweb_auth_cache_s=30).start()
    yield s
    s.stop()


def series_path(source: str, s: dict) -> str:
    return f"/dicomweb/{source}/studies/{s['study']}/series/{s['series']}"


def open_series(client, source: str, s: dict, wait: float = 60, **kw) -> httpx.Response:
    return client.post(series_path(source, s), params={"wait": wait}, **kw)


def wait_state(client, vid: str, timeout: float = 60, **kw) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rec = client.get(f"/volumes/{vid}", **kw).json()
        if rec["state"] != "fetching":
            return rec
        time.sleep(0.1)
    raise AssertionError(f"volume {vid} still fetching after {timeout} s")


def stored(server, vid: str, timeout: float = 30):
    """The volume as the service stored it (voxels, geometry); it is written just after it is served."""
    d = server.data_dir / vid
    deadline = time.monotonic() + timeout
    while not (d / "meta.json").is_file():
        assert time.monotonic() < deadline, f"volume {vid} never reached the data directory"
        time.sleep(0.05)
    meta = json.loads((d / "meta.json").read_text())
    return np.load(d / "volume.npy"), meta


def assert_same_volume(server, vid: str, vol, direction: bool = True) -> None:
    """Voxels (LPS), spacing, origin and -- for the same files -- the files' own direction cosines."""
    data, meta = stored(server, vid)
    g = meta["geometry"]
    assert data.shape == vol.data.shape
    np.testing.assert_array_equal(data, vol.data)
    np.testing.assert_allclose(g["spacing"], vol.spacing, atol=1e-6)
    if direction:
        np.testing.assert_allclose(g["direction"], vol.direction, atol=1e-6)
    np.testing.assert_allclose(g["origin"], vol.origin, atol=1e-4)


def instance_gets(orthanc, s: dict) -> list[str]:
    """Orthanc's log: the instance retrievals of one series."""
    return [p for m, p in orthanc.requests() if m == "GET" and s["series"] in p and "/instances/" in p]


def metadata_gets(orthanc, s: dict) -> int:
    return sum(1 for m, p in orthanc.requests() if m == "GET" and s["series"] in p and p.endswith("/metadata"))


# --------------------------------------------------------------------------- browse
def test_sources_and_browse(client, series):
    names = {s["name"]: s["auth"] for s in client.get("/dicomweb").json()}
    assert names["pacs"] == "none" and names["pt"] == "passthrough" and names["secure"] == "basic"
    assert "url" not in json.dumps(client.get("/dicomweb").json())  # internal addresses stay private

    studies = client.get("/dicomweb/pacs/studies", params={"PatientID": PHI["PatientID"]}).json()
    assert [s["study"] for s in studies] == [series["head"]["study"]]
    st = studies[0]
    assert st["patient_name"] == PHI["PatientName"] and st["modalities"] == ["CT"]
    assert st["instances"] == 113 and st["date"] == "20240102"
    assert len(client.get("/dicomweb/pacs/studies", params={"StudyDate": "20240101-20240103"}).json()) >= 2
    assert client.get("/dicomweb/pacs/studies", params={"PatientID": "nobody"}).json() == []

    head = client.get(f"/dicomweb/pacs/studies/{series['head']['study']}/series").json()
    assert len(head) == 1 and head[0]["series"] == series["head"]["series"]
    assert head[0]["modality"] == "CT" and head[0]["instances"] == 113 and head[0]["volume"] is True
    assert head[0]["description"] == "Head 2.0" and head[0]["volume_id"].startswith("dw-")
    xray = client.get(f"/dicomweb/pacs/studies/{series['xray']['study']}/series").json()
    assert xray[0]["volume"] is False and "DX" in xray[0]["reason"]

    assert_problem(client.get("/dicomweb/pacs/studies", params={"StudyDate": "2024-01-02"}), 422, "StudyDate")
    assert_problem(client.get("/dicomweb/pacs/studies/1.2.3.999/series"), 404, "not found")


# --------------------------------------------------------------------------- open = upload
def test_ct_head_over_dicomweb_equals_the_files(client, server, series, orthanc, shared_data):
    from voxlight.io import load_volume

    s = series["head"]
    r = open_series(client, "pacs", s)
    assert r.status_code == 201, r.text
    rec = r.json()
    assert rec["state"] == "ready" and rec["shape"] == [256, 256, 113] and rec["modality"] == "CT"
    assert rec["spacing"] == [1.0, 1.0, 2.0] and rec["extent_mm"] == [256.0, 256.0, 226.0]
    assert rec["dicomweb"] == {**rec["dicomweb"], "source": "pacs", "study": s["study"], "series": s["series"],
                               "instances": 113}
    # named and labelled by its header as an upload is (voxlight.io.dicom.series_header)
    assert rec["name"] == "Head 2.0" and rec["header"] == {
        "description": "Head 2.0", "study_description": "voxlight test study",
        "study_instance_uid": s["study"], "series_instance_uid": s["series"],
        "series_key": rec["header"]["series_key"]}
    assert r.headers["location"] == f"/volumes/{rec['id']}"
    assert client.get(f"/volumes/{rec['id']}").json()["state"] == "ready"
    files = load_volume(Path(s["files"][0]).parent)
    assert rec["header"]["series_key"] == files.header["series_key"]  # the fetch and the files: one series
    assert_same_volume(server, rec["id"], files)
    # and the NIfTI the series was written from: the same LPS voxels and geometry (its own k axis
    # runs inferior, the slice normal superior, so only the recorded file direction differs)
    nifti = load_volume(shared_data / "ct_head_cthead" / "cthead.nii.gz")
    assert_same_volume(server, rec["id"], nifti, direction=False)
    assert len(instance_gets(orthanc, s)) == 113

    # a refined frame of that series (the real renderer)
    q = {**SMALL, "mode": "lao", "preset": "CT-Bone", "session": "dw"}
    first = client.get(f"/volumes/{rec['id']}/render", params=q)
    assert first.status_code == 200 and first.headers["content-type"] == "image/png"
    last = client.get(f"/volumes/{rec['id']}/render", params={**q, "converge": "true"})
    assert last.headers["x-converged"] == "true"
    assert int(last.headers["x-refinement-step"]) > int(first.headers["x-refinement-step"])


def test_jpeg2000_series_equals_the_files(client, server, series):
    from voxlight.io import load_volume

    s = series["j2k"]
    r = open_series(client, "pacs", s)
    assert r.status_code == 201, r.text
    assert r.json()["shape"] == [512, 512, 20]
    assert_same_volume(server, r.json()["id"], load_volume(Path(s["files"][0]).parent))


def test_second_open_and_renders_are_cache_hits(client, series, orthanc):
    s = series["stack"]
    first = open_series(client, "pacs", s)
    assert first.status_code == 201, first.text
    vid = first.json()["id"]
    n_orthanc = len(orthanc.requests())
    again = open_series(client, "pacs", s)
    assert again.status_code == 200 and again.json()["id"] == vid
    assert client.get(f"/volumes/{vid}/render", params=SMALL).status_code == 200
    assert client.get(f"/volumes/{vid}").json()["state"] == "ready"
    time.sleep(0.3)  # Orthanc's log is written as it serves
    assert len(orthanc.requests()) == n_orthanc, "a second open of a stored series must not ask the PACS"
    assert any(v["id"] == vid for v in client.get("/volumes").json())


def test_concurrent_opens_fetch_once(client, series, orthanc, proxy):
    s = series["concurrent"]
    proxy.faults = {"delay": 0.1}  # long enough for every request to arrive during the fetch
    try:
        with ThreadPoolExecutor(6) as pool:
            answers = list(pool.map(lambda _: open_series(client, "flaky", s, wait=30), range(6)))
    finally:
        proxy.faults = {}
    assert {a.status_code for a in answers} <= {200, 201}, [a.text for a in answers]
    assert sorted(a.status_code for a in answers).count(201) == 1
    assert len({a.json()["id"] for a in answers}) == 1
    assert metadata_gets(orthanc, s) == 1
    gets = instance_gets(orthanc, s)
    assert len(gets) == 16 and len(set(gets)) == 16


def test_fetching_state_and_renders_wait(client, series, proxy):
    s = series["slow"]
    proxy.faults = {"delay": 0.4}
    try:
        r = open_series(client, "flaky", s, wait=0)
        assert r.status_code == 202, r.text
        rec = r.json()
        assert rec["state"] == "fetching" and rec["id"].startswith("dw-")
        assert r.headers["retry-after"] and r.headers["location"] == f"/volumes/{rec['id']}"
        time.sleep(0.3)
        mid = client.get(f"/volumes/{rec['id']}").json()
        assert mid["state"] == "fetching" and mid["progress"]["instances_total"] == 16
        assert 0 <= mid["progress"]["instances_done"] < 16
        render = client.get(f"/volumes/{rec['id']}/render", params=SMALL)
        if render.status_code == 200:  # its first instances are in: a preview (tests/test_fetch_preview.py)
            assert "a preview while the series is fetched" in render.headers["x-voxlight-degraded"]
        else:  # none is in yet
            assert_problem(render, 503, "still being fetched")
            assert render.headers["retry-after"] == "1"
        assert rec["id"] not in {v["id"] for v in client.get("/volumes").json()}  # never listed half-done
        assert open_series(client, "flaky", s, wait=0).status_code == 202  # joins, no second fetch
    finally:
        proxy.faults = {}
    done = wait_state(client, rec["id"])
    assert done["state"] == "ready" and done["shape"] == [48, 48, 16]
    assert client.get(f"/volumes/{rec['id']}/render", params=SMALL).status_code == 200
    assert sum(1 for k, p in proxy.seen if k == "metadata" and s["series"] in p) == 1


# --------------------------------------------------------------------------- not volumes, bad names
def test_series_that_are_not_volumes(client, series, orthanc):
    assert_problem(open_series(client, "pacs", series["xray"]), 422, "not a volume", "DX")
    assert_problem(open_series(client, "pacs", series["oblique"]), 422, "not a volume", "orientation")
    assert not instance_gets(orthanc, series["oblique"]), "refused from the metadata, before any transfer"

    loc = open_series(client, "pacs", series["localizer"])  # a flagged scout is left out, as in uploads
    assert loc.status_code == 201, loc.text
    assert loc.json()["shape"] == [48, 48, 12] and loc.json()["dicomweb"]["localizers_skipped"] == 1
    assert len(instance_gets(orthanc, series["localizer"])) == 12


def test_limits(client, series, orthanc):
    r = open_series(client, "pacs", series["big"])
    assert_problem(r, 413, "voxels", "limit")
    assert not instance_gets(orthanc, series["big"])


def test_byte_limit_stops_the_transfer(series, orthanc, tmp_path):
    s = series["head"]  # 15 MB of instances against a 2 MB limit
    srv = Server(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                 max_upload_bytes=2 << 20, dicomweb_parallel=2,
                 dicomweb_sources=json.dumps({"pacs": {"url": orthanc.dicomweb}})).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            before = len(instance_gets(orthanc, s))
            assert_problem(open_series(c, "pacs", s), 413, "larger than the limit of 2097152 bytes")
            time.sleep(0.3)
            assert len(instance_gets(orthanc, s)) - before < 113 // 2, "the transfer must stop at the limit"
            vid = c.get(f"/dicomweb/pacs/studies/{s['study']}/series").json()[0]["volume_id"]
            assert c.get(f"/volumes/{vid}").json()["state"] == "failed"
            assert not (srv.data_dir / vid).exists()
    finally:
        srv.stop()


def test_unknown_names_and_no_foreign_hosts(client, series):
    s = series["stack"]
    assert_problem(open_series(client, "nosuch", s), 404, "unknown DICOMweb source", "pacs")
    assert_problem(client.post(f"/dicomweb/pacs/studies/{s['study']}/series/1.2.999.1", params={"wait": 30}),
                   404, "not found")
    assert_problem(client.post(f"/dicomweb/pacs/studies/1.2.999.2/series/{s['series']}", params={"wait": 30}),
                   404, "not found")
    assert_problem(client.post("/dicomweb/pacs/studies/1.2.x%20or%201/series/1.2"), 422, "study")
    assert_problem(client.post("/dicomweb/pacs/studies/..%2F..%2Fsystem/series/1.2"), 404)  # no such route
    assert_problem(client.get("/volumes/dw-0123456789"), 404, "unknown volume")

    # a URL where a source name belongs: refused, and the host it names is never contacted
    listener = socket.socket()
    listener.bind(("127.0.0.1", 0))
    listener.listen(8)
    listener.settimeout(0.5)
    port = listener.getsockname()[1]
    try:
        for source in (f"http:%2F%2F127.0.0.1:{port}%2Fdicom-web", f"127.0.0.1:{port}", f"http://127.0.0.1:{port}"):
            r = client.post(f"/dicomweb/{source}/studies/{s['study']}/series/{s['series']}")
            assert r.status_code in (404, 422) and "detail" in r.json(), (source, r.status_code, r.text)
        r = client.post(series_path("nosuch", s), params={"url": f"http://127.0.0.1:{port}/dicom-web"})
        assert r.status_code == 404
        r = client.get("/dicomweb/pacs/studies", params={"url": f"http://127.0.0.1:{port}"})
        assert r.status_code == 200
        with pytest.raises(socket.timeout):
            listener.accept()
    finally:
        listener.close()


# --------------------------------------------------------------------------- faults
def test_pacs_faults_answer_502_504_and_a_retry_works(client, server, series, proxy):
    s = series["faulty"]
    vid = None
    cases = [
        ({"status": {"metadata": 500}}, 502, ["answered 500"]),
        ({"status": {"instance": 500}}, 502, ["answered 500"]),
        ({"status": {"metadata": 401}}, 502, ["refused voxlight's credentials"]),
        ({"truncate": True}, 502, ["truncated multipart"]),
        ({"delay": 4.0}, 504, ["did not answer within 3 s"]),
    ]
    for faults, status, words in cases:
        proxy.faults = faults
        try:
            r = open_series(client, "flaky", s)
        finally:
            proxy.faults = {}
        assert_problem(r, status, *words)
        vid = vid or client.get(f"/dicomweb/flaky/studies/{s['study']}/series").json()[0]["volume_id"]
        rec = client.get(f"/volumes/{vid}").json()
        assert rec["state"] == "failed" and rec["status"] == status and rec["reason"] == r.json()["detail"]
        assert_problem(client.get(f"/volumes/{vid}/render", params=SMALL), status, "fetching the series failed")
        assert vid not in {v["id"] for v in client.get("/volumes").json()}
        assert not (server.data_dir / vid).exists()
    ok = open_series(client, "flaky", s)  # the PACS is well again
    assert ok.status_code == 201 and ok.json()["id"] == vid
    assert client.get(f"/volumes/{vid}/render", params=SMALL).status_code == 200


def test_unreachable_pacs_and_undecodable_instance(client, server, series):
    assert_problem(open_series(client, "down", series["stack"]), 502, "cannot reach")
    r = open_series(client, "pacs", series["broken"])
    assert_problem(r, 502, "instance", "decode")
    vid = client.get(f"/dicomweb/pacs/studies/{series['broken']['study']}/series").json()[0]["volume_id"]
    assert not (server.data_dir / vid).exists()
    deadline = time.monotonic() + 20  # nothing left half-written (other series may still be being stored)
    while list((server.data_dir / ".incoming").iterdir()):
        assert time.monotonic() < deadline, "a workspace was left in .incoming"
        time.sleep(0.1)


def test_orthanc_stopped_mid_fetch_then_retry(series, tmp_path, pacs_env):
    _need_orthanc()
    s = series["stack"]
    o = Orthanc(tmp_path / "orthanc").start()
    p = FaultProxy(o.url).start()
    srv = Server(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                 dicomweb_sources=json.dumps({"gone": {"url": p.url + "/dicom-web"}}), dicomweb_parallel=2,
                 dicomweb_timeout_s=3)
    try:
        o.upload(s["files"])
        port = o.port
        srv.start()
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            p.faults = {"delay": 0.3}
            rec = open_series(c, "gone", s, wait=0).json()
            deadline = time.monotonic() + 30
            while c.get(f"/volumes/{rec['id']}").json()["progress"]["instances_done"] < 3:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            o.kill()  # the PACS dies in the middle of the series
            failed = wait_state(c, rec["id"])
            assert failed["state"] == "failed" and failed["status"] == 502, failed
            assert 3 <= failed["progress"]["instances_done"] < 12
            assert_problem(c.get(f"/volumes/{rec['id']}/render", params=SMALL), 502, "failed")
            assert rec["id"] not in {v["id"] for v in c.get("/volumes").json()}
            assert not (srv.data_dir / rec["id"]).exists()

            p.faults = {}
            o.start(port=port)  # back, same storage
            again = open_series(c, "gone", s)
            assert again.status_code == 201, again.text
            assert again.json()["id"] == rec["id"] and again.json()["shape"] == [48, 48, 12]
            assert c.get(f"/volumes/{rec['id']}/render", params=SMALL).status_code == 200
    finally:
        srv.stop()
        p.stop()
        o.stop()


def test_replicas_sharing_a_data_directory_share_the_fetch(series, orthanc, proxy, tmp_path):
    """Behind the router a series' open and its frames may reach different replicas: both see one fetch."""
    sources = json.dumps({"flaky": {"url": proxy.url + "/dicom-web"}})
    data = tmp_path / "shared-data"
    a = Server(data, tmp_path / "a.log", fake_renderer=True, idle_refine="false", dicomweb_sources=sources)
    b = Server(data, tmp_path / "b.log", fake_renderer=True, idle_refine="false", dicomweb_sources=sources)
    try:
        a.start()
        b.start()
        with httpx.Client(base_url=a.url, timeout=60) as ca, httpx.Client(base_url=b.url, timeout=60) as cb:
            fresh = small_stack(tmp_path / "fresh", seed="replicas")
            orthanc.upload(fresh["files"])
            proxy.faults = {"delay": 0.3}
            try:
                r = open_series(ca, "flaky", fresh, wait=0)
                assert r.status_code == 202, r.text
                vid = r.json()["id"]
                time.sleep(0.5)
                on_b = cb.get(f"/volumes/{vid}").json()  # B knows that A is fetching it
                assert on_b["state"] == "fetching" and on_b["progress"]["instances_total"] == 12
                assert_problem(cb.get(f"/volumes/{vid}/render", params=SMALL), 503, "still being fetched")
                joined = open_series(cb, "flaky", fresh, wait=30)  # B joins A's fetch
            finally:
                proxy.faults = {}
            assert joined.status_code == 200, joined.text
            assert joined.json()["id"] == vid and joined.json()["state"] == "ready"
            assert cb.get(f"/volumes/{vid}/render", params=SMALL).status_code == 200
            assert metadata_gets(orthanc, fresh) == 1 and len(instance_gets(orthanc, fresh)) == 12
    finally:
        b.stop()
        a.stop()


# --------------------------------------------------------------------------- access
def test_basic_auth_sources(client, series):
    s = series["stack"]
    r = open_series(client, "secure", s)
    assert r.status_code == 201, r.text
    assert r.json()["shape"] == [48, 48, 12]
    assert_problem(open_series(client, "wrongpw", s), 502, "refused voxlight's credentials")
    assert_problem(open_series(client, "noauth", s), 502, "refused voxlight's credentials")


def test_passthrough_right_and_wrong_credentials(client, series, auth_orthanc):
    s = series["head"]
    s = {**s, "files": s["files"][:4]}
    right, wrong = basic(USER, PASSWORD), basic(USER, "guess")
    path = series_path("pt", s)
    assert_problem(client.post(path), 401, "X-PACS-Authorization")
    assert_problem(client.post(path, headers={"Authorization": wrong}), 401, "did not accept your credentials")
    r = client.post(path, params={"wait": 60}, headers={"X-PACS-Authorization": right})
    assert r.status_code == 201, r.text
    vid = r.json()["id"]
    assert r.json()["shape"] == [256, 256, 4]

    checks_before = _qido_checks(auth_orthanc, s)
    for _ in range(3):  # the PACS's answer is cached: one check for all of these
        assert client.get(f"/volumes/{vid}", headers={"Authorization": right}).status_code == 200
        assert client.get(f"/volumes/{vid}/render", params=SMALL, headers={"Authorization": right}).status_code == 200
    assert _qido_checks(auth_orthanc, s) - checks_before <= 1
    assert_problem(client.get(f"/volumes/{vid}"), 401, "credentials")
    assert_problem(client.get(f"/volumes/{vid}", headers={"Authorization": wrong}), 401, "did not accept")
    assert_problem(client.get(f"/volumes/{vid}/render", params=SMALL, headers={"Authorization": wrong}), 401)
    assert_problem(client.delete(f"/volumes/{vid}", headers={"Authorization": wrong}), 401)
    assert vid not in {v["id"] for v in client.get("/volumes").json()}  # not listed for everyone
    # <img>/WebSocket URLs carry the credential as ?pacs_auth=
    ok = client.get(f"/volumes/{vid}/render", params={**SMALL, "pacs_auth": right})
    assert ok.status_code == 200
    assert client.post(path, headers={"X-PACS-Authorization": right}).status_code == 200

    import websockets.sync.client as wsc

    ws_url = client.base_url.copy_with(scheme="ws", path=f"/volumes/{vid}/ws")
    with wsc.connect(str(ws_url.copy_merge_params({"pacs_auth": right}))) as ws:
        ws.send(json.dumps({**SMALL, "mode": "diffuse"}))
        assert json.loads(ws.recv(timeout=60))["type"] == "frame"
        assert isinstance(ws.recv(timeout=60), bytes)
    with pytest.raises(Exception):  # refused at the handshake (closed with 1008 before accept)
        with wsc.connect(str(ws_url.copy_merge_params({"pacs_auth": wrong}))) as ws:
            ws.recv(timeout=10)


def _qido_checks(orthanc, s) -> int:
    return sum(1 for m, p in orthanc.requests() if m == "GET" and p.endswith(f"/studies/{s['study']}/series"))


def test_passthrough_with_voxlights_own_api_key(series, auth_orthanc, tmp_path):
    s = series["stack"]
    srv = Server(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false", api_key="vox-key",
                 dicomweb_sources=json.dumps({"pt": {"url": auth_orthanc.dicomweb, "auth": "passthrough"}})).start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            key, right = {"Authorization": "Bearer vox-key"}, {"X-PACS-Authorization": basic(USER, PASSWORD)}
            path = series_path("pt", s)
            assert_problem(c.post(path, headers=right), 401, "API key")
            assert_problem(c.post(path, headers=key), 401, "X-PACS-Authorization")
            assert_problem(c.post(path, headers={**key, "X-PACS-Authorization": basic(USER, "x")}), 401)
            r = c.post(path, params={"wait": 60}, headers={**key, **right})
            assert r.status_code == 201, r.text
            vid = r.json()["id"]
            assert c.get(f"/volumes/{vid}/render", params=SMALL, headers={**key, **right}).status_code == 200
            assert c.get(f"/volumes/{vid}/render", params=SMALL, headers=right).status_code == 401
            assert c.get(f"/volumes/{vid}/render", params=SMALL, headers=key).status_code == 401
    finally:
        srv.stop()


def test_no_patient_data_in_logs_metrics_or_errors(client, server, series):
    s = series["head"]
    client.get("/dicomweb/pacs/studies", params={"PatientID": PHI["PatientID"], "PatientName": "Doe*"})
    client.post(f"/dicomweb/pacs/studies/{s['study']}/series/1.2.999.7")  # an error about that study
    open_series(client, "pacs", s)
    errors = [client.post(f"/dicomweb/down/studies/{s['study']}/series/{s['series']}").text,
              client.post(f"/dicomweb/pacs/studies/{s['study']}/series/1.2.999.7").text]
    metrics = client.get("/metrics").text
    assert "voxlight_dicomweb_fetches_total" in metrics
    time.sleep(0.3)
    log = server.log_tail(10_000_000)
    assert "dicomweb fetch of volume" in log  # the fetches are logged, by volume id
    secrets = [*PHI.values(), "Doe", s["study"], s["series"], PASSWORD]
    for text, where in ((log, "service log"), (metrics, "metrics"), *((e, "error") for e in errors)):
        for secret in secrets:
            assert secret not in text, f"{secret!r} leaked into the {where}"


# --------------------------------------------------------------------------- units
def test_source_configuration_is_checked(monkeypatch, tmp_path):
    from voxlight.service.dicomweb.sources import SourceConfigError, load_sources, volume_id

    monkeypatch.setenv("VOXTEST_TOKEN", "t0k")
    srcs = load_sources(json.dumps({"a": {"url": "http://h:1/dw/", "auth": "bearer", "token_env": "VOXTEST_TOKEN"},
                                    "b": "https://pacs.example/dicom-web"}), None)
    assert srcs["a"].url == "http://h:1/dw" and srcs["a"].headers(None) == {"Authorization": "Bearer t0k"}
    assert srcs["b"].auth == "none" and srcs["b"].headers("Bearer caller") == {}
    f = tmp_path / "sources.json"
    f.write_text(json.dumps({"c": {"url": "http://h:2", "auth": "passthrough"}}))
    both = load_sources(json.dumps({"a": "http://h:1"}), f)
    assert set(both) == {"a", "c"} and both["c"].headers("Bearer caller") == {"Authorization": "Bearer caller"}
    bad = [({"a": {"url": "ftp://h"}}, "http(s) URL"), ({"a": {"url": "http://u:p@h"}}, "credentials"),
           ({"a": {"url": "http://h", "auth": "magic"}}, "auth must be"),
           ({"a": {"url": "http://h", "auth": "basic", "user_env": "VOXTEST_NONE", "password_env": "X"}}, "not set"),
           ({"a b": "http://h"}, "name"), ({"a": {"url": "http://h", "proxy": "x"}}, "unknown keys"), ([1], "object")]
    for cfg, words in bad:
        with pytest.raises(SourceConfigError, match=words.replace("(", r"\(").replace(")", r"\)")):
            load_sources(json.dumps(cfg), None)
    with pytest.raises(SourceConfigError, match="twice"):
        load_sources(json.dumps({"c": "http://h"}), f)
    assert volume_id("a", "1.2", "3.4") == volume_id("a", "1.2", "3.4") != volume_id("b", "1.2", "3.4")


def test_multipart_framing():
    from voxlight.service.dicomweb import DicomwebError
    from voxlight.service.dicomweb.client import single_part

    ct = 'multipart/related; type="application/dicom"; boundary=XyZ'
    body = b"--XyZ\r\nContent-Type: application/dicom\r\n\r\nDICMDATA\r\n--XyZ--\r\n"
    assert single_part(body, ct, "s") == b"DICMDATA"
    assert single_part(b"DICMDATA", "application/dicom", "s") == b"DICMDATA"
    for cut in (body[:-9], body[:30], b""):
        with pytest.raises(DicomwebError, match="truncated"):
            single_part(cut, ct, "s")
    with pytest.raises(DicomwebError, match="not multipart"):
        single_part(body, "text/html", "s")


# --------------------------------------------------------------------------- the viewer
README = Path(__file__).resolve().parents[1] / "README.md"


def readme_launch_url() -> str:
    """The launch URL example of the README's "From a PACS" section (the one OHIF's button opens)."""
    import re

    text = README.read_text()
    section = text[text.index("## From a PACS"):]
    return re.search(r"https?://\S+?/\?source=[^\s`)]+", section).group(0)


@pytest.mark.browser
def test_launch_url_and_pacs_panel_in_chromium(server, series, client):
    from urllib.parse import parse_qs, urlsplit

    from test_browser import chromium_page

    example = urlsplit(readme_launch_url())
    q = {k: v[0] for k, v in parse_qs(example.query).items()}
    assert set(q) >= {"source", "study", "series"}, example
    s = series["head"]
    q.update(source="pacs", study=s["study"], series=s["series"])
    url = f"{server.url}/?" + "&".join(f"{k}={v}" for k, v in q.items())
    vid = client.get(f"/dicomweb/pacs/studies/{s['study']}/series").json()[0]["volume_id"]
    with chromium_page(viewport={"width": 1000, "height": 700}) as (page, errors):
        page.goto(url)
        page.wait_for_selector("body[data-pacs-state=ready]", timeout=60_000)
        page.wait_for_selector("#frame[data-converged=true]", timeout=120_000)
        assert page.locator("#volume").input_value() == vid
        if "mode" in q:
            assert page.locator("#mode").input_value() == q["mode"]
        if "preset" in q:
            assert page.locator("#preset").input_value() == q["preset"]
        artifacts = Path(__file__).resolve().parent / "artifacts"
        artifacts.mkdir(exist_ok=True)
        page.screenshot(path=str(artifacts / "viewer_pacs.png"))

        # the PACS panel: search by study date, list the study's series, render one
        assert page.locator("#pacs").is_visible()
        page.fill("#pacs-patient-id", "")
        page.fill("#pacs-date", "20221208")
        page.click("#pacs-go")
        page.wait_for_selector("#pacs-studies li", timeout=30_000)
        assert page.locator("#pacs-studies li").count() == 1
        page.click("#pacs-studies li button")
        page.wait_for_selector("#pacs-series li button:not([disabled])", timeout=30_000)
        frames = int(page.locator("#frame").get_attribute("data-frames"))
        page.click("#pacs-series li button")
        j2k = client.get(f"/dicomweb/pacs/studies/{series['j2k']['study']}/series").json()[0]["volume_id"]
        page.wait_for_function(f"document.getElementById('volume').value === '{j2k}' && "
                               f"+document.getElementById('frame').dataset.frames > {frames}", timeout=60_000)
        page.wait_for_selector("#frame[data-converged=true]", timeout=120_000)
        page.screenshot(path=str(artifacts / "viewer_pacs_panel.png"))
    assert not errors, errors


def test_fetched_volume_is_served_before_it_is_written(tmp_path):
    from voxlight.demo import demo_volume
    from voxlight.service.store import VolumeStore

    store = VolumeStore(tmp_path, max_voxels=1 << 24, max_extracted_bytes=1 << 24)
    store.load_all()
    vol = demo_volume(24)
    rec = store.add_fetched("dw-a", vol, name="n", dicomweb={"source": "s", "study": "1", "series": "2"})
    assert store.lookup("dw-a") is rec and not (tmp_path / "dw-a").exists()  # served from memory
    store.persist_fetched(rec)
    assert (tmp_path / "dw-a" / "volume.npy").is_file()
    again = VolumeStore(tmp_path, max_voxels=1 << 24, max_extracted_bytes=1 << 24)
    assert again.load_all() == 1 and again.get("dw-a").meta["dicomweb"]["series"] == "2"
    np.testing.assert_array_equal(again.lookup("dw-a").volume.data, vol.data)

    rec = store.add_fetched("dw-b", vol, name="n", dicomweb={"source": "s", "study": "1", "series": "3"})
    assert store.delete("dw-b")  # deleted while it is being written: it must not come back
    store.persist_fetched(rec)
    assert store.lookup("dw-b") is None and not (tmp_path / "dw-b").exists()
