"""Latency of 512^2 PNG stills with several viewers at once, two service packages paired in one
run (issue 19, the encoding off the render thread): rounds alternate a `voxlight serve` of an
older package (its package assembled as bench/opaque_strip.py's docstring shows) and one of
this tree, each fresh, on 127.0.0.1:

    .venv/bin/python bench/still_latency.py --before /tmp/pkg_b [--after DIR] [--viewers 4]
                                            [--duration 20] [--rounds 2] [--mode scattering]

Each round uploads the CT head, converges the mode's illumination (CT-Bone) once, each viewer
asks for one frame to warm up, then `--viewers` threads, each its own session, ask for
camera-only stills one after another
(format=png, 512x512, the azimuth a degree further each time, steps=1: one averaged pass
each) for `--duration` seconds.  Reported per package over its rounds: p50/p95/p99 of the
latency, frames per second, the median Server-Timing stages, errors; the 1-minute load
average at the start and the end of the run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import CT_HEAD, ServiceProcess, emit  # noqa: E402
from http_latency import parse_server_timing, upload  # noqa: E402


def percentile(values, q):
    v = sorted(values)
    return v[min(len(v) - 1, int(round(q / 100.0 * (len(v) - 1))))] if v else None


def one_round(pythonpath: str | None, args) -> dict:
    import httpx

    saved = os.environ.get("PYTHONPATH")
    if pythonpath:
        os.environ["PYTHONPATH"] = pythonpath
    else:
        os.environ.pop("PYTHONPATH", None)
    try:
        server = ServiceProcess().start(timeout=300)
    finally:
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved
    try:
        vid = upload(server.url, CT_HEAD)
        base = {"mode": args.mode, "preset": "CT-Bone", "width": args.size, "height": args.size, "format": "png"}
        r = httpx.get(f"{server.url}/volumes/{vid}/render", params={**base, "converge": "true"}, timeout=600)
        r.raise_for_status()
        rows, errors = [], []
        ready = threading.Barrier(args.viewers + 1)
        deadline = [0.0]

        def viewer(k: int) -> None:
            with httpx.Client(timeout=120) as client:
                client.get(f"{server.url}/volumes/{vid}/render", params={**base, "session": f"viewer-{k}"})
                ready.wait()  # warmed up (the pre-lit bake, the first view): the timed part starts
                i = 0
                while time.perf_counter() < deadline[0]:
                    params = {**base, "azimuth": 30 + 90 * k + i, "steps": 1, "session": f"viewer-{k}"}
                    t = time.perf_counter()
                    try:
                        resp = client.get(f"{server.url}/volumes/{vid}/render", params=params)
                    except httpx.HTTPError as exc:
                        errors.append(type(exc).__name__)
                        continue
                    ms = (time.perf_counter() - t) * 1e3
                    if resp.status_code != 200:
                        errors.append(resp.status_code)
                    else:
                        rows.append((ms, parse_server_timing(resp.headers.get("server-timing", ""))))
                    i += 1

        threads = [threading.Thread(target=viewer, args=(k,)) for k in range(args.viewers)]
        for t in threads:
            t.start()
        deadline[0] = time.perf_counter() + 600.0
        ready.wait()
        deadline[0] = time.perf_counter() + args.duration
        for t in threads:
            t.join()
        return {"rows": rows, "errors": errors}
    finally:
        server.stop()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", required=True, metavar="DIR", help="PYTHONPATH of the older package")
    p.add_argument("--after", default=None, metavar="DIR", help="PYTHONPATH of the newer one (default: this tree)")
    p.add_argument("--viewers", type=int, default=4)
    p.add_argument("--duration", type=float, default=20.0, help="seconds of stills per round")
    p.add_argument("--rounds", type=int, default=2, help="rounds per package, alternating")
    p.add_argument("--mode", default="scattering")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--out", default=None, help="result name under bench/results/")
    args = p.parse_args(argv)
    load_start = os.getloadavg()[0]
    t0 = time.perf_counter()
    runs = {"before": [], "after": []}
    for i in range(args.rounds):
        for name in (("before", "after") if i % 2 == 0 else ("after", "before")):
            runs[name].append(one_round(args.before if name == "before" else args.after, args))
    result = {"benchmark": "still_latency", "viewers": args.viewers, "duration_s": args.duration,
              "rounds": args.rounds, "mode": args.mode, "size": args.size,
              "packages": {"before": args.before, "after": args.after or "this tree"},
              "load_average_1min": {"start": round(load_start, 2), "end": round(os.getloadavg()[0], 2)}}
    for name, rounds in runs.items():
        rows = [r for run in rounds for r in run["rows"]]
        ms = [r[0] for r in rows]
        stages = sorted({k for _, st in rows for k in st})
        result[name] = {
            "frames": len(ms), "frames_per_s": round(len(ms) / (args.duration * args.rounds), 2),
            "p50_ms": round(percentile(ms, 50), 1) if ms else None,
            "p95_ms": round(percentile(ms, 95), 1) if ms else None,
            "p99_ms": round(percentile(ms, 99), 1) if ms else None,
            "server_timing_median_ms": {k: round(statistics.median(st.get(k, 0.0) for _, st in rows), 1)
                                        for k in stages},
            "errors": [e for run in rounds for e in run["errors"]],
        }
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    emit(result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
