"""Load test of refinement latency: N simulated web viewers (locust, headless)
against one voxlight service on 127.0.0.1.

    .venv/bin/python bench/loadtest/run.py [--quick] [--users 1,4,8,16] [--duration 30]
                                           [--mode lao_diffuse] [--demo] [--out NAME]
                                           [--interactive-frame-ms 0,60]

For each N a fresh ``voxlight serve`` (127.0.0.1, free port, temporary data
dir, default settings: idle refinement on, queue of 8) is started, the CT head
is uploaded (``--demo``: the built-in demo volume), two frames warm up the
shader programs, and ``locust -f bench/loadtest/locustfile.py --headless -u N
-r N -t DURATION`` runs the scenario (see the locustfile).  A fresh server per
N means every run starts with a cold illumination cache.

Reported per N, from every request's exact time (the locustfile's sample
log): p50/p95/p99/mean latency per category (``camera`` drag frames,
``camera_still`` 512 PNG stills, ``camera_only`` both, ``light_change``,
``preset_change``, ``first_frame``, ``all_frames``), time from a change to
the illumination's convergence (``converged_after_*``; the locustfile's ``light_converged``) and the changes still
unconverged when the run ended (with how long they had waited), throughput (200 frames per second over the run), error counts
(non-200 other than 503/409, transport errors), 503 (back-pressure) and 409
(superseded) counts, and the service's /stats worker counters.
``--quick``: N = 1, 4 for 15 s each.  ``--interactive-frame-ms 0,60`` runs every N once per
value of the service's drag-frame target (VOXLIGHT_INTERACTIVE_FRAME_MS; 0: drag frames never
lowered), one after the other, so the comparison is made in one run; ``lowered`` counts the drag
frames the service rendered with fewer rays and the edges they were rendered at.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from common import CT_HEAD, emit, machine  # noqa: E402
from http_latency import CpuMonitor, Server, code_state, upload  # noqa: E402

LOCUSTFILE = HERE / "locustfile.py"
FRAME_NAMES = ("first_frame", "camera", "camera_still", "light_change", "preset_change")


def pct(xs: list[float], q: float) -> float:
    """Percentile by linear interpolation between closest ranks."""
    xs = sorted(xs)
    if len(xs) == 1:
        return xs[0]
    k = (len(xs) - 1) * q / 100
    lo = int(k)
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (k - lo)


def dist(xs: list[float]) -> dict:
    if not xs:
        return {"count": 0}
    return {"count": len(xs), "p50_ms": round(pct(xs, 50), 1), "p95_ms": round(pct(xs, 95), 1),
            "p99_ms": round(pct(xs, 99), 1), "mean_ms": round(statistics.fmean(xs), 1),
            "max_ms": round(max(xs), 1)}


def summarise(samples: list[dict], duration_s: float) -> dict:
    edges = sorted(s["lowered"] for s in samples if s.get("lowered"))
    drags = sum(1 for s in samples if s["name"] == "camera" and s["error"] is None)
    ok = {n: [] for n in FRAME_NAMES}
    converge: dict[str, list[float]] = {}
    pending: dict[str, list[float]] = {}
    errors: dict[str, int] = {}
    n503 = n409 = 0
    for s in samples:
        name, typ = s["name"], s["type"]
        if typ == "CONVERGE":
            converge.setdefault(name, []).append(s["ms"])
        elif typ == "CONVERGE_PENDING":
            pending.setdefault(name, []).append(s["ms"])
        elif name.startswith("503:"):
            n503 += 1
        elif name.startswith("409:"):
            n409 += 1
        elif s["error"] is not None:
            key = f"{name}: {s['error']}"
            errors[key] = errors.get(key, 0) + 1
        else:
            ok.setdefault(name, []).append(s["ms"])
    frames = [x for n in FRAME_NAMES for x in ok.get(n, [])]
    out = {"latency": {n: dist(ok.get(n, [])) for n in FRAME_NAMES}}
    out["latency"]["camera_only"] = dist(ok["camera"] + ok["camera_still"])
    out["latency"]["all_frames"] = dist(frames)
    out["time_to_converged"] = {f"converged_{n}": dist(v) for n, v in sorted(converge.items())}
    out["unconverged_at_end"] = {n: {"count": len(v), "max_waited_ms": round(max(v), 1)}
                                 for n, v in sorted(pending.items())}
    out["throughput_rps"] = round(len(frames) / duration_s, 2)
    out["requests"] = len(frames) + n503 + n409 + sum(errors.values())
    out["errors"] = sum(errors.values())
    out["error_kinds"] = errors
    out["status_503"] = n503
    out["status_409"] = n409
    # the render thread's time by kind of frame (Server-Timing: illumination + raycast + readback + encode)
    busy: dict[str, list[float]] = {}
    for s in samples:
        t = s.get("server_ms") or {}
        if s["error"] is None and t:
            busy.setdefault(s["name"], []).append(sum(t.get(k, 0.0) for k in ("illumination", "exposure", "raycast",
                                                                               "readback", "encode")))
    out["render_thread_ms"] = {n: {"count": len(v), "mean": round(statistics.fmean(v), 1),
                                   "sum_s": round(sum(v) / 1e3, 2)} for n, v in sorted(busy.items())}
    out["lowered"] = {"count": len(edges), "of_drag_frames": drags,
                      "edge_p5_p50_p95": [round(pct(edges, q)) for q in (5, 50, 95)] if edges else None}
    return out


def run_one(users: int, args, tmp: Path, interactive_frame_ms: float | None = None) -> dict:
    import httpx

    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    settings = {} if interactive_frame_ms is None else {"interactive_frame_ms": interactive_frame_ms}
    tag = f"{users}" if interactive_frame_ms is None else f"{users}_{interactive_frame_ms:g}"
    with Server(data_dir=tmp / f"data_{tag}", log_path=tmp / f"server_{tag}.log", **settings) as server:
        volume = "demo" if args.demo else upload(server.url, CT_HEAD)
        warm = {"mode": args.mode, "steps": 0, "session": "warmup"}
        with httpx.Client(base_url=server.url, timeout=300) as c:
            for size, fmt in ((256, "jpeg"), (512, "png")):
                r = c.get(f"/volumes/{volume}/render", params={**warm, "width": size, "height": size,
                                                               "format": fmt})
                r.raise_for_status()
        samples_path = tmp / f"samples_{tag}.jsonl"
        env = {**os.environ, "LOADTEST_VOLUME": volume, "LOADTEST_MODE": args.mode,
               "LOADTEST_SAMPLES": str(samples_path), "LOADTEST_SEED": str(args.seed)}
        if args.demo:
            env.setdefault("LOADTEST_PRESETS", "CT-Bone,CT-Soft-Tissue,CT-Muscle,CT-AAA")
        locust = Path(sys.executable).with_name("locust")
        cmd = [str(locust) if locust.exists() else sys.executable, *([] if locust.exists() else ["-m", "locust"]),
               "-f", str(LOCUSTFILE), "--headless", "-u", str(users), "-r", str(users),
               "-t", f"{args.duration}s", "--stop-timeout", str(args.stop_timeout),
               "--host", server.url, "--csv", str(tmp / f"locust_{tag}"), "--only-summary",
               "--loglevel", "WARNING", "--exit-code-on-error", "0"]
        log(f"N={users}: {' '.join(cmd[1:])}")
        t = time.perf_counter()
        mon = CpuMonitor([server.proc.pid])
        proc = subprocess.run(cmd, env=env, cwd=HERE, capture_output=True, text=True,
                              timeout=args.duration + args.stop_timeout + 120)
        wall = time.perf_counter() - t
        contention = mon.stop()
        if proc.returncode != 0:
            raise RuntimeError(f"locust exited {proc.returncode}:\n{proc.stderr[-3000:]}")
        stats = httpx.get(server.url + "/stats", timeout=30).json()
        samples = [json.loads(line) for line in samples_path.read_text().splitlines() if line.strip()]
    result = {"users": users, "interactive_frame_ms": interactive_frame_ms, "duration_s": args.duration,
              "locust_wall_s": round(wall, 1),
              **summarise(samples, args.duration)}
    result["cpu_contention"] = contention
    cache = (stats.get("renderer") or {}).get("cache") or {}
    result["service_stats"] = {"jobs": stats.get("jobs"), "queue_size": stats.get("queue_size"),
                               "illumination_cache": {k: v for k, v in cache.items() if not isinstance(v, (list, dict))}}
    lat = result["latency"]
    log(f"N={users} target={interactive_frame_ms}: {result['throughput_rps']} frames/s, camera-only p50/p95 "
        f"{lat['camera_only'].get('p50_ms')}/{lat['camera_only'].get('p95_ms')} ms, errors {result['errors']}, "
        f"503 {result['status_503']}, lowered {result['lowered']}")
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="N = 1, 4 for 15 s each")
    p.add_argument("--users", default=None, help="comma-separated user counts (default 1,4,8,16)")
    p.add_argument("--duration", type=int, default=None, help="seconds per N (default 30; --quick 15)")
    p.add_argument("--stop-timeout", type=int, default=15,
                   help="seconds users get to finish the request in flight at the end")
    p.add_argument("--mode", default=os.environ.get("LOADTEST_MODE", "lao_diffuse"))
    p.add_argument("--demo", action="store_true", help="the built-in demo volume instead of the CT head")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=None, help="results name (default loadtest_cpu[_quick])")
    p.add_argument("--interactive-frame-ms", default=None,
                   help="comma-separated drag-frame targets (VOXLIGHT_INTERACTIVE_FRAME_MS) to run each N "
                        "with, in turn (default: the service's default)")
    args = p.parse_args(argv)
    users = [int(u) for u in (args.users or ("1,4" if args.quick else "1,4,8,16")).split(",")]
    args.duration = args.duration or (15 if args.quick else 30)
    name = args.out or ("loadtest_cpu_quick" if args.quick else "loadtest_cpu")

    t0 = time.perf_counter()
    code_at_start = code_state()
    runs = []
    with tempfile.TemporaryDirectory(prefix="voxlight-loadtest-") as d:
        targets = ([float(x) for x in args.interactive_frame_ms.split(",")] if args.interactive_frame_ms
                   else [None])
        for n in users:
            for target in targets:
                runs.append(run_one(n, args, Path(d), target))
    result = {"benchmark": "loadtest", "tool": "locust (headless)",
              "volume": "demo" if args.demo else "ct_head", "mode": args.mode,
              "scenario": {"drag": "256x256 jpeg q70, 0.5 samples/voxel, interactive", "still": "512x512 png every 8th camera request",
                           "p_light_change": 0.1, "p_preset_change": round(1 / 30, 4),
                           "steps": {"drag": 0, "still_light_preset_first": 1},
                           "think_time_s": [0, 0.1], "azimuth_step_deg": [2, 6],
                           "on_503": "waits Retry-After (cap 5 s)"},
              "machine": machine(), "code": {"at_start": code_at_start, "at_end": code_state()}, "runs": runs, "wall_s": round(time.perf_counter() - t0, 1)}
    emit(result, name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
