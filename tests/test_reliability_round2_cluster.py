"""The cluster and its shared store under attack (issue 22, rows 11, 12, 14 and 15): the real
router (nginx, deploy/router.conf.template) and 3 real replicas of deploy/cluster.py sharing one
data directory, and a single server whose data directory fills up.

You should see: one client that names a new X-Forwarded-For address for each viewer socket held
to the per-client limit of 2, straight to a replica and through the router, while a second client
(another loopback address) gets its own 2 through the router; 6 concurrent uploads with one
Idempotency-Key through the router storing one volume; a stream on one replica ending within a
frame when the volume is deleted on another; and a full data directory answering 507 with a
message, with nothing half-written and the service serving on.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from pathlib import Path

import httpx
import numpy as np
import pytest

from test_cluster import HEADER, cluster, nginx_chash, phantom_nifti  # noqa: F401 (cluster: the fixture)
from test_service import Server, assert_problem

pytestmark = pytest.mark.http

BOUNDARY = b"--voxlightframe"


def upload(c: httpx.Client, path: Path, **headers) -> httpx.Response:
    with open(path, "rb") as f:
        return c.post("/volumes", files={"file": (path.name, f)}, headers=headers)


# --------------------------------------------------------------------------- row 11
def _held(sockets: ExitStack, url: str, n: int, source: str = "127.0.0.1", prefix: str = "10.0.0") -> int:
    """How many of `n` viewer sockets from `source`, each claiming another X-Forwarded-For address,
    the service keeps open (the others it closes with 1013: the stream limit); they stay open
    until `sockets` closes."""
    import websockets.sync.client as wsc
    from websockets.exceptions import ConnectionClosed

    host, port = url.split("//", 1)[1].split("/", 1)[0].rsplit(":", 1)
    held = 0
    for i in range(n):
        sock = socket.create_connection((host, int(port)), timeout=10, source_address=(source, 0))
        ws = sockets.enter_context(wsc.connect(url, sock=sock, open_timeout=10,
                                               additional_headers={"X-Forwarded-For": f"{prefix}.{i + 1}"}))
        try:
            ws.recv(timeout=0.5)
            raise AssertionError("the socket sent a message before it was asked anything")
        except TimeoutError:
            held += 1  # accepted and idle: it holds a slot
        except ConnectionClosed as exc:
            assert exc.rcvd is not None and exc.rcvd.code == 1013, exc
    return held


def test_a_client_cannot_name_its_own_address(cluster):
    with ExitStack() as sockets:
        held = _held(sockets, f"ws://{cluster.servers[0]}/volumes/demo/ws", 9)
        assert held == 2, f"{held} of 9 sockets with made-up X-Forwarded-For addresses held; limit 2"
    time.sleep(0.3)  # the replica has seen the closes
    routed = cluster.url.replace("http", "ws") + "/volumes/demo/ws"
    with ExitStack() as sockets:
        mine = _held(sockets, routed, 9)
        other = _held(sockets, routed, 3, source="127.0.0.3", prefix="10.9.9")  # another client: its own limit
        assert mine == 2, f"{mine} of 9 sockets through the router held; limit 2"
        assert other == 2, f"a second client got {other} sockets through the router; its limit is 2"


# --------------------------------------------------------------------------- row 12
def test_one_idempotency_key_is_one_volume_across_replicas(cluster, tmp_path):
    path = phantom_nifti(tmp_path / "same.nii.gz", seed=12)
    before = {d.name for d in Path(cluster.info["data_dir"]).iterdir() if not d.name.startswith(".")}
    barrier = threading.Barrier(6)

    def send(_):
        with httpx.Client(base_url=cluster.url, timeout=120) as c:
            barrier.wait()
            return upload(c, path, **{"Idempotency-Key": "round2-row12"})

    with ThreadPoolExecutor(6) as pool:
        answers = list(pool.map(send, range(6)))
    assert all(r.status_code == 201 for r in answers), [(r.status_code, r.text) for r in answers]
    ids = {r.json()["id"] for r in answers}
    replicas = {r.headers[HEADER] for r in answers}
    assert len(ids) == 1, f"{len(ids)} volumes from one Idempotency-Key (answered by {sorted(replicas)})"
    after = {d.name for d in Path(cluster.info["data_dir"]).iterdir() if not d.name.startswith(".")}
    assert after - before == ids


# --------------------------------------------------------------------------- row 14
def test_a_delete_on_one_replica_ends_a_stream_on_another(cluster, tmp_path):
    with httpx.Client(base_url=cluster.url, timeout=120) as c:
        r = upload(c, phantom_nifti(tmp_path / "streamed.nii.gz", seed=14))
        assert r.status_code == 201, r.text
    vid = r.json()["id"]
    owner = nginx_chash(vid, cluster.servers)
    elsewhere = next(s for s in cluster.servers if s != owner)
    frames: list[float] = []
    ended: list[float] = []

    def watch():
        params = {"mode": "scattering", "width": 64, "height": 64, "scatter_directions": 256}
        with httpx.Client(base_url=f"http://{owner}", timeout=120) as c, \
                c.stream("GET", f"/volumes/{vid}/stream", params=params) as s:
            assert s.status_code == 200, s.read()
            for chunk in s.iter_bytes():
                frames.extend(time.monotonic() for _ in range(chunk.count(BOUNDARY + b"\r\n")))
                if BOUNDARY + b"--" in chunk:
                    ended.append(time.monotonic())
                    return

    import websockets.sync.client as wsc
    from websockets.exceptions import ConnectionClosed

    t = threading.Thread(target=watch, daemon=True)
    with wsc.connect(f"ws://{owner}/volumes/{vid}/ws") as idle:  # a viewer socket on it, idle
        t.start()
        deadline = time.monotonic() + 60
        while len(frames) < 3:
            assert time.monotonic() < deadline and t.is_alive(), "the stream never got going"
            time.sleep(0.02)
        assert httpx.delete(f"http://{elsewhere}/volumes/{vid}", timeout=30).status_code == 204
        deleted_at = time.monotonic()  # frames count from the 204: while it travelled, ~3 frames of ~30 ms came
        t.join(30)
        assert ended, "the stream did not end"
        late = [f for f in frames if f > deleted_at]
        assert ended[0] - deleted_at < 2.0 and len(late) <= 2, \
            f"the stream ended {ended[0] - deleted_at:.1f} s after the delete elsewhere, {len(late)} frames later"
        with pytest.raises(ConnectionClosed) as closed:
            while True:
                message = idle.recv(timeout=max(0.1, deleted_at + 3.0 - time.monotonic()))
                assert "deleted" in json.loads(message)["detail"]
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 4410, closed.value


def test_a_delete_elsewhere_ends_a_stream_whose_next_frame_waits_behind_others(tmp_path, monkeypatch):
    """Row 14 under load (found by the cluster soak: a stream on the replica holding the demo, whose
    viewers kept its queue full, went on 54 s after the delete elsewhere): a stream's next frame
    waits until no client's own frame does, so asking the store only between frames saw the delete
    when the load paused. Two replicas sharing one data directory (the tests' renderer, 0.2 s a
    frame), three clients keeping the stream's replica busy: the stream ends within 2 s of the
    delete on the other one."""
    monkeypatch.setenv("FAKE_RENDER_DELAY_S", "0.2")
    data = tmp_path / "data"
    here = Server(data, tmp_path / "here.log", fake_renderer=True, idle_refine="false").start()
    there = Server(data, tmp_path / "there.log", fake_renderer=True, idle_refine="false").start()
    stop = threading.Event()

    def keep_busy():
        with httpx.Client(base_url=here.url, timeout=60) as c:
            while not stop.is_set():
                c.get("/volumes/demo/render", params={"width": 32, "height": 32, "session": f"busy-{time.monotonic()}"})

    try:
        with httpx.Client(base_url=here.url, timeout=60) as c:
            r = upload(c, _nifti(tmp_path / "streamed.nii.gz", (16, 16, 16), fill=300))
            assert r.status_code == 201, r.text
        vid = r.json()["id"]
        frames: list[float] = []
        ended: list[float] = []

        def watch():
            params = {"mode": "scattering", "width": 32, "height": 32, "scatter_directions": 256}
            with httpx.Client(base_url=here.url, timeout=60) as c, \
                    c.stream("GET", f"/volumes/{vid}/stream", params=params) as s:
                for chunk in s.iter_bytes():
                    frames.extend(time.monotonic() for _ in range(chunk.count(BOUNDARY + b"\r\n")))
                    if BOUNDARY + b"--" in chunk:
                        break
            ended.append(time.monotonic())

        t = threading.Thread(target=watch, daemon=True)
        t.start()
        deadline = time.monotonic() + 30
        while len(frames) < 2:
            assert time.monotonic() < deadline and t.is_alive(), "the stream never got going"
            time.sleep(0.02)
        busy = [threading.Thread(target=keep_busy, daemon=True) for _ in range(3)]
        for b in busy:
            b.start()
        time.sleep(1.0)  # the stream's next frame waits behind theirs
        deleted_at = time.monotonic()
        assert httpx.delete(f"{there.url}/volumes/{vid}", timeout=30).status_code == 204
        t.join(8)
        assert ended, "the stream went on 8 s after the delete on the other replica"
        assert ended[0] - deleted_at < 2.0, f"the stream ended {ended[0] - deleted_at:.1f} s after the delete"
    finally:
        stop.set()
        here.stop()
        there.stop()


# --------------------------------------------------------------------------- row 15
@pytest.fixture()
def small_disk(tmp_path):
    """A 6 MiB file system of its own (tmpfs; needs root) as a data directory."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mount)],
                                           capture_output=True).returncode != 0:
        if os.environ.get("CI") == "true":
            pytest.fail("cannot mount a small tmpfs in CI (the disk-full test needs root)")
        pytest.skip("mounting a small tmpfs needs root")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def _nifti(path: Path, shape, fill=None) -> Path:
    import nibabel as nib

    rng = np.random.default_rng(15)
    a = rng.integers(-1000, 2000, shape, dtype=np.int16) if fill is None else np.full(shape, fill, np.int16)
    nib.save(nib.Nifti1Image(a, np.eye(4)), str(path))
    return path


def test_a_full_data_directory_is_507_and_nothing_half_written(small_disk, tmp_path):
    data = small_disk / "data"
    srv = Server(data, tmp_path / "server.log", fake_renderer=True, idle_refine="false").start()
    try:
        with httpx.Client(base_url=srv.url, timeout=60) as c:
            used = shutil.disk_usage(small_disk).used
            cases = {  # too large to be received; received (7 KB) but too large to be stored (8 MiB of voxels)
                "receive": _nifti(tmp_path / "noise.nii", (128, 128, 200)),
                "store": _nifti(tmp_path / "flat.nii.gz", (128, 128, 256), fill=40),
            }
            for what, path in cases.items():
                r = upload(c, path, **{"Idempotency-Key": f"full-{what}"})
                assert_problem(r, 507, "data directory is full", f"no space to {what}", "nothing was stored")
                assert str(data) not in r.text
                assert [d.name for d in data.iterdir() if not d.name.startswith(".")] == [], what
                assert list((data / ".incoming").iterdir()) == [], f"{what}: a work space was left behind"
                assert not list((data / ".idempotency").glob("*.json")), f"{what}: a key names no volume"
                assert shutil.disk_usage(small_disk).used <= used + (64 << 10), what
                assert [v["id"] for v in c.get("/volumes").json()] == ["demo"]
            ok = upload(c, _nifti(tmp_path / "small.nii.gz", (16, 16, 16), fill=300))
            assert ok.status_code == 201, ok.text  # the service serves on
            assert c.get(f"/volumes/{ok.json()['id']}/render", params={"width": 32, "height": 32}).status_code == 200
    finally:
        srv.stop()


# --------------------------------------------------------------------------- the store's own races
def test_a_listing_while_a_fetched_series_is_written_keeps_it(tmp_path):
    """A DICOMweb series is served from memory, then written: a listing (GET /volumes rescans the
    directory) between its rename into place and its record's update must not take it for a
    deletion (found while testing row 14: the listing forgot the record, and the write, seeing it
    gone, removed the directory it had just stored)."""
    from voxlight.demo import demo_volume
    from voxlight.service.store import VolumeStore

    store = VolumeStore(tmp_path, max_voxels=1 << 24, max_extracted_bytes=1 << 24)
    store.load_all()
    rec = store.add_fetched("dw-a", demo_volume(24), name="n", dicomweb={"source": "s", "study": "1", "series": "2"})
    write = store._write_dir

    def write_then_list(*args):
        stored = write(*args)
        store.refresh()  # another request's listing, right after the rename
        return stored

    store._write_dir = write_then_list
    store.persist_fetched(rec)
    assert (tmp_path / "dw-a" / "volume.npy").is_file(), "the fetched series was removed as it was written"
    assert store.lookup("dw-a") is not None and not rec.removed.is_set()
