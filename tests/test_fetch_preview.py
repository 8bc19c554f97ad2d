"""A DICOMweb fetch serves frames before its last instance arrives (issue 20, item 3): the frames of a
series still being fetched are cast from the instances in so far (service/dicomweb/fetch.py Preview;
the others air, normalised by the range of those in), where they were answered 503 until the end;
the complete volume, with its own range, replaces the preview when the fetch ends."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dicom_series import small_stack
from fake_renderer import FakeRenderer
from hostile_pacs import HostilePacs
from voxlight.shared_array import shared_ref

SMALL = {"width": 32, "height": 32, "mode": "diffuse", "format": "png"}
HELD = 2  # the last instances, held by the PACS until let go


class Recording(FakeRenderer):
    """The fake renderer, keeping each volume it was given (the render process's view of it)."""

    added: list = []

    def add_volume(self, key, volume) -> None:
        type(self).added.append(volume)
        super().add_volume(key, volume)


@pytest.fixture()
def service(tmp_path):
    from voxlight.service.app import create_app
    from voxlight.service.settings import Settings

    def start(stack: dict):
        pacs = HostilePacs(stack)
        pacs.hold_last(HELD)
        settings = Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False,
                            dicomweb_sources=json.dumps({"pacs": {"url": pacs.url}}))
        Recording.added = []
        app = create_app(settings, make_renderer=Recording)
        started.append(pacs)
        return pacs, TestClient(app, raise_server_exceptions=False)

    started: list = []
    yield start
    for pacs in started:
        pacs.let_go.set()
        pacs.stop()


def _frame_until(client, vid: str, done, timeout: float = 30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        r = client.get(f"/volumes/{vid}/render", params=SMALL)
        if done(r):
            return r
        time.sleep(0.1)
    raise AssertionError(f"no such frame within {timeout} s (last: {r.status_code} {r.headers})")


def test_frames_come_from_the_instances_in_before_the_last_arrives(tmp_path, service):
    n = 8
    stack = small_stack(tmp_path / "stack", seed="fetch-preview", n=n)  # slice k: a square of 100 + 20 k HU
    pacs, client = service(stack)
    with client:
        r = client.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 0})
        assert r.status_code == 202, r.text
        vid = r.json()["id"]
        note = f"{n - HELD} of {n} instances in"
        first = _frame_until(client, vid, lambda r: r.status_code == 200 and note in r.headers.get(
            "x-voxlight-degraded", ""))
        assert "a preview while the series is fetched" in first.headers["x-voxlight-degraded"]
        state = client.get(f"/volumes/{vid}").json()
        assert state["state"] == "fetching" and state["progress"]["instances_done"] == n - HELD
        preview = Recording.added[-1]
        assert shared_ref(preview.data) is not None  # in shared memory: not through the render process's pipe
        assert preview.shape == (48, 48, n) and preview.value_range == (-1000.0, 100.0 + 20 * (n - HELD - 1))
        assert np.all(preview.data[n - HELD:] == -1024)  # not in yet: air
        for k in range(n - HELD):
            assert int(preview.data[k, 20, 20]) == 100 + 20 * k and int(preview.data[k, 2, 2]) == -1000
        sliced = client.get(f"/volumes/{vid}/slice", params={"plane": "axial"})  # frames only
        assert sliced.status_code == 503 and "slices come after the fetch" in sliced.json()["detail"]

        pacs.let_go.set()
        last = _frame_until(client, vid, lambda r: r.status_code == 200 and "x-voxlight-degraded" not in r.headers)
        assert last.headers["x-converged"] in ("true", "false")
        assert client.get(f"/volumes/{vid}").json()["state"] == "ready"
        final = Recording.added[-1]
        assert final is not preview and final.value_range == (-1000.0, 100.0 + 20 * (n - 1))  # the range corrected
        assert [int(final.data[k, 20, 20]) for k in range(n)] == [100 + 20 * k for k in range(n)]


def test_a_large_series_is_previewed_at_every_nth_voxel(tmp_path, service, monkeypatch):
    from voxlight.service.dicomweb import fetch

    monkeypatch.setattr(fetch, "PREVIEW_VOXELS", 48 * 48 * 8 // 8)  # a lowered limit: the 48x48x8 stack is large
    n = 8
    pacs, client = service(small_stack(tmp_path / "stack", seed="fetch-preview-large", n=n))
    with client:
        vid = client.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 0}).json()["id"]
        _frame_until(client, vid, lambda r: r.status_code == 200 and "x-voxlight-degraded" in r.headers)
        preview = Recording.added[-1]
        pacs.let_go.set()
        _frame_until(client, vid, lambda r: r.status_code == 200 and "x-voxlight-degraded" not in r.headers)
        final = Recording.added[-1]
    assert preview.data.size <= 48 * 48 * 8 // 8 and final.shape == (48, 48, n)
    assert np.allclose(preview.extent_mm, final.extent_mm)  # the same box, coarser cells
    sz, sy, sx = (n // preview.shape[2], 48 // preview.shape[1], 48 // preview.shape[0])
    arrived = [i for i in range(preview.shape[2]) if preview.data[i, 0, 0] != -1024]  # the slices in then
    assert arrived and all(np.array_equal(preview.data[i], final.data[i * sz, ::sy, ::sx]) for i in arrived)


def test_a_series_that_is_resampled_is_not_previewed(tmp_path, service):
    stack = small_stack(tmp_path / "tilted", seed="fetch-preview-tilt", n=6, tilt_deg=15.0)  # resampled: a copy
    pacs, client = service(stack)
    with client:
        r = client.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 0})
        vid = r.json()["id"]
        end = time.monotonic() + 30
        while client.get(f"/volumes/{vid}").json()["progress"]["instances_done"] < 6 - HELD:
            assert time.monotonic() < end
            time.sleep(0.1)
        time.sleep(1.2)  # a preview would have been published by now
        frame = client.get(f"/volumes/{vid}/render", params=SMALL)
        assert frame.status_code == 503 and "still being fetched" in frame.json()["detail"]
        pacs.let_go.set()
        assert _frame_until(client, vid, lambda r: r.status_code == 200).headers.get("x-voxlight-degraded") is None


def test_the_viewer_socket_shows_the_preview_then_refines_to_the_whole_series(tmp_path, service):
    """The viewer's WebSocket of a series being fetched answers its still with frames of the preview,
    marked as such in their status, before the held last instances arrive; once they are in, the same
    request's next frame is of the complete volume, with no new message from the viewer (fails before:
    the socket was closed 1008 "not ready (fetching)")."""
    n = 8
    pacs, client = service(small_stack(tmp_path / "stack", seed="fetch-preview-ws", n=n))
    with client:
        vid = client.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 0}).json()["id"]
        with client.websocket_connect(f"/volumes/{vid}/ws") as ws:
            ws.send_json({**SMALL, "seq": 1})

            def next_frame():
                while True:
                    status = ws.receive_json()
                    assert status["type"] in ("frame", "waiting", "busy"), status
                    if status["type"] == "frame":
                        assert status["seq"] == 1 and ws.receive_bytes()[:4] == b"\x89PNG"
                        return status

            status = next_frame()
            while status["preview"]["instances_in"] < n - HELD:  # earlier previews, of fewer instances
                status = next_frame()
            assert status["preview"] == {"instances_in": n - HELD, "instances_total": n}
            assert any("a preview while the series is fetched" in d for d in status["degraded"])
            assert client.get(f"/volumes/{vid}").json()["state"] == "fetching"  # the last two still held

            pacs.let_go.set()
            status = next_frame()
            assert "preview" not in status and not any("preview" in d for d in status.get("degraded", ()))
            assert client.get(f"/volumes/{vid}").json()["state"] == "ready"
            assert Recording.added[-1].shape == (48, 48, n) and Recording.added[-1].value_range[1] == 100 + 20 * (n - 1)


def test_the_stream_of_a_series_being_fetched_goes_on_from_its_preview_to_the_whole_series(tmp_path):
    """GET .../stream of a series being fetched (a real server: its parts arrive as they are cast):
    its first parts are previews, one of them of 6 of 8 instances while the PACS holds the last two;
    after the let-go the stream goes on with the complete volume's frames and ends once converged
    (fails before: 503 until the last instance)."""
    import httpx

    from service_process import ServiceProcess

    n = 8
    stack = small_stack(tmp_path / "stack", seed="fetch-preview-stream", n=n)
    pacs = HostilePacs(stack)
    pacs.hold_s = 300.0  # released by the test
    pacs.hold_last(HELD)
    sources = json.dumps({"pacs": {"url": pacs.url}})
    try:
        with ServiceProcess(tmp_path / "data", fake_renderer=True, dicomweb_sources=sources, demo="false") as server, \
                httpx.Client(base_url=server.url, timeout=60) as http:
            vid = http.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 0}).json()["id"]
            end = time.monotonic() + 60
            while (r := http.get(f"/volumes/{vid}/render", params=SMALL)).status_code == 503:  # no preview yet
                assert time.monotonic() < end, r.text
                time.sleep(0.1)
            note = f"{n - HELD} of {n} instances in".encode()
            with http.stream("GET", f"/volumes/{vid}/stream", params=SMALL) as stream:
                assert stream.status_code == 200
                seen, chunks = b"", stream.iter_bytes()
                while note not in seen:
                    seen += next(chunks)
                assert b"x-voxlight-degraded: a preview while the series is fetched" in seen.lower()
                assert http.get(f"/volumes/{vid}").json()["state"] == "fetching"
                pacs.let_go.set()
                rest = b"".join(chunks)  # to the stream's end
        parts = rest.split(b"--voxlightframe")
        last = [p for p in parts if b"Content-Type: image/png" in p][-1].lower()
        assert rest.endswith(b"--voxlightframe--\r\n") and b"preview" not in last and b"x-converged: true" in last
    finally:
        pacs.let_go.set()
        pacs.stop()


def test_the_viewer_socket_waits_for_the_first_instances_then_renders(tmp_path, service):
    """With every instance held there is no preview yet: the socket answers `waiting` (not a close)
    and sends the frame by itself once the instances are in."""
    n = 4
    pacs, client = service(small_stack(tmp_path / "stack", seed="fetch-preview-wait", n=n))
    pacs.hold_last(n)
    with client:
        vid = client.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 0}).json()["id"]
        with client.websocket_connect(f"/volumes/{vid}/ws") as ws:
            ws.send_json({**SMALL, "seq": 7})
            waiting = ws.receive_json()
            assert waiting["type"] == "waiting" and waiting["seq"] == 7, waiting
            assert client.get(f"/volumes/{vid}").json()["progress"]["instances_done"] == 0
            pacs.let_go.set()
            status = ws.receive_json()
            assert status["type"] == "frame" and status["seq"] == 7 and ws.receive_bytes()[:4] == b"\x89PNG"
