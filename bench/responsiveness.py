"""How responsive the HTTP side stays while the render thread works (issue 13, defect 4).

For each configuration (`--configs`, default: the render thread in the service
process, and the renderer in its own process) a fresh `voxlight serve` gets:

1. a prober asking `/healthz` every 20 ms, all the time;
2. a large frame (1024^2, 4 samples a voxel) alone: /healthz latency during it;
3. a burst of 200 concurrent frame requests (and the large frame): the latency of
   the 503s (a full queue must answer at once) and of /healthz.

Prints JSON: per configuration p50 / p99 / max of /healthz during each phase,
and of the 503 answers.  Usage: .venv/bin/python bench/responsiveness.py [--configs thread,process]
"""

from __future__ import annotations

import argparse
import asyncio
import os
import statistics
import tempfile
import time
from pathlib import Path

import httpx

from common import ServiceProcess, emit, machine

BIG = {"width": 1024, "height": 1024, "mode": "diffuse", "samples_per_voxel": 4}
SMALL = {"width": 256, "height": 256, "mode": "diffuse"}


def _pct(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = sorted(values)
    return {"n": len(v), "p50_ms": round(statistics.median(v), 1),
            "p99_ms": round(v[min(len(v) - 1, int(0.99 * len(v)))], 1), "max_ms": round(v[-1], 1)}


async def _probe(c: httpx.AsyncClient, out: list, stop: asyncio.Event) -> None:
    while not stop.is_set():
        t = time.perf_counter()
        await c.get("/healthz")
        out.append((time.perf_counter() - t) * 1e3)
        await asyncio.sleep(0.02)


async def _phase(url: str, work) -> tuple[list, object]:
    async with httpx.AsyncClient(base_url=url, timeout=300, limits=httpx.Limits(max_connections=400)) as c:
        latencies: list[float] = []
        stop = asyncio.Event()
        prober = asyncio.create_task(_probe(c, latencies, stop))
        await asyncio.sleep(0.3)
        latencies.clear()
        result = await work(c)
        stop.set()
        await prober
        return latencies, result


async def _big(c: httpx.AsyncClient):
    r = await c.get("/volumes/demo/render", params=BIG)
    return r.status_code


async def _burst(c: httpx.AsyncClient):
    async def one(i: int):
        t = time.perf_counter()
        r = await c.get("/volumes/demo/render", params={**SMALL, "azimuth": i})
        return r.status_code, (time.perf_counter() - t) * 1e3

    big = asyncio.create_task(c.get("/volumes/demo/render", params=BIG))
    await asyncio.sleep(0.05)
    answers = await asyncio.gather(*(one(i) for i in range(200)))
    await big
    return answers


def run(config: str) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        s = ServiceProcess(Path(tmp) / "data", Path(tmp) / "server.log", idle_refine="false",
                           render_process="true" if config == "process" else "false").start()
        try:
            httpx.get(s.url + "/volumes/demo/render", params=BIG, timeout=300)  # warm: programs compiled
            httpx.get(s.url + "/volumes/demo/render", params=SMALL, timeout=300)
            alone, _ = asyncio.run(_phase(s.url, _big))
            during, answers = asyncio.run(_phase(s.url, _burst))
        finally:
            s.stop()
    codes = {}
    for code, _ in answers:
        codes[code] = codes.get(code, 0) + 1
    return {"healthz_during_large_frame": _pct(alone), "healthz_during_burst": _pct(during),
            "burst_503": _pct([ms for code, ms in answers if code == 503]),
            "burst_200": _pct([ms for code, ms in answers if code == 200]), "burst_codes": codes}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="thread,process")
    args = ap.parse_args()
    out = {"machine": machine(), "load": os.getloadavg()[0], "large_frame": BIG, "burst_frame": SMALL}
    for config in args.configs.split(","):
        out[config] = run(config)
    out["load_after"] = os.getloadavg()[0]
    emit(out, "responsiveness_cpu")


if __name__ == "__main__":
    main()
