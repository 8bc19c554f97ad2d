"""The soak's second scenario (`make soak`; `bench/soak.py --cluster`, issue 22): `make cluster`
(deploy/cluster.py: 3 replicas sharing one data directory behind nginx, all on 127.0.0.1) under
the load scenario through the router, with hostile fake PACSes on 127.0.0.1 configured as its
DICOMweb sources, for `--minutes` (10).

Through the router: bench/loadtest/locustfile.py's viewers orbiting the demo volume (on the
replica the ring gives "demo"); every 5 s a frame with a new inline transfer function of a volume
taken in turn (so every replica renders); every 30 s an upload raced with one Idempotency-Key
straight to every replica at once, then retried through the router, and one frame of it; every
60 s a stream of the oldest upload on its replica (through the router) and its DELETE straight to
another replica: the stream must end and the volume's next frame answer 404/410. Probes: /healthz
through the router every 100 ms; the demo's record and a 64^2 frame of it every second; every 5 s
each replica's RSS (service and render process) and gpu_bytes.

The PACS (tests/hostile_pacs.py; one fake DICOMweb server per behaviour, each its own source,
SOURCES): `well` answers properly; `trickle` sends searches and metadata a byte every 0.25 s;
`trickle_instance` the instances; `flood` 300 MB search and metadata answers; `flood_instance` a
300 MB instance; `path_uid` names an instance `../../../../admin/secret`; `wedged` holds every
search. Throughout: a search of `well` every 2 s and a series of it opened, rendered and deleted
every 20 s (its frame and delete follow Retry-After while the replica that fetched it writes it to
the shared store: counted); a search and a series fetch of a hostile source in turn, back to back (HOSTILE); every
30 s a burst of 8 searches of `wedged` (beyond its concurrency limit on every replica).

Criteria (the soak fails, exit 1, when one is not met):
* only the scenario's answers: viewers' frames 200; the churn's 200/201/204, 404/410 for a
  deleted volume's frame; `well`'s searches 200, its series 201; every hostile answer the clear
  error expected of its kind (HOSTILE: the status and a JSON `detail`) within the PACS bound of
  its kind plus HANG_MARGIN_S, never a transport error or a client timeout (a hang);
* every raced upload one volume and every retry its first record; every stream ended within
  STREAM_END_S of the delete on another replica;
* the other routes stay fast: /healthz p99 <= HEALTHZ_P99_S; the probe frame's and record's
  p99 <= PROBE_P99_S, half the PACS's own timeout (a request that waited on the PACS would take
  all of it); `well`'s searches p99 <= PROBE_P99_S while `wedged` holds its searches;
* the PACSes saw no request outside their DICOMweb root; no replica restarted, all alive;
* memory: each replica's service-process RSS of the last minute within RSS_MARGIN_MB of its
  first minute after warm-up (the floods give their memory back); gpu_bytes within the budget.
Prints JSON (bench/results/soak_cluster.json).
"""

from __future__ import annotations

import itertools
import json
import os
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from common import ROOT  # noqa: F401  (puts tests/ on sys.path)
from dicom_series import small_stack
from hostile_pacs import ROOT as PACS_ROOT
from hostile_pacs import HostilePacs
from soak import BUDGET, LOAD_MODE, RSS_MARGIN_MB, WARMUP_S, _locust, _nifti, _pct, _rss_mb
from test_cluster import HEADER, Cluster, nginx_chash

PACS_TIMEOUT_S = 8.0  # VOXLIGHT_DICOMWEB_TIMEOUT_S: one PACS request
FETCH_TIMEOUT_S = 16.0  # VOXLIGHT_DICOMWEB_FETCH_TIMEOUT_S: a whole series
SOURCE_CONCURRENCY = 2  # per source and replica: a burst of 8 searches is beyond it everywhere
HANG_MARGIN_S = 10.0  # what a loaded machine may add to a PACS bound before an answer counts as a hang
HEALTHZ_P99_S = 1.0
PROBE_P99_S = PACS_TIMEOUT_S / 2
STREAM_END_S = 5.0
WEDGED_BURST = 8
REPLICA_SETTINGS = {
    "VOXLIGHT_GPU_MEMORY_BUDGET": str(BUDGET),
    "VOXLIGHT_LOG_LEVEL": "warning",
    "VOXLIGHT_DICOMWEB_TIMEOUT_S": str(PACS_TIMEOUT_S),
    "VOXLIGHT_DICOMWEB_FETCH_TIMEOUT_S": str(FETCH_TIMEOUT_S),
    "VOXLIGHT_DICOMWEB_SOURCE_CONCURRENCY": str(SOURCE_CONCURRENCY),
    "VOXLIGHT_DICOMWEB_MAX_METADATA_BYTES": str(32 << 20),
    "VOXLIGHT_DICOMWEB_MAX_QIDO_BYTES": str(4 << 20),
}
# source name -> the HostilePacs modes it runs with
SOURCES = {"well": {}, "trickle": {"metadata": "trickle", "qido": "trickle"},
           "trickle_instance": {"instance": "trickle"}, "flood": {"metadata": "flood", "qido": "flood"},
           "flood_instance": {"instance": "flood"}, "path_uid": {"metadata": "bad_uid"}, "wedged": {"qido": "hold"}}
# kind -> (source, request, the statuses it must answer, the PACS bound it must answer within)
HOSTILE = {
    "search_trickled": ("trickle", "search", {504}, PACS_TIMEOUT_S),
    "metadata_trickled": ("trickle", "fetch", {504}, FETCH_TIMEOUT_S),
    "search_flooded": ("flood", "search", {502}, PACS_TIMEOUT_S),
    "metadata_flooded": ("flood", "fetch", {413}, FETCH_TIMEOUT_S),
    "instance_trickled": ("trickle_instance", "fetch", {504}, FETCH_TIMEOUT_S),
    "instance_flooded": ("flood_instance", "fetch", {413}, FETCH_TIMEOUT_S),
    "metadata_path_uid": ("path_uid", "fetch", {502}, FETCH_TIMEOUT_S),
    # 503: waited the PACS timeout for a slot; 504: got one, then the PACS timeout
    "search_wedged": ("wedged", "search", {503, 504}, 2 * PACS_TIMEOUT_S),
}
STREAM = {"mode": "scattering", "width": 64, "height": 64, "scatter_directions": 256, "session": "soak-stream"}
BOUNDARY = b"--voxlightframe"


class Pacs:
    """The hostile sources: one HostilePacs per entry of SOURCES, and the answers they led to."""

    def __init__(self, tmp: Path) -> None:
        stack = small_stack(tmp / "stack", seed="soak", n=4)
        self.servers: dict[str, HostilePacs] = {}
        for name, modes in SOURCES.items():
            p = HostilePacs(stack)
            p.mode.update(modes)
            p.hold_s = 3600.0  # until voxlight hangs up
            self.servers[name] = p
        self.study = stack["study"]
        self._series = itertools.count(1)

    def config(self) -> str:
        return json.dumps({name: {"url": p.url} for name, p in self.servers.items()})

    def new_series(self) -> str:
        """A series UID never asked for before: each fetch is a new one (HostilePacs serves any)."""
        return f"1.2.826.0.1.3680043.8.498.{os.getpid()}.{next(self._series)}"

    def outside_root(self) -> list[str]:
        return [p for s in self.servers.values() for p in s.paths if not p.startswith(PACS_ROOT + "/")]

    def stop(self) -> None:
        for p in self.servers.values():
            p.hold_s = p.trickle_s = 0  # held and trickled answers end
            p.stop()


class ClusterSoak:
    """The churn, the PACS traffic and the probes beside the viewers; each a loop on a thread."""

    def __init__(self, cluster: Cluster, pacs: Pacs, t0: float) -> None:
        self.cluster, self.pacs, self.t0 = cluster, pacs, t0
        self.url, self.servers = cluster.url, cluster.servers
        self.stop = threading.Event()
        self._lock = threading.Lock()
        self.codes: dict[str, int] = {}
        self.errors: list[str] = []
        self.uploads: list[str] = []
        self.counts = {"uploads": 0, "racers": 0, "races_one_volume": 0, "retries": 0,
                       "retries_answered_with_first": 0, "tf_changes": 0, "streams_deleted_elsewhere": 0,
                       "streams_ended_in_time": 0, "frames_of_deleted_refused": 0, "well_series_opened": 0,
                       "wedged_bursts": 0, "readyz_degraded_seen": 0, "series_frames_retried_until_stored": 0,
                       "series_deletes_retried_until_stored": 0}
        self.series_on_owner_after_s: list[float] = []
        self.stream_end_s: list[float] = []
        self.pacs_answers: dict[str, dict[str, int]] = {}
        self.pacs_times: dict[str, list[float]] = {}
        self.timings: dict[str, list[tuple[float, float]]] = {"healthz": [], "probe_frame": [], "probe_record": [],
                                                               "well_search": []}
        self.samples: list[dict] = []
        self.pids = {r["addr"]: r["pid"] for r in cluster.info["replicas"]}
        self._upload_n, self._tf_n = itertools.count(1), itertools.count(1)  # never the same key or TF twice

    def now(self) -> float:
        return time.monotonic() - self.t0

    def _error(self, text: str) -> None:
        with self._lock:
            self.errors.append(f"{self.now():.0f}s {text}"[:300])

    def _check(self, what: str, r: httpx.Response, *ok: int) -> bool:
        with self._lock:
            self.codes[f"{what} {r.status_code}"] = self.codes.get(f"{what} {r.status_code}", 0) + 1
        if r.status_code not in ok:
            self._error(f"{what} {r.status_code}: {r.text[:200]}")
            return False
        return True

    def _timed(self, name: str, call) -> httpx.Response:
        t = time.perf_counter()
        r = call()
        self.timings[name].append((self.now(), time.perf_counter() - t))
        return r

    def every(self, period: float, first: float, what: str, step) -> None:
        """`step()` every `period` s from `first` s until the end; an exception is an error."""
        due = first
        while not self.stop.wait(max(0.0, due - self.now())):
            try:
                step()
            except (httpx.HTTPError, ValueError, KeyError, AssertionError) as exc:
                self._error(f"{what} {type(exc).__name__}: {exc}")
            due = max(due + period, self.now())

    def threads(self) -> list[threading.Thread]:
        loops = [(0.1, 0, "healthz", self.probe_healthz), (1.0, 0, "probe", self.probe_demo),
                 (5.0, 0, "sample", self.sample), (30.0, 5, "upload", self.race_upload),
                 (5.0, 10, "tf-change", self.tf_change), (60.0, 65, "stream-delete", self.stream_and_delete),
                 (2.0, 1, "well-search", self.well_search), (20.0, 3, "well-series", self.well_series),
                 (1.0, 2, "hostile-search", self.hostile_kinds("search")),  # back to back
                 (1.0, 4, "hostile-fetch", self.hostile_kinds("fetch")), (30.0, 15, "wedged", self.wedged_burst)]
        return [threading.Thread(target=self.every, args=loop, name=loop[2], daemon=True) for loop in loops]

    # --- probes: the routes that must not wait on the PACS
    def probe_healthz(self) -> None:
        self._check("healthz", self._timed("healthz", lambda: httpx.get(self.url + "/healthz", timeout=30)), 200)

    def probe_demo(self) -> None:
        with httpx.Client(base_url=self.url, timeout=60) as c:
            self._check("probe-record", self._timed("probe_record", lambda: c.get("/volumes/demo")), 200)
            frame = self._timed("probe_frame", lambda: c.get("/volumes/demo/render", params={
                "width": 64, "height": 64, "mode": "lao", "session": "soak-probe"}))
            self._check("probe-frame", frame, 200)

    def sample(self) -> None:
        for addr in self.servers:
            renderer = httpx.get(f"http://{addr}/stats", timeout=30).json().get("renderer") or {}
            self.samples.append({"t_s": round(self.now(), 1), "replica": addr,
                                 "service_rss_mb": round(_rss_mb(self.pids[addr]), 1),
                                 "render_rss_mb": round(_rss_mb(renderer.get("render_pid")), 1),
                                 "gpu_bytes": renderer.get("gpu_bytes", 0)})

    # --- the churn
    def race_upload(self) -> None:
        """One upload with one Idempotency-Key straight to every replica at once, then a client's
        retry through the router: one volume, every answer its record."""
        n = next(self._upload_n)
        data, key = _nifti(n), f"soak-cluster-{os.getpid()}-{n}"
        barrier = threading.Barrier(len(self.servers))

        def send(addr: str) -> httpx.Response:
            with httpx.Client(base_url=f"http://{addr}", timeout=180) as c:
                barrier.wait(60)
                return c.post("/volumes", files={"file": (f"phantom-{n}.nii", data)}, headers={"Idempotency-Key": key})

        with ThreadPoolExecutor(len(self.servers)) as pool:
            racers = list(pool.map(send, self.servers))
        ok = [r for r in racers if self._check("upload-race", r, 200, 201)]
        self.counts["racers"] += len(racers)
        ids = {r.json()["id"] for r in ok}
        if len(ok) != len(racers) or len(ids) != 1:
            self._error(f"upload-race: {len(ids)} volumes from one Idempotency-Key "
                        f"(answered by {sorted(r.headers.get(HEADER, '?') for r in racers)})")
            return
        vid = ids.pop()
        self.counts["uploads"] += 1
        self.counts["races_one_volume"] += 1
        with httpx.Client(base_url=self.url, timeout=180) as c:
            again = c.post("/volumes", files={"file": (f"phantom-{n}.nii", data)}, headers={"Idempotency-Key": key})
            if self._check("upload-retry", again, 200, 201):
                self.counts["retries"] += 1
                self.counts["retries_answered_with_first"] += again.json().get("id") == vid
            self._check("frame-of-upload", c.get(f"/volumes/{vid}/render", params={
                "width": 128, "height": 128, "mode": "lao", "session": "soak-upload"}), 200)
        with self._lock:
            self.uploads.append(vid)

    def tf_change(self) -> None:
        n = next(self._tf_n)
        vids = ["demo", *self.uploads]
        lo = -400 + (n * 37) % 800  # a TF never seen before: its tables and derived volumes are new
        tf = {"points": [[-1000, 0, 0, 0, 0], [lo, 1, 0.8, 0.6, 0], [lo + 250 + n % 50, 1, 1, 1, 0.3],
                         [3000, 1, 1, 1, 0.5]]}
        r = httpx.post(f"{self.url}/volumes/{vids[n % len(vids)]}/render", timeout=180, json={
            "width": 192, "height": 192, "mode": ("lao", "scattering", "global")[n % 3], "session": "soak-tf", "tf": tf})
        if self._check("tf-change", r, 200, 404, 410) and r.status_code == 200:  # 404/410: deleted meanwhile
            self.counts["tf_changes"] += 1

    def stream_and_delete(self) -> None:
        """The oldest upload streamed on its replica (through the router), deleted on another."""
        with self._lock:
            if len(self.uploads) < 2:
                return
            vid = self.uploads.pop(0)
        owner = nginx_chash(vid, self.servers)
        elsewhere = self.servers[(self.servers.index(owner) + 1 + self.counts["streams_deleted_elsewhere"] % 2)
                                 % len(self.servers)]
        frames: list[float] = []
        ended: list[float] = []
        problems: list[str] = []

        def watch() -> None:
            try:
                with httpx.Client(base_url=self.url, timeout=120) as c, \
                        c.stream("GET", f"/volumes/{vid}/stream", params=STREAM) as s:
                    if s.status_code != 200 or s.headers.get(HEADER) != owner:
                        problems.append(f"stream {s.status_code} from {s.headers.get(HEADER)} (owner {owner})")
                        return
                    for chunk in s.iter_bytes():
                        frames.extend(time.monotonic() for _ in range(chunk.count(BOUNDARY + b"\r\n")))
                        if BOUNDARY + b"--" in chunk:
                            break
            except httpx.HTTPError as exc:
                problems.append(f"stream {type(exc).__name__}: {exc}")
            ended.append(time.monotonic())

        t = threading.Thread(target=watch, daemon=True)
        t.start()
        deadline = time.monotonic() + 90
        while len(frames) < 2 and t.is_alive() and time.monotonic() < deadline:
            time.sleep(0.05)
        if problems or len(frames) < 2 or ended:
            self._error(f"stream-delete: the stream never got going ({len(frames)} frames; {problems})")
            t.join(120)
            return
        deleted_at = time.monotonic()
        self._check("delete-elsewhere", httpx.delete(f"http://{elsewhere}/volumes/{vid}", timeout=60), 204)
        t.join(60)
        self.counts["streams_deleted_elsewhere"] += 1
        if not ended:
            self._error(f"stream-delete: the stream on {owner} went on 60 s after the delete on {elsewhere}")
            return
        took = ended[0] - deleted_at
        self.stream_end_s.append(round(took, 2))
        if took <= STREAM_END_S and not problems:
            self.counts["streams_ended_in_time"] += 1
        else:
            self._error(f"stream-delete: the stream ended {took:.1f} s after the delete elsewhere ({problems})")
        r = httpx.get(f"{self.url}/volumes/{vid}/render", params={"width": 64, "height": 64}, timeout=60)
        if self._check("frame-of-deleted", r, 404, 410):
            self.counts["frames_of_deleted_refused"] += 1

    # --- the PACS
    def well_search(self) -> None:
        r = self._timed("well_search", lambda: httpx.get(f"{self.url}/dicomweb/well/studies", timeout=60))
        self._pacs_answer("search_well", r, 200)

    def well_series(self) -> None:
        path = f"/dicomweb/well/studies/{self.pacs.study}/series/{self.pacs.new_series()}"
        with httpx.Client(base_url=self.url, timeout=FETCH_TIMEOUT_S + 60) as c:
            r = c.post(path, params={"wait": FETCH_TIMEOUT_S + 10})
            if not self._pacs_answer("series_well", r, 201):
                return
            vid = r.json()["id"]
            t = time.monotonic()
            frame = self._until_stored(c, "frame", lambda: c.get(f"/volumes/{vid}/render",
                                                                  params={"width": 64, "height": 64}), 503)
            self._check("frame-of-series", frame, 200)
            self.series_on_owner_after_s.append(round(time.monotonic() - t, 2))
            self._check("delete-series", self._until_stored(c, "delete", lambda: c.delete(f"/volumes/{vid}"), 409), 204)
            self.counts["well_series_opened"] += 1

    def _until_stored(self, c: httpx.Client, what: str, call, waiting: int) -> httpx.Response:
        """A fetched series is served from memory by the replica that fetched it and written to the
        shared store just after; its owner on the ring (where the router sends its frames) answers
        503 + Retry-After (a delete 409) until the write lands: retried as the answer says, counted."""
        deadline = time.monotonic() + 60
        while (r := call()).status_code == waiting and time.monotonic() < deadline:
            self.counts[f"series_{what}s_retried_until_stored"] += 1
            time.sleep(min(2.0, float(r.headers.get("retry-after", 1))))
        return r

    def hostile_kinds(self, request: str):
        kinds = itertools.cycle([k for k, v in HOSTILE.items() if v[1] == request and v[0] != "wedged"])
        return lambda: self.hostile(next(kinds))

    def hostile(self, kind: str) -> None:
        source, request, expected, bound = HOSTILE[kind]
        study = f"/dicomweb/{source}/studies"
        with httpx.Client(base_url=self.url, timeout=bound + 60) as c:
            t = time.perf_counter()
            try:
                if request == "search":
                    r = c.get(study)
                else:
                    r = c.post(f"{study}/{self.pacs.study}/series/{self.pacs.new_series()}",
                               params={"wait": FETCH_TIMEOUT_S + 10})
            except httpx.HTTPError as exc:
                self._pacs_answer(kind, None, *expected, error=f"{type(exc).__name__} after "
                                                                f"{time.perf_counter() - t:.1f} s (a hang)")
                return
            took = time.perf_counter() - t
        self.pacs_times.setdefault(kind, []).append(took)
        if self._pacs_answer(kind, r, *expected) and took > bound + HANG_MARGIN_S:
            self._error(f"{kind}: answered {r.status_code} after {took:.1f} s; its bound is {bound:.0f} s")

    def _pacs_answer(self, kind: str, r: httpx.Response | None, *ok: int, error: str | None = None) -> bool:
        label = error.split()[0] if error else str(r.status_code)
        with self._lock:
            counts = self.pacs_answers.setdefault(kind, {})
            counts[label] = counts.get(label, 0) + 1
        if error is not None:
            self._error(f"{kind}: {error}")
            return False
        if r.status_code not in ok:
            self._error(f"{kind}: {r.status_code} (expected {sorted(ok)}): {r.text[:200]}")
            return False
        if r.status_code >= 400:
            try:
                detail = r.json().get("detail")
            except ValueError:
                detail = None
            if not isinstance(detail, str) or not detail:
                self._error(f"{kind}: {r.status_code} without a JSON detail: {r.text[:200]}")
                return False
        return True

    def wedged_burst(self) -> None:
        """More searches of the wedged source than its limit on every replica; meanwhile each
        replica's /readyz is asked whether it says so."""
        self.counts["wedged_bursts"] += 1
        with ThreadPoolExecutor(WEDGED_BURST) as pool:
            futures = [pool.submit(self.hostile, "search_wedged") for _ in range(WEDGED_BURST)]
            time.sleep(1.5)
            for addr in self.servers:
                ready = httpx.get(f"http://{addr}/readyz", timeout=30)
                self.counts["readyz_degraded_seen"] += "wedged" in ready.text
            for f in futures:
                f.result()


def _window(values: list[tuple[float, float]], start: float) -> dict:
    return _pct([s * 1e3 for t, s in values if t >= start])


def _p99_s(values: list[tuple[float, float]], start: float) -> float:
    p = _window(values, start)
    return p.get("p99_ms", float("inf")) / 1e3


def soak_cluster(minutes: float, users: int, tmp: Path) -> dict:
    seconds = minutes * 60
    pacs = Pacs(tmp)
    cluster = Cluster(tmp / "cluster", env={**REPLICA_SETTINGS, "VOXLIGHT_DICOMWEB_SOURCES": pacs.config()})
    (tmp / "cluster").mkdir()
    try:
        cluster.start(timeout=400)
        for addr in cluster.servers:  # each replica's shader programs compiled before the clock
            with httpx.Client(base_url=f"http://{addr}", timeout=300) as c:
                for size, fmt, mode in ((256, "jpeg", LOAD_MODE), (512, "png", LOAD_MODE), (192, "png", "scattering"),
                                        (192, "png", "global"), (64, "png", "lao")):
                    c.get("/volumes/demo/render", params={"mode": mode, "width": size, "height": size, "format": fmt,
                                                          "steps": 0}).raise_for_status()
        run = ClusterSoak(cluster, pacs, time.monotonic())
        threads = run.threads()
        for t in threads:
            t.start()
        samples_path = tmp / "locust-samples.jsonl"
        locust = _locust(cluster.url, users, seconds, samples_path)
        run.stop.set()
        for t in threads:
            t.join(2 * FETCH_TIMEOUT_S + 120)
        hung = [t.name for t in threads if t.is_alive()]
        state = json.loads((tmp / "cluster" / "state" / "cluster.json").read_text())
        restarted = [r["addr"] for r in state["replicas"] if r["pid"] != run.pids[r["addr"]]]
        alive = [addr for addr in cluster.servers
                 if httpx.get(f"http://{addr}/healthz", timeout=30).status_code == 200]
        stats = {addr: httpx.get(f"http://{addr}/stats", timeout=30).json() for addr in cluster.servers}
        outside = pacs.outside_root()
        log_tail = cluster.log_tail(4000)
    finally:
        cluster.stop()
        pacs.stop()
    if locust.returncode != 0 or not samples_path.exists():
        raise RuntimeError(f"locust exited {locust.returncode}:\n{locust.stderr[-3000:]}")
    viewer = [json.loads(line) for line in samples_path.read_text().splitlines() if line.strip()]
    frames = [s for s in viewer if s["type"] == "GET"]
    viewer_codes: dict[str, int] = {}
    for s in frames:
        if s["error"] is not None:
            key = f"{s['name']}: {s['error']}"[:160]
            viewer_codes[key] = viewer_codes.get(key, 0) + 1
    camera = [(s["t"], s["ms"] / 1e3) for s in frames if s["error"] is None and s["name"] == "camera"]

    replicas = {}
    for addr in cluster.servers:
        mine = [s for s in run.samples if s["replica"] == addr]
        service = lambda a, b: [s["service_rss_mb"] for s in mine if a <= s["t_s"] < b]  # noqa: E731
        first, last = service(WARMUP_S, WARMUP_S + 60), service(seconds - 60, float("inf"))
        total = [s["service_rss_mb"] + s["render_rss_mb"] for s in mine]
        replicas[addr] = {
            "holds_demo": nginx_chash("demo", cluster.servers) == addr,
            "service_rss_mb": {"first_minute_after_warmup": round(statistics.fmean(first or [0]), 1),
                               "last_minute": round(statistics.fmean(last or [0]), 1),
                               "max": max((s["service_rss_mb"] for s in mine), default=0)},
            "service_and_render_rss_mb": {"first_sample": total[0] if total else 0,
                                          "last_sample": total[-1] if total else 0, "max": max(total, default=0)},
            "gpu_bytes_max": max((s["gpu_bytes"] for s in mine), default=0),
            "evictions": (stats[addr].get("renderer") or {}).get("evictions"),
            "rss_within_margin": bool(first and last)
            and abs(statistics.fmean(last) - statistics.fmean(first)) <= RSS_MARGIN_MB,
        }
    errors = [f"viewer {k} x{n}" for k, n in viewer_codes.items()] + run.errors
    errors += [f"a loop still running after the end: {name}" for name in hung]
    fast = {"healthz_p99_s": _p99_s(run.timings["healthz"], WARMUP_S),
            "probe_frame_p99_s": _p99_s(run.timings["probe_frame"], WARMUP_S),
            "probe_record_p99_s": _p99_s(run.timings["probe_record"], WARMUP_S),
            "well_search_p99_s": _p99_s(run.timings["well_search"], WARMUP_S)}
    c = run.counts
    crit = {
        "no_errors": not errors,
        "every_race_one_volume": c["races_one_volume"] == c["uploads"] > 0,
        "retries_answered_with_first": c["retries_answered_with_first"] == c["retries"] == c["uploads"],
        "streams_ended_after_delete_elsewhere": c["streams_ended_in_time"] == c["streams_deleted_elsewhere"] > 0,
        "every_hostile_kind_answered": all(run.pacs_answers.get(k) for k in HOSTILE),
        "healthz_fast": fast["healthz_p99_s"] <= HEALTHZ_P99_S,
        "render_and_record_fast": max(fast["probe_frame_p99_s"], fast["probe_record_p99_s"]) <= PROBE_P99_S,
        "well_source_fast": fast["well_search_p99_s"] <= PROBE_P99_S,
        "pacs_paths_within_root": not outside,
        "no_replica_restarted": not restarted, "replicas_alive": len(alive) == len(cluster.servers),
        "service_rss_within_margin": all(r["rss_within_margin"] for r in replicas.values()),
        "gpu_bytes_within_budget": all(r["gpu_bytes_max"] <= BUDGET for r in replicas.values()),
    }
    span = max((t for t, _ in camera), default=seconds)
    return {
        "minutes": minutes, "viewers": users, "replicas": len(cluster.servers), "load_mode": LOAD_MODE,
        "gpu_memory_budget": BUDGET, "replica_settings": REPLICA_SETTINGS, "pacs_sources": SOURCES,
        "bounds_s": {"healthz_p99": HEALTHZ_P99_S, "probe_p99": PROBE_P99_S, "stream_end": STREAM_END_S,
                     "hang_margin": HANG_MARGIN_S, "pacs_timeout": PACS_TIMEOUT_S, "fetch_timeout": FETCH_TIMEOUT_S},
        "criteria": crit, "passed": all(crit.values()),
        "requests": {"viewer_frames": len(frames), "churn_probes_and_pacs": sum(run.codes.values())
                     + sum(sum(v.values()) for v in run.pacs_answers.values()),
                     "codes": run.codes, "viewer_failures": viewer_codes},
        "errors": errors[:40], "error_count": len(errors), **c,
        "stream_end_after_delete_s": run.stream_end_s,
        "series_frame_on_owner_after_s": run.series_on_owner_after_s,
        "pacs_answers": run.pacs_answers,
        "pacs_answer_time_s": {k: {"n": len(v), "p50": round(statistics.median(v), 2), "max": round(max(v), 2)}
                               for k, v in run.pacs_times.items()},
        "pacs_requests_outside_root": outside[:10],
        "latency_after_warmup": {k: _window(v, WARMUP_S) for k, v in run.timings.items()},
        "p99_s": {k: round(v, 3) for k, v in fast.items()},
        "camera_latency": {"first_two_minutes_after_warmup": _pct([s * 1e3 for t, s in camera
                                                                   if WARMUP_S <= t < WARMUP_S + 120]),
                           "last_two_minutes": _pct([s * 1e3 for t, s in camera if t >= span - 120])},
        "replica_memory": replicas, "restarted": restarted,
        "load_average_at_end": os.getloadavg(), "samples": run.samples,
        **({} if all(crit.values()) else {"cluster_log_tail": log_tail}),
    }
