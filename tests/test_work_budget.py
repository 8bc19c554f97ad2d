"""The work one request may cause, and cancellation (issue 13, defect 5).

You should see: a frame over VOXLIGHT_MAX_RAY_SAMPLES rendered with fewer
samples a voxel and an X-Voxlight-Degraded header saying so (a 422 naming
width and height when even the coarsest sampling is over); `converge=true`
of a large state cut at VOXLIGHT_MAX_REFINE_MS with the header, so a small
request behind it is answered soon; frames of clients that hung up taken out
of the queue; streams bounded per client and in total, and open streams never
making anyone else's request wait for a queue slot.
"""

from __future__ import annotations

import asyncio
import time

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight import budget
from voxlight.request import RenderRequest
from voxlight.transfer import preset
from voxlight.volume import Volume

SMALL = {"width": 32, "height": 32}


def test_fit_lowers_the_sampling_and_then_refuses():
    head = Volume(np.zeros((113, 256, 256), np.int16), (1.0, 1.0, 2.0), "CT")
    req = RenderRequest(tf=preset("CT-Bone"), width=2048, height=2048, samples_per_voxel=8)
    need = budget.ray_samples(head, req)
    assert need == pytest.approx(2048 * 2048 * np.sqrt(256**2 + 256**2 + 226**2) * 8)
    fitted, note = budget.fit(head, req, need / 4)
    assert fitted.samples_per_voxel == pytest.approx(2.0) and "samples_per_voxel 8 -> 2" in note
    assert budget.ray_samples(head, fitted) <= need / 4
    same, none = budget.fit(head, req, need)
    assert same is req and none is None
    with pytest.raises(budget.OverBudget, match="lower width and height"):
        budget.fit(head, req, need / 100)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("budget")
    s = ServiceProcess(d / "data", d / "server.log", idle_refine="false", queue_size=2,
                       max_ray_samples=4e7, max_refine_ms=400, max_streams=3, max_streams_per_client=2).start()
    yield s
    s.stop()


def test_a_frame_over_the_ray_budget_is_degraded_and_says_so(client):
    ok = client.get("/volumes/demo/render", params={**SMALL, "samples_per_voxel": 8})
    assert ok.status_code == 200 and "x-voxlight-degraded" not in ok.headers
    big = client.get("/volumes/demo/render", params={"width": 512, "height": 512, "samples_per_voxel": 8})
    assert big.status_code == 200, big.text
    assert big.headers["x-voxlight-degraded"].startswith("samples_per_voxel 8 -> ")
    huge = client.get("/volumes/demo/render", params={"width": 2048, "height": 2048})
    assert huge.status_code == 422 and "lower width and height" in huge.json()["detail"]


def test_converge_is_cut_at_the_refinement_limit_and_a_small_request_behind_it_is_answered(server):
    async def scenario():
        async with httpx.AsyncClient(base_url=server.url, timeout=120) as c:
            t0 = time.perf_counter()
            heavy = asyncio.create_task(c.get("/volumes/demo/render", params={
                **SMALL, "mode": "scattering", "scatter_directions": 256, "converge": "true"}))
            await asyncio.sleep(0.2)
            small = await c.get("/volumes/demo/render", params={**SMALL, "mode": "emission"})
            small_s = time.perf_counter() - t0
            return await heavy, small, small_s

    heavy, small, small_s = asyncio.run(scenario())
    assert heavy.status_code == 200 and heavy.headers["x-converged"] == "false"
    assert "refinement stopped at step" in heavy.headers["x-voxlight-degraded"]
    assert small.status_code == 200 and small_s < 20, small_s


def test_frames_of_clients_that_hung_up_are_not_rendered(server, client):
    before = client.get("/stats").json()["jobs"]

    async def scenario():
        async with httpx.AsyncClient(base_url=server.url, timeout=120) as c:
            blocker = asyncio.create_task(c.get("/volumes/demo/render", params={  # >= max_refine_ms (400)
                **SMALL, "mode": "scattering", "scatter_directions": 256, "anisotropy": 0.3,
                "converge": "true"}))
            await asyncio.sleep(0.1)
            async with httpx.AsyncClient(base_url=server.url, timeout=0.15) as impatient:
                gone = [impatient.get("/volumes/demo/render", params={**SMALL, "azimuth": i}) for i in range(2)]
                results = await asyncio.gather(*gone, return_exceptions=True)
            assert all(isinstance(r, httpx.TimeoutException) for r in results), results
            return await blocker

    assert asyncio.run(scenario()).status_code == 200
    time.sleep(0.5)
    after = client.get("/stats").json()["jobs"]
    assert after["cancelled"] - before.get("cancelled", 0) == 2, (before, after)
    assert after["rendered"] - before["rendered"] == 1, (before, after)


def test_streams_are_bounded_and_never_crowd_out_other_requests(server):
    p = {**SMALL, "mode": "lao", "lao_directions": 256, "lao_radius_mm": 30.0, "steps": 1}
    url = server.url + "/volumes/demo/stream"
    with httpx.Client(timeout=60) as c:
        with c.stream("GET", url, params=p) as s1, c.stream("GET", url, params=p) as s2:
            assert s1.status_code == s2.status_code == 200
            third = c.get(url, params=p)
            assert third.status_code == 429 and "per client" in third.json()["detail"]
            other, fourth_client = (httpx.Client(timeout=60, transport=httpx.HTTPTransport(local_address=a))
                                    for a in ("127.0.0.3", "127.0.0.4"))  # other clients: other addresses
            with other, fourth_client, other.stream("GET", url, params=p) as s3:
                assert s3.status_code == 200
                fourth = fourth_client.get(url, params=p)
                assert fourth.status_code == 429 and "streams open" in fourth.json()["detail"]
                # three unread streams and a queue of 2: every ordinary request is still served
                codes = [c.get(server.url + "/volumes/demo/render", params={**SMALL, "azimuth": i}).status_code
                         for i in range(6)]
                assert codes == [200] * 6, codes
        # closed streams give their slots back
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            again = c.get(url, params={**SMALL, "mode": "diffuse"})
            if again.status_code == 200:
                break
            time.sleep(0.2)
        assert again.status_code == 200
