"""Memory bounded by VOXLIGHT_GPU_MEMORY_BUDGET while a client changes transfer
functions (issue 13, defect 2).

Every GPU allocation is counted (volume and per-TF textures: lookup, skip and
alpha tables, the pre-classified extinction volume; gradients; illumination
states; baked and pre-lit light; frame targets) and the least recently used
are released after each frame, never what that frame used.

You should see: 70 distinct inline TFs rendered by the real renderer with
`gpu_bytes` within the budget after every frame, the first TF's frame the same
when it comes back after its textures were evicted, and against the real
server the RSS of the service and its render process flat across 40 TF changes.
"""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight.request import IlluminationParams, RenderRequest
from voxlight.transfer import TransferFunction
from voxlight.volume import Volume


def _ball(n: int = 64) -> Volume:
    x = np.linspace(-1, 1, n)
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    return Volume(np.where(r < 0.7, 300 + 600 * (0.7 - r), -1000).astype(np.int16), (1.0, 1.0, 1.0), "CT")


def _tf(i: int) -> TransferFunction:
    lo = -200 + 5 * i  # 70 distinct ramps
    return TransferFunction([[-1000, 0, 0, 0, 0], [lo, 1, 0.8, 0.6, 0], [lo + 300, 1, 1, 1, 0.4], [1000, 1, 1, 1, 0.6]])


def test_seventy_transfer_functions_stay_within_the_budget(renderer):
    from voxlight.gpu.renderer import Renderer

    budget = 8 << 20
    r = Renderer(renderer.config, ctx=renderer.ctx, memory_budget_bytes=budget)
    try:
        r.add_volume("v", _ball())
        first = None
        peak = 0
        for i in range(70):
            req = RenderRequest(tf=_tf(i), mode="global", width=32, height=32,
                                illumination=IlluminationParams(shadow_size=32))
            frame = r.render("v", req)
            peak = max(peak, r.gpu_bytes())
            assert r.gpu_bytes() <= budget, (i, r.gpu_bytes(), r.stats())
            if i == 0:
                first = frame.rgba
        stats = r.stats()
        assert stats["evictions"].get("tf", 0) > 0 and stats["evictions"].get("illum", 0) > 0, stats
        again = r.render("v", RenderRequest(tf=_tf(0), mode="global", width=32, height=32,
                                            illumination=IlluminationParams(shadow_size=32)))
        np.testing.assert_array_equal(again.rgba, first)  # rebuilt after eviction: the same frame
    finally:
        r.close()


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


@pytest.mark.http
def test_the_service_process_stays_flat_across_transfer_function_changes(tmp_path):
    budget = 64 << 20
    s = ServiceProcess(tmp_path / "data", tmp_path / "server.log", idle_refine="false",
                       gpu_memory_budget=budget).start()
    try:
        with httpx.Client(base_url=s.url, timeout=120) as c:
            rss, gpu = [], []
            for i in range(40):
                tf = {"points": [[-1000, 0, 0, 0, 0], [-200 + 7 * i, 1, 0.8, 0.6, 0], [300 + 7 * i, 1, 1, 1, 0.3],
                                 [3000, 1, 1, 1, 0.5]]}
                r = c.post("/volumes/demo/render", json={"width": 64, "height": 64, "mode": "global",
                                                         "shadow_size": 64, "tf": tf})
                assert r.status_code == 200, r.text
                renderer = c.get("/stats").json()["renderer"]
                gpu.append(renderer["gpu_bytes"])
                # the textures live in the render process (VOXLIGHT_RENDER_PROCESS, the default)
                rss.append(_rss_mb(s.proc.pid) + _rss_mb(renderer["render_pid"]))
        assert max(gpu) <= budget, gpu
        settled = rss[9]  # after the first frames: programs compiled, first textures made
        assert max(rss[10:]) - settled < 64, (settled, rss)  # flat within 64 MB (before the fix: ~+10 MB a TF)
    finally:
        s.stop()
