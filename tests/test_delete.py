"""A delete deletes (issue 13, defect 1): after `DELETE` answered 204 the volume's
waiting frames answer 410, its stream and its viewer sockets end, its GPU
memory and illumination states are released, and no job captured before the
delete brings it back.

You should see, in-process (numpy stand-in renderer): waiting frames failing
with VolumeGone, the renderer holding no volume afterwards, a job made before
the delete refused; against the real server and GL renderer: queued frames
410, `/stats` back to the volumes it had before the upload, an open `/stream`
and a WebSocket closed within a second or two.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time

import httpx
import numpy as np
import pytest

from fake_renderer import FakeRenderer
from service_process import ServiceProcess
from test_service_worker import ThreadCheckingRenderer, wait_until_taken
from voxlight.request import RenderRequest
from voxlight.service.worker import RenderJob, RenderWorker, VolumeGone
from voxlight.transfer import preset
from voxlight.volume import Volume

VOL = Volume(np.arange(8 * 9 * 10, dtype=np.float32).reshape(8, 9, 10), (1.0, 1.0, 1.0), "CT")
TF = preset("CT-Bone")


def _job(volume_id: str, gone: threading.Event, **kw) -> RenderJob:
    return RenderJob(volume_id, VOL, RenderRequest(tf=TF, width=16, height=16, **kw), gone=gone)


def test_waiting_frames_of_a_deleted_volume_fail_and_it_is_never_registered_again():
    gate = threading.Event()
    renderers: list[FakeRenderer] = []

    def make():
        renderers.append(ThreadCheckingRenderer(gate))
        return renderers[-1]

    w = RenderWorker(make, queue_size=8, idle_refine=True)
    w.start()
    try:
        gone, other_gone = threading.Event(), threading.Event()
        busy = w.submit(_job("v", gone))
        wait_until_taken(w)
        waiting = [w.submit(_job("v", gone, seed=i)) for i in range(3)]
        kept = w.submit(_job("w", other_gone))
        captured = _job("v", gone, seed=9)  # made before the delete, submitted after it
        gone.set()  # what the store does when it deletes the record
        removal = w.forget_volume("v")
        for f in waiting:
            with pytest.raises(VolumeGone):
                f.result(1)  # at once, not after the frame in progress
        with pytest.raises(VolumeGone):
            w.submit(captured)
        gate.set()
        busy.result(10)  # the frame that had started is answered
        removal.result(10)
        kept.result(10)
        assert set(renderers[0]._volumes) == {"w"}
        assert w.counts["gone"] == 4 and w.counts["failed"] == 0
    finally:
        gate.set()
        w.stop()


def test_a_job_captured_before_the_delete_cannot_resurrect_it():
    """The job reached the queue before the delete marked it, and the render thread
    takes it after the removal ran: it is refused, not registered."""
    gate = threading.Event()
    w = RenderWorker(lambda: ThreadCheckingRenderer(gate), queue_size=8, idle_refine=False)
    w.start()
    try:
        gone = threading.Event()
        w.submit(_job("other", threading.Event()))
        wait_until_taken(w)
        late = w.submit(_job("v", gone))  # queued; the delete happens in another replica
        gone.set()  # ... and this replica learns of it by the flag alone
        gate.set()
        with pytest.raises(VolumeGone):
            late.result(10)
        assert w.stats()["volumes"] == 1  # only "other"
    finally:
        gate.set()
        w.stop()


# --------------------------------------------------------------------------- the real server
SMALL = {"width": 32, "height": 32}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("delete")
    s = ServiceProcess(d / "data", d / "server.log", idle_refine="true", queue_size=16).start()
    yield s
    s.stop()


def _upload(c: httpx.Client) -> str:
    import nibabel as nib

    a = np.full((40, 40, 40), -1000, np.int16)
    a[8:32, 8:32, 8:32] = 400
    r = c.post("/volumes", files={"file": ("v.nii", nib.Nifti1Image(a, np.eye(4)).to_bytes())})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_delete_answers_queued_frames_410_and_frees_the_renderer(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        for size in (2048, 32):  # the frame targets of the sizes below exist before, as after
            assert c.get("/volumes/demo/render", params={"width": size, "height": size}).status_code == 200
        before = c.get("/stats").json()["renderer"]
        vid = _upload(c)

        async def scenario():
            async with httpx.AsyncClient(base_url=server.url, timeout=120) as ac:
                # The blocker holds the render thread while the six queue: 2048^2 takes about 2 s
                # here (1024^2 took 0.5 s, and after faster leaping the queue was often served
                # before the delete came)
                blocker = asyncio.create_task(ac.get(f"/volumes/{vid}/render", params={
                    "width": 2048, "height": 2048, "mode": "diffuse", "samples_per_voxel": 4}))
                await asyncio.sleep(0.5)  # the blocker reaches the render thread
                queued = [asyncio.create_task(ac.get(f"/volumes/{vid}/render",
                                                     params={**SMALL, "mode": "lao", "azimuth": i}))
                          for i in range(6)]
                for _ in range(400):
                    if (await ac.get("/stats")).json()["queue_depth"] >= 6:
                        break
                    await asyncio.sleep(0.01)
                deleted = await ac.delete(f"/volumes/{vid}")
                return await blocker, deleted, await asyncio.gather(*queued)

        blocker, deleted, queued = asyncio.run(scenario())
        assert deleted.status_code == 204
        assert blocker.status_code in (200, 410)
        codes = [r.status_code for r in queued]
        assert codes == [410] * 6, codes
        assert "deleted" in queued[0].json()["detail"]
        time.sleep(1.0)  # idle refinement would run now if the volume were still there
        after = c.get("/stats").json()["renderer"]
        assert after["volumes"] == before["volumes"], (before, after)
        assert after["gpu_bytes"] <= before["gpu_bytes"], (before, after)
        assert c.get(f"/volumes/{vid}/render", params=SMALL).status_code == 404


def test_delete_ends_the_volumes_stream(server):
    with httpx.Client(base_url=server.url, timeout=120) as c:
        vid = _upload(c)
        # one scattering direction a frame: a stream of about 256 frames if nothing stops it
        p = {**SMALL, "mode": "scattering", "scatter_directions": 256, "shadow_size": 32, "steps": 1}
        with c.stream("GET", f"/volumes/{vid}/stream", params=p) as r:
            assert r.status_code == 200
            chunks = r.iter_bytes()
            next(chunks)
            assert c.delete(f"/volumes/{vid}").status_code == 204
            t0 = time.monotonic()
            tail = b"".join(chunks)  # the stream ends
            assert time.monotonic() - t0 < 5
        assert tail.rstrip().endswith(b"--voxlightframe--")
        # frames made before the delete reached the server may still be in the socket; not the ~256 left
        assert tail.count(b"Content-Type: image/png") < 30, "frames kept coming after the delete"


def test_delete_closes_the_volumes_websockets(server):
    import websockets.sync.client as wsc
    from websockets.exceptions import ConnectionClosed

    with httpx.Client(base_url=server.url, timeout=120) as c:
        vid = _upload(c)
        url = server.url.replace("http", "ws") + f"/volumes/{vid}/ws"
        with wsc.connect(url) as idle, wsc.connect(url) as busy:
            idle.send(json.dumps({**SMALL, "mode": "diffuse", "interactive": True}))
            assert json.loads(idle.recv(timeout=60))["type"] == "frame"
            idle.recv(timeout=60)
            busy.send(json.dumps({**SMALL, "mode": "lao", "lao_directions": 256, "lao_radius_mm": 20.0}))
            assert json.loads(busy.recv(timeout=60))["type"] == "frame"
            assert c.delete(f"/volumes/{vid}").status_code == 204
            for ws in (idle, busy):
                t0 = time.monotonic()
                with pytest.raises(ConnectionClosed) as closed:
                    while True:
                        msg = ws.recv(timeout=10)
                        if isinstance(msg, str) and json.loads(msg)["type"] == "error":
                            assert "deleted" in json.loads(msg)["detail"]
                assert closed.value.rcvd.code == 4410
                assert time.monotonic() - t0 < 5
