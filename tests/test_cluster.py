"""`make cluster` end to end: deploy/cluster.py (the code path of `make cluster`)
with 3 real replicas on free loopback ports, one shared data directory, and
Debian's nginx running the router configuration that Kubernetes uses too.
`make test-containers` runs the same tests with the replicas in containers of
the CPU image (CLUSTER_TEST_ARGS passes --image and the engine to cluster.py).

You should see: two volumes uploaded through the router, each rendered on the
replica that nginx's consistent hash assigns its id (the same one for render,
POST render, stream, WebSocket and the record), the owner killed with SIGKILL
by the PID its /healthz gives, a GET in flight at that moment retried on the
next replica, a POST in flight answered with the router's JSON 502, the next
render on the next replica of the ring with the same image, the killed replica
started again and its volume routed back to it, a delete through the router
releasing the volume on a replica that had loaded it, and SIGTERM stopping
every process.
"""

from __future__ import annotations

import bisect
import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest

from imagecmp import assert_images_close

pytestmark = pytest.mark.http

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "deploy"))
import router  # noqa: E402  (deploy/router.py)

REPLICAS = 3
FRAME = {"mode": "lao", "converge": "true", "width": 128, "height": 128, "azimuth": 30, "elevation": 15}
# About a second of LAO on the 40³ phantom here: one renders while the other waits.
SLOW_FRAME = {"mode": "lao", "converge": True, "lao_directions": 256, "width": 128, "height": 128}
HEADER = "x-voxlight-replica"


def router_free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def nginx_chash(key: str, servers: list[str], dead: set[str] = frozenset()) -> str:
    """Which server nginx's `hash $key consistent` picks (ngx_http_upstream_hash_module.c):
    160 points per server at crc32(host \\0 port prev_hash), the first point >= crc32(key),
    then the next points while their server is out."""
    points = []
    for s in servers:
        host, _, port = s.rpartition(":")
        base, prev = host.encode() + b"\0" + port.encode(), 0
        for _ in range(160):
            prev = zlib.crc32(base + prev.to_bytes(4, "little"))
            points.append((prev, s))
    points.sort(key=lambda p: p[0])
    hashes = [p[0] for p in points]
    i = bisect.bisect_left(hashes, zlib.crc32(key.encode()))
    for k in range(21):
        server = points[(i + k) % len(points)][1]
        if server not in dead:
            return server
    raise AssertionError("nginx would fall back to round robin")


class Cluster:
    def __init__(self, tmp: Path, replicas: int = REPLICAS, env: dict | None = None) -> None:
        self.tmp = tmp
        self.replicas = int(replicas)
        self.env = dict(env or {})  # VOXLIGHT_* settings of every replica
        self.log_path = tmp / "cluster.log"
        self.proc: subprocess.Popen | None = None
        self.info: dict = {}
        self.listen = f"127.0.0.1:{router_free_port()}"
        self.startup_statuses: list[int | None] = []  # /healthz through the router while it started

    def start(self, timeout: float = 240.0) -> "Cluster":
        env = {k: v for k, v in os.environ.items() if not k.startswith("VOXLIGHT_")}
        env.update({"VOXLIGHT_IDLE_REFINE": "false", "VOXLIGHT_MAX_UPLOAD_BYTES": str(8 << 20), **self.env})
        cmd = [sys.executable, str(ROOT / "deploy" / "cluster.py"), "--replicas", str(self.replicas),
               "--listen", self.listen, "--replica-ports", "0",
               "--data-dir", str(self.tmp / "data"), "--state-dir", str(self.tmp / "state"),
               *shlex.split(os.environ.get("CLUSTER_TEST_ARGS", ""))]  # make test-containers: --image ...
        log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
        log.close()
        state = self.tmp / "state" / "cluster.json"
        deadline = time.monotonic() + timeout
        while not state.exists():
            if self.proc.poll() is not None:
                raise RuntimeError(f"cluster exited ({self.proc.returncode}):\n{self.log_tail()}")
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"cluster not ready in {timeout:.0f} s:\n{self.log_tail()}")
            try:
                self.startup_statuses.append(httpx.get(f"http://{self.listen}/healthz", timeout=1).status_code)
            except httpx.TransportError:
                self.startup_statuses.append(None)  # nobody listens yet
            time.sleep(0.1)
        self.info = json.loads(state.read_text())
        return self

    @property
    def url(self) -> str:
        return self.info["router"]

    @property
    def servers(self) -> list[str]:
        return [r["addr"] for r in self.info["replicas"]]

    def log_tail(self, n: int = 6000) -> str:
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else ""

    def stop(self) -> int | None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode if self.proc is not None else None


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if shutil.which("nginx") is None and not Path("/usr/sbin/nginx").exists():
        if os.environ.get("CI") == "true":
            pytest.fail("nginx is missing in CI (deploy/install-system-deps.sh --cluster installs it)")
        pytest.skip("nginx is not installed (deploy/install-system-deps.sh --cluster)")
    c = Cluster(tmp_path_factory.mktemp("cluster")).start()
    yield c
    c.stop()


def phantom_nifti(path: Path, seed: int) -> Path:
    """A 40³ CT-like ball with an off-centre dense core (each seed a different picture)."""
    import nibabel as nib

    rng = np.random.default_rng(seed)
    x, y, z = np.meshgrid(*(np.linspace(-1, 1, 40),) * 3, indexing="ij")
    c = rng.uniform(-0.3, 0.3, 3)
    a = np.full(x.shape, -1000, np.int16)
    a[x * x + y * y + z * z < 0.7] = 300
    a[(x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2 < 0.08] = 1500
    nib.save(nib.Nifti1Image(a, np.diag([1.5, 1.5, 1.5, 1.0])), str(path))
    return path


def decode(body: bytes, tmp: Path) -> np.ndarray:
    from voxlight.encode import read_image

    f = tmp / f"frame-{time.monotonic_ns()}.png"
    f.write_bytes(body)
    return read_image(str(f))


def render(c: httpx.Client, vid: str, **params) -> httpx.Response:
    r = c.get(f"/volumes/{vid}/render", params={**FRAME, **params})
    assert r.status_code == 200, (r.status_code, r.text)
    return r


def healthz(addr: str) -> dict | None:
    try:
        return httpx.get(f"http://{addr}/healthz", timeout=2).json()
    except httpx.HTTPError:
        return None


def test_volume_affinity_failover_and_return(cluster, tmp_path):
    servers = cluster.servers
    with httpx.Client(base_url=cluster.url, timeout=120) as c:
        # Uploads land on any replica; keep two volumes that the ring gives to different replicas.
        volumes: dict[str, str] = {}  # id -> predicted owner
        for seed in range(8):
            with open(phantom_nifti(tmp_path / f"v{seed}.nii.gz", seed), "rb") as f:
                r = c.post("/volumes", files={"file": (f"v{seed}.nii.gz", f)})
            assert r.status_code == 201, r.text
            assert r.headers[HEADER] in servers
            vid = r.json()["id"]
            owner = nginx_chash(vid, servers)
            if owner not in volumes.values():
                volumes[vid] = owner
            if len(volumes) == 2:
                break
        assert len(volumes) == 2, "eight uploads all hashed to one replica"

        # Affinity: every request for a volume reaches its owner, each frame the same picture.
        first: dict[str, np.ndarray] = {}
        for vid, owner in volumes.items():
            frames = []
            for _ in range(3):
                r = render(c, vid)
                assert r.headers[HEADER] == owner
                frames.append(decode(r.content, tmp_path))
            assert all(np.array_equal(frames[0], f) for f in frames[1:])
            first[vid] = frames[0]
        (a, owner_a), (b, owner_b) = volumes.items()
        assert owner_a != owner_b
        assert c.get(f"/volumes/{a}").headers[HEADER] == owner_a
        assert c.post(f"/volumes/{a}/render", json={"width": 32, "height": 32}).headers[HEADER] == owner_a
        with c.stream("GET", f"/volumes/{a}/stream", params={"mode": "diffuse", "width": 32, "height": 32}) as s:
            assert s.status_code == 200 and s.headers[HEADER] == owner_a
        import websockets.sync.client as wsc

        with wsc.connect(cluster.url.replace("http", "ws") + f"/volumes/{a}/ws") as ws:
            assert ws.response.headers[HEADER] == owner_a
            ws.send(json.dumps({"width": 32, "height": 32, "mode": "diffuse"}))
            assert json.loads(ws.recv(timeout=60))["type"] == "frame"

        # Kill the owner of `a` by the PID it reports, with a GET and a POST in flight.
        victim = healthz(owner_a)
        assert victim["replica"] == owner_a
        successor = nginx_chash(a, servers, dead={owner_a})
        in_flight: dict[str, httpx.Response] = {}

        def slow(method: str) -> None:
            with httpx.Client(base_url=cluster.url, timeout=120) as c2:
                if method == "GET":  # each a new LAO radius: no cached illumination to answer from
                    in_flight[method] = c2.get(f"/volumes/{a}/render", params={**SLOW_FRAME, "lao_radius_mm": 9})
                else:
                    in_flight[method] = c2.post(f"/volumes/{a}/render", json={**SLOW_FRAME, "lao_radius_mm": 11})

        threads = [threading.Thread(target=slow, args=(m,)) for m in ("GET", "POST")]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 30  # both reach the owner: one renders, the other waits
        while httpx.get(f"http://{owner_a}/readyz", timeout=5).json()["queue_depth"] < 1:
            assert time.monotonic() < deadline, "the slow frames never queued up on the owner"
            time.sleep(0.02)
        os.kill(victim["pid"], signal.SIGKILL)
        for t in threads:
            t.join(120)
        get, post = in_flight["GET"], in_flight["POST"]
        assert get.status_code == 200 and get.headers[HEADER] == successor  # retried: GET is idempotent
        assert post.status_code == 502 and post.headers["content-type"] == "application/json", post.status_code
        assert "replica" in post.json()["detail"]  # the one request that was lost, said so in JSON

        # The next render of `a` succeeds on the next replica of the ring, which loads it from the store.
        r = render(c, a)
        assert r.headers[HEADER] == successor
        assert_images_close("cluster-failover", first[a], decode(r.content, tmp_path))
        assert render(c, b).headers[HEADER] == (owner_b if owner_b != owner_a else successor)

        # The cluster starts the killed replica again; after the router's fail_timeout, `a` returns to it.
        deadline = time.monotonic() + 120
        while True:
            h = healthz(owner_a)
            if h is not None and h["pid"] != victim["pid"]:
                break
            assert time.monotonic() < deadline, cluster.log_tail()
            time.sleep(0.5)
        deadline = time.monotonic() + router.FAIL_TIMEOUT_S + 30
        while render(c, a).headers[HEADER] != owner_a:
            assert time.monotonic() < deadline, "the volume did not return to its restarted replica"
            time.sleep(0.5)
        assert_images_close("cluster-return", first[a], decode(render(c, a).content, tmp_path))

        # A delete through the router reaches the owner; the replica that had loaded the
        # volume during the failover releases it on its next touch of that id.
        stats = httpx.get(f"http://{successor}/stats", timeout=10).json()["renderer"]
        d = c.delete(f"/volumes/{a}")
        assert d.status_code == 204 and d.headers[HEADER] == owner_a
        gone = httpx.get(f"http://{successor}/volumes/{a}", timeout=10)
        assert gone.status_code == 404 and "unknown volume" in gone.json()["detail"]
        deadline = time.monotonic() + 10
        while httpx.get(f"http://{successor}/stats", timeout=10).json()["renderer"]["volumes"] >= stats["volumes"]:
            assert time.monotonic() < deadline, "the deleted volume stayed on the GPU of another replica"
            time.sleep(0.2)
        assert c.get(f"/volumes/{a}/render", params=FRAME).status_code == 404
        assert render(c, b).status_code == 200


def test_the_router_accepts_traffic_only_once_every_replica_is_ready(cluster):
    """nginx starts after every replica answers /readyz: while the cluster starts, a client finds
    nobody listening (it used to get the router's 502 for the seconds the replicas took)."""
    seen = cluster.startup_statuses
    assert seen and set(seen) <= {None, 200}, sorted(set(seen), key=str)


def test_make_cluster_keeps_its_data_outside_the_checkout(monkeypatch, tmp_path):
    import cluster as cluster_script  # deploy/cluster.py

    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    assert cluster_script.build_parser().parse_args([]).data_dir == tmp_path / "xdg" / "voxlight"
    monkeypatch.delenv("XDG_DATA_HOME")
    default = cluster_script.build_parser().parse_args([]).data_dir
    assert default == Path.home() / ".local" / "share" / "voxlight" and ROOT not in default.parents
    assert "$(if $(CLUSTER_DATA),--data-dir $(CLUSTER_DATA))" in (ROOT / "Makefile").read_text()  # only when given


def test_router_errors_are_json(cluster):
    log_start = cluster.log_path.stat().st_size
    with httpx.Client(base_url=cluster.url, timeout=60) as c:
        r = c.get("/volumes/no-such-volume/render", params=FRAME)
        assert r.status_code == 404 and r.headers[HEADER] in cluster.servers
        assert "unknown volume" in r.json()["detail"]
        big = c.post("/volumes", files={"file": ("big.nii", b"\0" * (9 << 20))})
        assert big.status_code == 413 and "limit of 8388608 bytes" in big.json()["detail"]  # refused by nginx
        # Refused before the replica read the body: the answer still arrives whole (it reads
        # the rest first), so nginx neither answers 502 nor takes the replica out of the ring.
        for _ in range(8):
            r = c.post("/volumes", content=b"\0" * (4 << 20), headers={"Content-Type": "text/plain"})
            assert r.status_code == 415 and "multipart" in r.json()["detail"]
    assert "temporarily disabled" not in cluster.log_path.read_text(errors="replace")[log_start:]


def test_router_log_has_no_dicomweb_uids(cluster):
    uid = "1.2.826.0.1.3680043.8.498.4242"
    with httpx.Client(base_url=cluster.url, timeout=60) as c:  # no sources configured here: 404 JSON
        r = c.get(f"/dicomweb/pacs/studies/{uid}/series")
        assert r.status_code == 404 and "unknown DICOMweb source" in r.json()["detail"]
    deadline = time.monotonic() + 10
    while "/dicomweb/pacs/studies/***" not in cluster.log_path.read_text(errors="replace"):
        assert time.monotonic() < deadline, cluster.log_tail()
        time.sleep(0.1)
    assert uid not in cluster.log_path.read_text(errors="replace")


def test_sigterm_stops_everything(cluster):
    pids = [h["pid"] for h in map(healthz, cluster.servers) if h] + [cluster.info["router_pid"]]
    assert len(pids) == REPLICAS + 1
    assert cluster.stop() == 0
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert "stopped" in cluster.log_tail(300)


def test_failover_answers_from_the_stored_illumination(tmp_path):
    """The replica that takes over a dead one's volume answers its first frame converged from the
    illumination states the dead one stored in the shared data directory (issue 24), with the
    same picture and no refinement step."""
    if shutil.which("nginx") is None and not Path("/usr/sbin/nginx").exists():
        pytest.skip("nginx is not installed (deploy/install-system-deps.sh --cluster)")
    frame = {"mode": "lao", "width": 64, "height": 64, "lao_directions": 16, "azimuth": 30}
    c2 = Cluster(tmp_path, replicas=2, env={"VOXLIGHT_IDLE_REFINE": "true", "VOXLIGHT_AVERAGED_FRAMES": "1"})
    c2.start()
    try:
        with httpx.Client(base_url=c2.url, timeout=120) as c:
            with open(phantom_nifti(tmp_path / "f.nii.gz", 3), "rb") as f:
                vid = c.post("/volumes", files={"file": ("f.nii.gz", f)}).json()["id"]
            cold = c.get(f"/volumes/{vid}/render", params={**frame, "converge": "true"})
            assert cold.status_code == 200 and cold.headers["x-converged"] == "true"
            owner = cold.headers[HEADER]
            states = tmp_path / "data" / ".illumination" / vid
            deadline = time.monotonic() + 60
            while not list(states.glob("*.npz")) and time.monotonic() < deadline:  # written from idle time
                time.sleep(0.2)
            assert list(states.glob("*.npz")), "the owner stored the converged LAO"
            os.kill(healthz(owner)["pid"], signal.SIGKILL)
            warm = c.get(f"/volumes/{vid}/render", params={**frame, "steps": 0})  # no refinement allowed
            assert warm.status_code == 200 and warm.headers[HEADER] != owner
            assert warm.headers["x-converged"] == "true", dict(warm.headers)
            assert np.array_equal(decode(warm.content, tmp_path), decode(cold.content, tmp_path))
    finally:
        c2.stop()
