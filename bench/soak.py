"""The soak (`make soak`, issue 13): a real `voxlight serve` under the load scenario
for 10 minutes with periodic uploads, transfer function changes and deletes, then
schemathesis with a large example budget against a fresh one.

    .venv/bin/python bench/soak.py [--minutes 10] [--users 4] [--examples 200] [--no-fuzz]

Load: bench/loadtest/locustfile.py (locust, headless: `--users` web viewers
orbiting the demo volume, drag frames, stills, light and preset changes).
Beside it, one client churns: every 30 s an upload (a 48^3 NIfTI, each a
little different) with an Idempotency-Key, sent twice (a client's retry), and
one frame of it; every 5 s a frame with an inline transfer function never
seen before, of a volume taken in turn; every 60 s the oldest upload is
deleted and its frames must answer 410 from then on.  A prober asks /healthz
every 100 ms; every 5 s the RSS of the service and of its render process and
/stats gpu_bytes are sampled.  The service runs with
VOXLIGHT_GPU_MEMORY_BUDGET = 192 MiB, less than the churn's transfer functions and
illumination states need together, so the budget evicts during the run.

Criteria (the soak fails, exit 1, when one is not met):
* errors: no answer other than the scenario's (200; 201 and 204 of the churn;
  410 for a deleted volume's frame) and no transport error, 503 included;
* every retried upload answered with its first one's record; the service alive;
* memory: the mean RSS (service + render process) of the last minute within
  RSS_MARGIN_MB of the mean of the minute after gpu_bytes first reached 90 % of
  the budget (until then the caches grow by design), and gpu_bytes never over
  the budget at a sample;
* latency: camera frame p50 and p95 of the last two minutes within 20 % of
  the first two after warm-up.
Fuzz: schemathesis `--checks all`, every phase, `--examples` per operation
(tests/test_openapi.py's run with a large budget): no failure, the service alive.
Prints JSON (bench/results/soak.json).

`--cluster` runs the second scenario instead (bench/soak_cluster.py, issue 22): `make cluster`'s
3 replicas behind nginx under the same load through the router, with hostile fake PACSes as
DICOMweb sources (bench/results/soak_cluster.json; no schemathesis: that part is the single
replica's). `make soak` runs both.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

from common import ROOT, ServiceProcess, emit, machine

sys.path.insert(0, str(ROOT / "bench"))
from http_latency import CpuMonitor, code_state  # noqa: E402

LOCUSTFILE = ROOT / "bench" / "loadtest" / "locustfile.py"
BUDGET = 192 << 20  # below what the churn's TFs and states need together: the budget evicts
WARMUP_S = 60.0
WINDOW_S = 120.0  # latency windows: the first and the last two minutes
RSS_MARGIN_MB = 64.0
LATENCY_MARGIN = 0.20
LOAD_MODE = "lao_diffuse"


def _rss_mb(pid: int | None) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except (OSError, TypeError):
        pass
    return 0.0


def _nifti(i: int) -> bytes:
    import nibabel as nib

    x = np.linspace(-1, 1, 48)
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    a = np.where(r < 0.5 + 0.02 * (i % 10), 300 + 50 * (i % 7), -1000).astype(np.int16)
    return nib.Nifti1Image(a, np.eye(4)).to_bytes()


def _pct(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    v = sorted(values)
    at = lambda q: v[min(len(v) - 1, int(q * len(v)))]  # noqa: E731
    return {"n": len(v), "p50_ms": round(statistics.median(v), 1), "p95_ms": round(at(0.95), 1),
            "p99_ms": round(at(0.99), 1), "max_ms": round(v[-1], 1)}


class Churn:
    """Uploads, inline TF changes and deletes beside the viewers; /healthz and memory samples."""

    def __init__(self, server: ServiceProcess, t0: float) -> None:
        self.server, self.t0 = server, t0
        self.stop = threading.Event()
        self.codes: dict[str, int] = {}
        self.errors: list[str] = []
        self.uploads: list[str] = []
        self.counts = {"uploads": 0, "retries_answered_with_first": 0, "deletes": 0, "tf_changes": 0,
                       "frames_of_deleted_refused": 0}
        self.healthz: list[tuple[float, float]] = []
        self.samples: list[dict] = []

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _check(self, what: str, r: httpx.Response, *ok: int) -> bool:
        key = f"{what} {r.status_code}"
        self.codes[key] = self.codes.get(key, 0) + 1
        if r.status_code not in ok:
            self.errors.append(f"{self.now():.0f}s {key}: {r.text[:200]}")
            return False
        return True

    def run(self) -> None:
        i = tf_i = 0
        next_up, next_tf, next_del = 5.0, 10.0, 65.0
        with httpx.Client(base_url=self.server.url, timeout=180) as c:
            while not self.stop.wait(0.25):
                t = self.now()
                try:
                    if t >= next_up:
                        i += 1
                        self._upload(c, i)
                        next_up += 30
                    if t >= next_tf:
                        tf_i += 1
                        self._tf_change(c, tf_i)
                        next_tf += 5
                    if t >= next_del and len(self.uploads) > 1:
                        self._delete(c, self.uploads.pop(0))
                        next_del += 60
                except httpx.HTTPError as exc:
                    self.errors.append(f"{self.now():.0f}s churn {type(exc).__name__}: {exc}"[:300])

    def _upload(self, c: httpx.Client, i: int) -> None:
        data, key = _nifti(i), f"soak-{os.getpid()}-{i}"
        files = {"file": (f"phantom-{i}.nii", data)}
        first = c.post("/volumes", files=files, headers={"Idempotency-Key": key})
        again = c.post("/volumes", files=files, headers={"Idempotency-Key": key})
        if self._check("upload", first, 201) and self._check("upload-retry", again, 200, 201):
            vid = first.json()["id"]
            self.counts["uploads"] += 1
            self.counts["retries_answered_with_first"] += again.json().get("id") == vid
            self.uploads.append(vid)
            self._check("frame-of-upload", c.get(f"/volumes/{vid}/render",
                                                 params={"width": 128, "height": 128, "mode": "lao",
                                                         "session": "churn"}), 200)

    def _tf_change(self, c: httpx.Client, n: int) -> None:
        vids = ["demo", *self.uploads]
        lo = -400 + (n * 37) % 800  # a TF never seen before: its tables and derived volumes are new
        tf = {"points": [[-1000, 0, 0, 0, 0], [lo, 1, 0.8, 0.6, 0], [lo + 250 + n % 50, 1, 1, 1, 0.3],
                         [3000, 1, 1, 1, 0.5]]}
        r = c.post(f"/volumes/{vids[n % len(vids)]}/render",
                   json={"width": 192, "height": 192, "mode": ("lao", "scattering", "global")[n % 3],
                         "session": "churn", "tf": tf})
        if self._check("tf-change", r, 200):
            self.counts["tf_changes"] += 1

    def _delete(self, c: httpx.Client, vid: str) -> None:
        if self._check("delete", c.delete(f"/volumes/{vid}"), 204):
            self.counts["deletes"] += 1
        if self._check("frame-of-deleted", c.get(f"/volumes/{vid}/render", params={"width": 64, "height": 64}),
                       404, 410):
            self.counts["frames_of_deleted_refused"] += 1

    def probe(self) -> None:
        with httpx.Client(base_url=self.server.url, timeout=30) as c:
            while not self.stop.wait(0.1):
                t = time.perf_counter()
                try:
                    r = c.get("/healthz")
                    ms = (time.perf_counter() - t) * 1e3
                    if self._check("healthz", r, 200):
                        self.healthz.append((self.now(), ms))
                except httpx.HTTPError as exc:
                    self.errors.append(f"{self.now():.0f}s healthz {type(exc).__name__}")

    def sample(self) -> None:
        with httpx.Client(base_url=self.server.url, timeout=60) as c:
            while not self.stop.wait(5.0):
                try:
                    renderer = c.get("/stats").json().get("renderer") or {}
                except (httpx.HTTPError, ValueError):
                    continue
                self.samples.append({"t_s": round(self.now(), 1),
                                     "service_rss_mb": round(_rss_mb(self.server.proc.pid), 1),
                                     "render_rss_mb": round(_rss_mb(renderer.get("render_pid")), 1),
                                     "gpu_bytes": renderer.get("gpu_bytes", 0)})


def _locust(url: str, users: int, seconds: float, samples: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "LOADTEST_VOLUME": "demo", "LOADTEST_MODE": LOAD_MODE, "LOADTEST_SAMPLES": str(samples)}
    cmd = [str(Path(sys.executable).with_name("locust")), "-f", str(LOCUSTFILE), "--headless", "-u", str(users),
           "-r", str(users), "-t", f"{int(seconds)}s", "--stop-timeout", "30", "--host", url, "--only-summary",
           "--loglevel", "WARNING", "--exit-code-on-error", "0"]
    return subprocess.run(cmd, env=env, cwd=samples.parent, capture_output=True, text=True, timeout=seconds + 180)


def soak(minutes: float, users: int, tmp: Path) -> dict:
    seconds = minutes * 60
    server = ServiceProcess(tmp / "data", tmp / "soak-server.log", gpu_memory_budget=BUDGET).start()
    try:
        with httpx.Client(base_url=server.url, timeout=300) as c:  # shader programs compiled before the clock
            for size, fmt in ((256, "jpeg"), (512, "png")):
                c.get("/volumes/demo/render", params={"mode": LOAD_MODE, "width": size, "height": size,
                                                      "format": fmt, "steps": 0}).raise_for_status()
            render_pid = (c.get("/stats").json().get("renderer") or {}).get("render_pid")
        churn = Churn(server, time.monotonic())
        threads = [threading.Thread(target=f, daemon=True) for f in (churn.run, churn.probe, churn.sample)]
        for t in threads:
            t.start()
        mon = CpuMonitor([p for p in (server.proc.pid, render_pid) if p])
        samples_path = tmp / "locust-samples.jsonl"
        locust = _locust(server.url, users, seconds, samples_path)
        contention = mon.stop()
        churn.stop.set()
        for t in threads:
            t.join(240)
        alive = server.proc.poll() is None and httpx.get(server.url + "/healthz", timeout=30).status_code == 200
        stats = httpx.get(server.url + "/stats", timeout=30).json()
    finally:
        server.stop()
    if locust.returncode != 0 or not samples_path.exists():
        raise RuntimeError(f"locust exited {locust.returncode}:\n{locust.stderr[-3000:]}")
    viewer = [json.loads(line) for line in samples_path.read_text().splitlines() if line.strip()]
    frames = [s for s in viewer if s["type"] == "GET"]
    failed = [s for s in frames if s["error"] is not None]
    viewer_codes: dict[str, int] = {}
    for s in failed:
        viewer_codes[f"{s['name']}: {s['error']}"[:160]] = viewer_codes.get(f"{s['name']}: {s['error']}"[:160], 0) + 1
    # the locust sample clock starts when locust imports the scenario: within a second of churn's t0
    camera = [(s["t"], s["ms"]) for s in frames if s["error"] is None and s["name"] == "camera"]
    span = max((t for t, _ in camera), default=seconds)
    early = _pct([ms for t, ms in camera if WARMUP_S <= t < WARMUP_S + WINDOW_S])
    late = _pct([ms for t, ms in camera if t >= span - WINDOW_S])
    lat_ok = bool(early["n"] and late["n"]) and all(late[k] <= (1 + LATENCY_MARGIN) * early[k]
                                                     for k in ("p50_ms", "p95_ms"))
    total = [(s["t_s"], s["service_rss_mb"] + s["render_rss_mb"]) for s in churn.samples]
    # the caches grow by design until the budget is (nearly) full: memory is compared from then on
    filled = next((s["t_s"] for s in churn.samples if s["t_s"] >= WARMUP_S and s["gpu_bytes"] >= 0.9 * BUDGET),
                  WARMUP_S)
    first = [v for t, v in total if filled <= t < filled + 60]
    last = [v for t, v in total if t >= seconds - 60]
    rss_first, rss_last = statistics.fmean(first or [0]), statistics.fmean(last or [0])
    gpu_max = max((s["gpu_bytes"] for s in churn.samples), default=0)
    rss_ok = bool(first and last) and abs(rss_last - rss_first) <= RSS_MARGIN_MB
    errors = [f"viewer {k} x{n}" for k, n in viewer_codes.items()] + churn.errors
    crit = {"no_errors": not errors, "service_alive": alive,
            "retries_answered_with_first": churn.counts["retries_answered_with_first"] == churn.counts["uploads"] > 0,
            "rss_within_margin": rss_ok, "gpu_bytes_within_budget": gpu_max <= BUDGET,
            "latency_within_20_percent": lat_ok}
    return {
        "minutes": minutes, "viewers": users, "load_mode": LOAD_MODE, "gpu_memory_budget": BUDGET,
        "criteria": crit, "passed": all(crit.values()),
        "requests": {"viewer_frames": len(frames), "churn_and_probe": sum(churn.codes.values()),
                     "codes": churn.codes, "viewer_failures": viewer_codes},
        "errors": errors[:30], "error_count": len(errors), **churn.counts,
        "healthz_under_load": _pct([ms for t, ms in churn.healthz if t >= WARMUP_S]),
        "camera_latency": {"first_two_minutes_after_warmup": early, "last_two_minutes": late},
        "rss_mb": {"margin_mb": RSS_MARGIN_MB, "budget_filled_at_s": filled, "minute_after_budget_filled": round(rss_first, 1),
                   "last_minute": round(rss_last, 1), "max": round(max((v for _, v in total), default=0), 1),
                   "service_max": max((s["service_rss_mb"] for s in churn.samples), default=0),
                   "render_process_max": max((s["render_rss_mb"] for s in churn.samples), default=0)},
        "gpu_bytes_max": gpu_max,
        "service_stats_at_end": {"jobs": stats.get("jobs"),
                                 "evictions": (stats.get("renderer") or {}).get("evictions")},
        "cpu_contention": contention, "load_average_at_end": os.getloadavg(), "samples": churn.samples,
    }


def fuzz(examples: int, tmp: Path) -> dict:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_openapi import FUZZ_SETTINGS, schemathesis  # the suite's run: every check, config, hooks

    server = ServiceProcess(tmp / "fuzz-data", tmp / "fuzz-server.log", **FUZZ_SETTINGS).start()
    t = time.perf_counter()
    try:
        run = schemathesis(server.url, examples=examples, timeout=3600)
        alive = server.proc.poll() is None and httpx.get(server.url + "/healthz", timeout=30).status_code == 200
    finally:
        server.stop()
    summary = run.stdout.split("SUMMARY")[-1]
    failures = run.stdout.split("FAILURES")[-1].split("WARNINGS")[0] if "FAILURES" in run.stdout else ""
    cases = re.search(r"Test cases:\s*([^\n]+)", summary)
    return {"examples_per_operation": examples, "phases": "examples,fuzzing,stateful", "checks": "all",
            "wall_s": round(time.perf_counter() - t, 1), "exit_code": run.returncode, "service_alive": alive,
            "test_cases": cases.group(1).strip() if cases else None,
            "summary": [line.strip() for line in summary.splitlines() if line.strip()][:40],
            "failures": [line.rstrip() for line in failures.splitlines() if line.strip()][:80],
            "passed": run.returncode == 0 and alive}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--users", type=int, default=4)
    ap.add_argument("--examples", type=int, default=200, help="schemathesis examples per operation")
    ap.add_argument("--no-fuzz", action="store_true", help="the load part only")
    ap.add_argument("--no-load", action="store_true", help="the schemathesis part only")
    ap.add_argument("--cluster", action="store_true",
                    help="the cluster and hostile PACS scenario (bench/soak_cluster.py) instead, without schemathesis")
    args = ap.parse_args()
    name = "soak_cluster" if args.cluster else "soak"
    result = {"benchmark": name, "machine": machine(), "code": code_state(), "load_before": os.getloadavg()}
    with tempfile.TemporaryDirectory(prefix="voxlight-soak-") as d:
        if args.cluster:
            from soak_cluster import soak_cluster

            result["soak_cluster"] = soak_cluster(args.minutes, args.users, Path(d))
        elif not args.no_load:
            result["soak"] = soak(args.minutes, args.users, Path(d))
        if not (args.no_fuzz or args.cluster):
            result["fuzz"] = fuzz(args.examples, Path(d))
    result["load_after"] = os.getloadavg()
    result["passed"] = all(result[part]["passed"] for part in ("soak", "soak_cluster", "fuzz") if part in result)
    emit(result, name)
    return 0 if result["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
