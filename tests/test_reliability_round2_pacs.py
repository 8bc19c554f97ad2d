"""A hostile PACS cannot take voxlight down (issue 22, rows 7-10): a fake DICOMweb server on
loopback, made here, that trickles, floods, holds and lies, against the real server (with the
tests' numpy renderer: rendering is not the point).

You should see: series metadata dribbled a byte at a time failing at the fetch deadline
(VOXLIGHT_DICOMWEB_FETCH_TIMEOUT_S), not when the PACS stops; a trickled search failing at
VOXLIGHT_DICOMWEB_TIMEOUT_S; 42 searches held by a slow PACS leaving the volume record, a render
and an upload answering at once, at most VOXLIGHT_DICOMWEB_SOURCE_CONCURRENCY of them reaching
the PACS, `/readyz` saying `degraded`, and each PACS request ended when its client hung up; a
300 MB metadata answer (and a 300 MB search answer) refused after the byte limit with the
service's memory back where it was; a SOP Instance UID `../../../../admin/secret` refused
before anything is requested, and never a request outside the source's path.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest

from dicom_series import small_stack
from hostile_pacs import ROOT, HostilePacs
from test_service import Server, assert_problem

pytestmark = pytest.mark.http

SMALL = {"width": 32, "height": 32}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return small_stack(tmp_path_factory.mktemp("stack"), seed="hostile", n=4)


@pytest.fixture()
def pacs(stack):
    p = HostilePacs(stack)
    yield p
    p.stop()


def serve(tmp_path: Path, pacs: HostilePacs, **settings) -> Server:
    return Server(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                  dicomweb_sources=json.dumps({"hostile": {"url": pacs.url}}), **settings).start()


def open_path(pacs: HostilePacs) -> str:
    return f"/dicomweb/hostile/studies/{pacs.study}/series/{pacs.series}"


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


# --------------------------------------------------------------------------- row 7: deadlines
def test_a_trickled_answer_fails_at_the_deadline(pacs, tmp_path):
    """A byte every 0.25 s never trips a 1 s read timeout; the deadlines hold anyway."""
    srv = serve(tmp_path, pacs, dicomweb_timeout_s=1, dicomweb_fetch_timeout_s=4)
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            ok = c.post(open_path(pacs), params={"wait": 30})  # a well PACS first
            assert ok.status_code == 201, ok.text
            while not (srv.data_dir / ok.json()["id"] / "meta.json").exists():  # stored just after the 201
                time.sleep(0.05)
            assert c.delete(f"/volumes/{ok.json()['id']}").status_code == 204
            pacs.mode["metadata"] = "trickle"
            t0 = time.monotonic()
            r = c.post(open_path(pacs), params={"wait": 30})
            took = time.monotonic() - t0
            assert_problem(r, 504, "not fetched within 4 s")
            assert 3.5 < took < 6.0, f"the fetch ended after {took:.1f} s, its deadline is 4 s"

            pacs.mode["metadata"], pacs.mode["instance"] = "ok", "trickle"  # an instance, a byte at a time
            t0 = time.monotonic()
            r = c.post(open_path(pacs), params={"wait": 30})
            took = time.monotonic() - t0
            assert_problem(r, 504, "not fetched within 4 s")
            assert 3.5 < took < 6.0, f"the fetch ended after {took:.1f} s, its deadline is 4 s"

            pacs.mode["qido"] = "trickle"
            t0 = time.monotonic()
            r = c.get("/dicomweb/hostile/studies")
            took = time.monotonic() - t0
            assert_problem(r, 504, "did not answer within 1 s")
            assert took < 2.5, f"the search ended after {took:.1f} s, its bound is 1 s"
            assert c.get("/healthz").status_code == 200
    finally:
        srv.stop()


def test_an_instance_requested_after_the_fetch_began_still_fails_at_the_deadline_with_504(pacs, tmp_path):
    """The fetch's watch of its deadline set a flag named like the function that makes the 504, so
    an instance requested after the watch's first look (0.5 s) had a bool for it and its deadline
    answered 500 "internal error (TypeError)" (found by the cluster soak: 3 of 17 trickled
    instances). One instance at a time, each about 1.5 s, deadline 2 s: the second one's is a 504."""
    srv = serve(tmp_path, pacs, dicomweb_timeout_s=10, dicomweb_fetch_timeout_s=2, dicomweb_parallel=1)
    pacs.mode["instance"], pacs.trickle_s = "trickle", 0.0002  # ~5 KB a byte at a time
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            assert_problem(c.post(open_path(pacs), params={"wait": 30}), 504, "not fetched within 2 s")
    finally:
        pacs.trickle_s = 0
        srv.stop()


# --------------------------------------------------------------------------- row 8: isolation
def test_a_slow_pacs_leaves_the_service_alone(pacs, tmp_path, shared_nifti):
    """42 searches to a PACS that holds them: other routes answer at once, at most the source's
    concurrency limit reach the PACS, /readyz is degraded, and clients that hang up end theirs."""
    srv = serve(tmp_path, pacs, dicomweb_timeout_s=20, dicomweb_source_concurrency=4)
    pacs.mode["qido"] = "hold"
    results: list = []

    def search(_):
        try:  # the client gives up after 4 s and hangs up
            with httpx.Client(base_url=srv.url, timeout=4) as c:
                results.append(c.get("/dicomweb/hostile/studies").status_code)
        except httpx.TimeoutException:
            results.append("hung up")

    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c, ThreadPoolExecutor(42) as pool:
            futures = [pool.submit(search, i) for i in range(42)]
            deadline = time.monotonic() + 5
            while pacs.held < 4:
                assert time.monotonic() < deadline, f"only {pacs.held} searches reached the PACS"
                time.sleep(0.02)
            time.sleep(0.3)  # every search has arrived: 4 at the PACS, 38 waiting for a slot
            most_held = pacs.most_held  # (once clients hang up, a slot passes on before the PACS sees the close)

            assert_the_service_answers(c, shared_nifti)
            ready = c.get("/readyz")
            assert ready.status_code == 200 and ready.json()["ready"], ready.text
            assert "hostile" in ready.json().get("degraded", ""), ready.text
            assert ready.json()["dicomweb"]["hostile"]["in_flight"] == 4, ready.text
            assert most_held == 4, f"{most_held} searches reached the PACS at once; the limit is 4"

            for f in futures:
                f.result()
            hung_up_at = time.monotonic()
            assert results == ["hung up"] * 42, results
            while pacs.held:  # the PACS requests end with their clients, long before the 20 s timeout
                assert time.monotonic() - hung_up_at < 2.0, f"{pacs.held} PACS requests outlived their clients"
                time.sleep(0.02)
            searches = [p for p in pacs.paths if p == ROOT + "/studies"]
            assert pacs.hung_up == len(searches), "every search the PACS held ended by voxlight hanging up"
            assert c.get("/readyz").json()["dicomweb"]["hostile"]["in_flight"] == 0
            assert c.get("/volumes/demo").status_code == 200
    finally:
        pacs.hold_s = 0
        srv.stop()


def test_fetches_from_one_source_are_bounded(pacs, tmp_path):
    """With VOXLIGHT_DICOMWEB_FETCHES_PER_SOURCE 1, a second series waits (queued) for the first."""
    srv = serve(tmp_path, pacs, dicomweb_timeout_s=2, dicomweb_fetch_timeout_s=30, dicomweb_fetches_per_source=1)
    pacs.mode["metadata"] = "trickle"
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            first = c.post(open_path(pacs), params={"wait": 0})
            second = c.post(open_path(pacs).rsplit("/", 1)[0] + "/1.2.826.0.1.3680043.8.498.22", params={"wait": 0})
            assert first.status_code == second.status_code == 202, (first.text, second.text)
            time.sleep(1.0)
            waiting = c.get(f"/volumes/{second.json()['id']}").json()
            assert waiting["state"] == "fetching" and waiting["progress"]["phase"] == "queued", waiting
            pacs.trickle_s = 0  # the first one's metadata arrives; then the second may start
            for r in (first, second):
                deadline = time.monotonic() + 30
                while (rec := c.get(f"/volumes/{r.json()['id']}").json())["state"] == "fetching":
                    assert time.monotonic() < deadline, rec
                    time.sleep(0.1)
                assert rec["state"] == "ready", rec
            assert pacs.most_metadata == 1, f"{pacs.most_metadata} fetches ran at once; the limit is 1"
    finally:
        srv.stop()


def assert_the_service_answers(c: httpx.Client, nifti: bytes) -> None:
    """The volume record, a render and an upload, each within 5 s (a thread held by a PACS request
    would hold them for its 20 s timeout)."""
    timings = {}
    for what, call in (("record", lambda: c.get("/volumes/demo")),
                       ("render", lambda: c.get("/volumes/demo/render", params=SMALL)),
                       ("upload", lambda: c.post("/volumes", files={"file": ("v.nii.gz", nifti)}))):
        t0 = time.monotonic()
        r = call()
        timings[what] = time.monotonic() - t0
        assert r.status_code in (200, 201), (what, r.status_code, r.text)
    assert max(timings.values()) < 5.0, timings


def test_access_checks_of_a_slow_pacs_hold_no_thread(pacs, tmp_path, shared_nifti):
    """42 callers of a passthrough volume, each with its own credentials (so each needs the PACS's
    word), while the PACS holds the checks: the rest of the service answers at once."""
    srv = Server(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                 dicomweb_sources=json.dumps({"hostile": {"url": pacs.url, "auth": "passthrough"}}),
                 dicomweb_timeout_s=20, dicomweb_source_concurrency=4).start()
    pt = {"X-PACS-Authorization": "Basic opener"}
    try:
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            opened = c.post(open_path(pacs), params={"wait": 30}, headers=pt)
            assert opened.status_code == 201, opened.text
            pacs.mode["qido"] = "hold"

            def look(i):
                try:
                    with httpx.Client(base_url=srv.url, timeout=4) as c2:
                        return c2.get(f"/volumes/{opened.json()['id']}",
                                      headers={"X-PACS-Authorization": f"Basic caller-{i}"}).status_code
                except httpx.TimeoutException:
                    return "hung up"

            with ThreadPoolExecutor(42) as pool:
                futures = [pool.submit(look, i) for i in range(42)]
                deadline = time.monotonic() + 5
                while pacs.held < 4:
                    assert time.monotonic() < deadline, f"only {pacs.held} checks reached the PACS"
                    time.sleep(0.02)
                time.sleep(0.3)
                assert_the_service_answers(c, shared_nifti)
                assert [f.result() for f in futures] == ["hung up"] * 42
    finally:
        pacs.hold_s = 0
        srv.stop()


@pytest.fixture(scope="module")
def shared_nifti(tmp_path_factory) -> bytes:
    import nibabel as nib
    import numpy as np

    a = np.full((16, 16, 16), -1000, np.int16)
    a[4:12, 4:12, 4:12] = 400
    path = tmp_path_factory.mktemp("nifti") / "v.nii.gz"
    nib.save(nib.Nifti1Image(a, np.eye(4)), str(path))
    return path.read_bytes()


# --------------------------------------------------------------------------- row 9: byte limits
def test_a_flood_is_refused_at_the_byte_limit_and_memory_returns(pacs, tmp_path):
    srv = serve(tmp_path, pacs, dicomweb_timeout_s=20, dicomweb_max_metadata_bytes=32 << 20,
                dicomweb_max_qido_bytes=4 << 20, max_upload_bytes=32 << 20)
    try:
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            assert c.get("/dicomweb/hostile/studies").status_code == 200  # the paths used warmed up
            before = rss_mb(srv.proc.pid)
            pacs.mode["metadata"] = "flood"
            t0 = time.monotonic()
            r = c.post(open_path(pacs), params={"wait": 60})
            took = time.monotonic() - t0
            assert_problem(r, 413, "series metadata is larger than the limit of 33554432 bytes")
            assert took < 10, f"refused after {took:.1f} s"

            pacs.mode["qido"] = "flood"
            assert_problem(c.get("/dicomweb/hostile/studies"), 502, "more than 4194304 bytes")
            pacs.mode["metadata"], pacs.mode["instance"] = "ok", "flood"  # a 300 MB instance: the upload limit
            assert_problem(c.post(open_path(pacs), params={"wait": 60}), 413, "larger than the limit of 33554432")
            time.sleep(0.5)
            after = rss_mb(srv.proc.pid)
            assert after - before < 40, f"RSS {before:.0f} -> {after:.0f} MB after three refused floods"
            deadline = time.monotonic() + 5
            while len(pacs.sent) < 3:
                assert time.monotonic() < deadline, "a flood was never cut off"
                time.sleep(0.05)
            assert max(pacs.sent) < 64 << 20, f"voxlight read {max(pacs.sent)} bytes of a 300 MB flood"
            assert c.get("/healthz").status_code == 200
    finally:
        srv.stop()


# --------------------------------------------------------------------------- row 10: UIDs
def test_a_uid_that_is_a_path_is_never_requested(pacs, tmp_path):
    srv = serve(tmp_path, pacs)
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            pacs.mode["metadata"] = "bad_uid"
            r = c.post(open_path(pacs), params={"wait": 30})
            assert_problem(r, 502, "not a DICOM UID", "instance 2")
            assert "admin" not in r.text
            assert [p for p in pacs.paths if not p.startswith(ROOT + "/")] == [], pacs.paths
            assert not [p for p in pacs.paths if "/instances/" in p], "instances were requested"
            assert c.get("/healthz").status_code == 200
    finally:
        srv.stop()
