"""Reliability and security, round 2 (issue 22), part A: the service's own door and readers.

Against the real server (`voxlight serve` in a subprocess; the tests' numpy renderer where
rendering is not the point, the real render process for its watch), you should see:

- row 1: a signed-in browser's cookie used from another port or scheme of the same host: 403,
  and its WebSocket closed with 1008; from the service's own origin it works;
- row 2: a malformed session cookie (5000 digits, a non-ASCII stamp or MAC) is no session: 401
  (never 500) on the API, `signed_in: false` on the public GET /session, 1008 on the socket;
- row 3: `Content-Length: 0` with `Transfer-Encoding: chunked`: 413 as soon as the bytes that
  arrive pass the limit, for POST render and the public POST /session;
- row 4: a 0.2 MB .nii.gz whose header claims 67 M voxels (limit 16 M): 413 before its data is
  inflated (the server's peak RSS does not grow by the 134 MB it would unpack to), and every
  reader refuses such a header before reading;
- row 5: VOXLIGHT_INGEST_TIMEOUT_S bounds reading a .nii.gz (413), and every reader checks it;
- row 6: NIfTI with scl_slope = scl_inter = 1e38, or infinite values: 400 at upload, not stored;
- row 13: kill -9 of the idle render process is noticed at once (/readyz 503 "restarting", a new
  process without any frame asking), and the next frame answers 200;
- row 16: a binary WebSocket message: `{"type": "error"}`, and the socket stays open;
- sign-out revokes the cookie on every replica sharing the data directory; POST /volumes
  without the key but with `Content-Length: 1e9` is answered 401 at once; a bad upload's error
  does not name the uploaded file.
"""

from __future__ import annotations

import gzip
import json
import os
import signal
import socket
import struct
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight.io import load_volume
from voxlight.io._common import OverLimit, ReadTimeout, time_limit, voxel_limit

KEY = "round-two-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
SMALL = {"width": 32, "height": 32, "mode": "diffuse"}
BODY_LIMIT = 65536
MAX_VOXELS = 16 << 20


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("round2")
    s = ServiceProcess(d / "data", d / "server.log", fake_renderer=True, api_key=KEY, idle_refine="false",
                       max_body_bytes=BODY_LIMIT, max_voxels=MAX_VOXELS).start()
    yield s
    s.stop()


def _ball_nifti(n: int = 16) -> bytes:
    import nibabel as nib

    x = np.linspace(-1, 1, n)
    ball = np.where(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2 < 0.5, 500, -1000)
    return nib.Nifti1Image(ball.astype(np.int16), np.eye(4)).to_bytes()


def _upload(c: httpx.Client, data: bytes, name: str = "ball.nii", **kw) -> httpx.Response:
    return c.post("/volumes", files={"file": (name, data)}, headers=kw.pop("headers", AUTH), **kw)


def _sign_in(c: httpx.Client) -> str:
    r = c.post("/session", json={"api_key": KEY})
    assert r.status_code == 200, r.text
    return r.cookies["voxlight_session"]


def _ws_url(server, path: str) -> str:
    return server.url.replace("http://", "ws://") + path


def _ws_close_code(server, path: str, headers: dict) -> int | None:
    """The close code the socket at `path` ends with (None: it answered a frame request with a frame)."""
    import websockets.sync.client as wsc
    from websockets.exceptions import ConnectionClosed

    with wsc.connect(_ws_url(server, path), additional_headers=headers, open_timeout=30) as ws:
        try:
            ws.send(json.dumps(SMALL))
            status = json.loads(ws.recv(timeout=30))
        except ConnectionClosed as exc:
            return exc.rcvd.code if exc.rcvd else -1
    assert status["type"] == "frame", status
    return None


# --- row 1: origins by scheme, host and port ------------------------------------------


def test_a_cookie_from_another_port_or_scheme_is_refused(server, client):
    cookie = _sign_in(client)
    own = f"http://127.0.0.1:{server.port}"
    others = ["http://127.0.0.1:9999", f"https://127.0.0.1:{server.port}", "https://127.0.0.1:4443",
              "http://127.0.0.1"]
    vid = _upload(client, _ball_nifti()).json()["id"]
    jar = {"Cookie": f"voxlight_session={cookie}"}
    for origin in others:
        r = client.delete(f"/volumes/{vid}", headers={**jar, "Origin": origin})
        assert r.status_code == 403 and "another site" in r.json()["detail"], (origin, r.status_code, r.text)
        r = _upload(client, _ball_nifti(), headers={**jar, "Origin": origin})
        assert r.status_code == 403, (origin, r.status_code)
        code = _ws_close_code(server, f"/volumes/{vid}/ws", {**jar, "Origin": origin})
        assert code == 1008, (origin, code)
    assert client.get(f"/volumes/{vid}", headers=jar).status_code == 200  # still there
    # the service's own origin may (its port, and a router's X-Forwarded-Host naming it)
    assert _ws_close_code(server, f"/volumes/{vid}/ws", {**jar, "Origin": own}) is None
    routed = {**jar, "Origin": "http://127.0.0.1:8080", "X-Forwarded-Host": "127.0.0.1:8080"}
    assert _upload(client, _ball_nifti(), headers=routed).status_code == 201
    assert client.delete(f"/volumes/{vid}", headers={**jar, "Origin": own}).status_code == 204


# --- row 2: malformed cookies ----------------------------------------------------------


MALFORMED = [b"1" * 5000 + b".x", b"\xb2\xb3.abc", b"9" * 11 + b"." + b"\xe9" * 64, b"..", b"1.",
             b"99999999999.0123456789abcdef0123456789abcdef." + b"0" * 64]


@pytest.mark.parametrize("value", MALFORMED, ids=["5000-digits", "latin1-digits", "non-ascii-mac", "dots",
                                                  "empty-mac", "forged"])
def test_a_malformed_session_cookie_is_no_session(server, client, value):
    jar = {"Cookie": b"voxlight_session=" + value}
    state = client.get("/session", headers=jar)
    assert state.status_code == 200 and state.json()["signed_in"] is False, state.text
    for path in ("/volumes", "/volumes/demo", "/stats", "/openapi.json"):
        r = client.get(path, headers=jar)
        assert r.status_code == 401, (path, r.status_code, r.text)
    assert client.delete("/volumes/demo", headers=jar).status_code == 401
    assert _ws_close_code(server, "/volumes/demo/ws", {"Cookie": value.decode("latin-1")}) == 1008
    assert client.get("/healthz").status_code == 200


# --- row 3: body limits on the bytes that arrive ---------------------------------------


def _raw_request(port: int, head: str, body_chunks, read_timeout: float = 10.0) -> tuple[int, bytes]:
    """Send `head` and then `body_chunks` as they are; the status and body of the answer (0: none
    within `read_timeout`, or the server hung up without one)."""
    with socket.create_connection(("127.0.0.1", port), timeout=read_timeout) as s:
        s.sendall(head.encode("latin-1"))
        try:
            for chunk in body_chunks:
                s.sendall(chunk)
        except (BrokenPipeError, ConnectionResetError):
            pass
        data = b""
        try:
            while b"\r\n\r\n" not in data or len(data) < data.index(b"\r\n\r\n") + 4 + _length(data):
                got = s.recv(65536)
                if not got:
                    break
                data += got
        except (socket.timeout, ConnectionResetError):
            pass
    if not data.startswith(b"HTTP/1.1 "):
        return 0, data
    return int(data[9:12]), data.partition(b"\r\n\r\n")[2]


def _length(data: bytes) -> int:
    for line in data.partition(b"\r\n\r\n")[0].split(b"\r\n"):
        if line.lower().startswith(b"content-length:"):
            return int(line.split(b":")[1])
    return 0


def _chunked(total: int, piece: int = 16384):
    """`total` bytes as chunks, without the closing chunk: a server waiting for all of it never answers."""
    sent = 0
    while sent < total:
        n = min(piece, total - sent)
        yield f"{n:x}\r\n".encode() + b"{" * n + b"\r\n"
        sent += n


@pytest.mark.parametrize("path", ["/volumes/demo/render", "/session"])
def test_content_length_zero_with_a_chunked_body_is_limited_by_what_arrives(server, path):
    head = (f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nAuthorization: Bearer {KEY}\r\n"
            "Content-Type: application/json\r\nContent-Length: 0\r\nTransfer-Encoding: chunked\r\n\r\n")
    t0 = time.monotonic()
    status, body = _raw_request(server.port, head, _chunked(BODY_LIMIT + 16384))
    assert status == 413 and b"exceeds the limit of 65536 bytes" in body, (status, body[:200])
    assert time.monotonic() - t0 < 5


# --- row 4: voxel limits from the header -----------------------------------------------


def _claiming_nifti_gz(path: Path, shape=(512, 512, 256)) -> Path:
    """A .nii.gz of zeros whose header claims `shape` (int16): a few hundred KB on disk."""
    import nibabel as nib

    hdr = nib.Nifti1Header()
    hdr.set_data_shape(shape)
    hdr.set_data_dtype(np.int16)
    hdr["vox_offset"] = 352
    with gzip.open(path, "wb", compresslevel=9) as f:
        f.write(hdr.binaryblock + b"\0" * 4)
        zeros = bytes(1 << 22)
        for _ in range(int(np.prod(shape)) * 2 // len(zeros)):
            f.write(zeros)
    return path


def _peak_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1])
    raise AssertionError("no VmHWM")


def test_a_header_over_the_voxel_limit_is_413_before_its_data_is_read(server, client, tmp_path):
    f = _claiming_nifti_gz(tmp_path / "big.nii.gz")
    assert f.stat().st_size < 1 << 20
    before = _peak_rss_kb(server.proc.pid)
    r = _upload(client, f.read_bytes(), "big.nii.gz")
    grown_mb = (_peak_rss_kb(server.proc.pid) - before) / 1024
    assert r.status_code == 413, r.text
    assert grown_mb < 64, f"peak RSS grew by {grown_mb:.0f} MB: the 134 MB of voxels were unpacked"
    assert f"the header gives {512 * 512 * 256} voxels" in r.json()["detail"] and str(MAX_VOXELS) in r.json()["detail"]


def _readers_files(tmp: Path, shape=(40, 30, 20)) -> dict[str, Path]:
    """One small volume in every reader's format (the header is all these tests need)."""
    import nibabel as nib
    import nrrd
    import SimpleITK as sitk

    from test_service import _dicom_series

    a = np.random.default_rng(1).integers(-1000, 2000, shape).astype(np.int16)  # [x, y, z]
    files = {}
    files["nifti"] = tmp / "v.nii.gz"
    nib.save(nib.Nifti1Image(a, np.eye(4)), files["nifti"])
    files["nrrd"] = tmp / "v.nrrd"
    nrrd.write(str(files["nrrd"]), a, {"encoding": "gzip"}, index_order="F")
    files["metaimage"] = tmp / "v.mha"
    sitk.WriteImage(sitk.GetImageFromArray(a.transpose(2, 1, 0).copy()), str(files["metaimage"]), useCompression=True)
    files["raw"] = tmp / "v.raw"
    a.transpose(2, 1, 0).tofile(files["raw"])
    (tmp / "v.json").write_text(json.dumps({"shape": list(shape), "dtype": "int16"}))
    _dicom_series(tmp / "dicom", a)
    files["dicom"] = tmp / "dicom"
    return files


def test_every_reader_checks_the_voxel_limit_before_reading(tmp_path):
    for fmt, path in _readers_files(tmp_path).items():
        assert load_volume(path).data.size == 40 * 30 * 20  # within a limit: read
        with voxel_limit(40 * 30 * 20 - 1), pytest.raises(OverLimit, match="voxels"):
            load_volume(path)
        print(fmt, "refused by its header")


# --- row 5: the ingest time limit, every format ----------------------------------------


def test_every_reader_checks_the_time_limit(tmp_path):
    for fmt, path in _readers_files(tmp_path).items():
        with time_limit(0.0), pytest.raises(ReadTimeout, match="longer than the limit"):
            load_volume(path)


def test_the_ingest_timeout_bounds_a_nifti_upload(tmp_path):
    f = _claiming_nifti_gz(tmp_path / "slow.nii.gz", shape=(256, 256, 256))  # 32 MB of voxels to inflate
    with ServiceProcess(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                        ingest_timeout_s=0.01) as s, httpx.Client(base_url=s.url, timeout=60) as c:
        r = c.post("/volumes", files={"file": ("slow.nii.gz", f.read_bytes())})
        assert r.status_code == 413 and "longer than the limit of 0.01 s" in r.json()["detail"], r.text
        assert [v["id"] for v in c.get("/volumes").json()] == ["demo"]


# --- row 6: values a volume may hold -------------------------------------------------


def _nifti(data: np.ndarray, slope=None, inter=None) -> bytes:
    import nibabel as nib

    img = nib.Nifti1Image(data, np.eye(4))
    if slope is not None:
        img.header.set_slope_inter(slope, inter)
    return img.to_bytes()


def test_values_no_image_holds_are_a_400_at_upload(client):
    ramp = np.arange(8 * 8 * 8, dtype=np.int16).reshape(8, 8, 8)
    with_inf = ramp.astype(np.float32)
    with_inf[0, 0, 0] = np.inf
    cases = {"scaled to 1e38": _nifti(ramp, 1e38, 1e38), "scaled to -1e20": _nifti(ramp, -1e17, 0.0),
             "infinite": _nifti(with_inf), "float 1e30": _nifti(ramp.astype(np.float32) * np.float32(1e30))}
    stored = len(client.get("/volumes", headers=AUTH).json())
    for what, data in cases.items():
        r = _upload(client, data, "scaled.nii")
        assert r.status_code == 400 and "voxel values" in r.json()["detail"], (what, r.status_code, r.text)
    assert len(client.get("/volumes", headers=AUTH).json()) == stored  # none of them stored
    ok = _upload(client, _nifti(ramp, 0.5, -1000.0), "scaled.nii")  # an ordinary scale still loads
    assert ok.status_code == 201 and ok.json()["range"] == [-1000.0, -1000.0 + 0.5 * 511], ok.text
    assert client.get(f"/volumes/{ok.json()['id']}/histogram", headers=AUTH).status_code == 200


# --- row 16: binary WebSocket messages -------------------------------------------------


def test_a_binary_websocket_message_is_an_error_message_and_the_socket_stays(server):
    import websockets.sync.client as wsc

    with wsc.connect(_ws_url(server, f"/volumes/demo/ws?api_key={KEY}"), open_timeout=30) as ws:
        ws.send(b"\x00\x01binary")
        msg = json.loads(ws.recv(timeout=10))
        assert msg["type"] == "error" and "binary" in msg["detail"], msg
        ws.send(json.dumps(SMALL))
        status = json.loads(ws.recv(timeout=30))
        assert status["type"] == "frame", status
        assert isinstance(ws.recv(timeout=30), bytes)


# --- not covered by the claims ---------------------------------------------------------


def test_sign_out_revokes_the_cookie_on_every_replica(server, client, tmp_path):
    twin = ServiceProcess(server.data_dir, tmp_path / "twin.log", fake_renderer=True, api_key=KEY,
                          idle_refine="false").start()  # a second replica on the same data directory
    try:
        cookie = _sign_in(client)
        jar = {"Cookie": f"voxlight_session={cookie}"}
        with httpx.Client(base_url=twin.url, timeout=60) as other:
            assert client.get("/volumes", headers=jar).status_code == 200
            assert other.get("/volumes", headers=jar).status_code == 200
            out = client.delete("/session", headers=jar)
            assert out.status_code == 204
            for c in (client, other):  # the replayed cookie
                assert c.get("/volumes", headers=jar).status_code == 401
                assert c.get("/session", headers=jar).json()["signed_in"] is False
            again = {"Cookie": f"voxlight_session={_sign_in(other)}"}  # a new sign-in works
            assert client.get("/volumes", headers=again).status_code == 200
    finally:
        twin.stop()


def test_an_upload_without_the_key_is_refused_before_its_body(server):
    head = (f"POST /volumes HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n"
            "Content-Type: multipart/form-data; boundary=x\r\nContent-Length: 1000000000\r\n\r\n")
    t0 = time.monotonic()
    status, body = _raw_request(server.port, head, [b"--x\r\n" + b"\0" * 1000], read_timeout=10)
    assert status == 401 and b"API key" in body, (status, body[:200])
    assert time.monotonic() - t0 < 3
    assert httpx.get(server.url + "/healthz").status_code == 200


def test_a_bad_upload_does_not_name_the_file(client):
    import zipfile
    from io import BytesIO

    name = "Doe^Jane_1970-01-01_12345"
    for filename, data in ((f"{name}.nii.gz", b"\x1f\x8b" + b"not gzip" * 40), (f"{name}.nii", b"\0" * 400),
                           (f"{name}.nrrd", b"NRRD0004\ntype: short\n"), (f"{name}.mha", b"NDims = 3\n")):
        r = _upload(client, data, filename)
        assert r.status_code in (400, 413, 415) and "Doe" not in r.text and "12345" not in r.text, (filename, r.text)
    buf = BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(f"{name}/{name}.nii", b"\0" * 400)
    r = _upload(client, buf.getvalue(), f"{name}.zip")
    assert r.status_code == 400 and "Doe" not in r.text and "12345" not in r.text, r.text


# --- row 13: the render process is watched ---------------------------------------------


@pytest.mark.http
def test_a_killed_idle_render_process_is_replaced_before_the_next_frame(tmp_path):
    s = ServiceProcess(tmp_path / "data", tmp_path / "server.log", idle_refine="false").start()
    try:
        with httpx.Client(base_url=s.url, timeout=120) as c:
            vid = c.post("/volumes", files={"file": ("b.nii", _ball_nifti(24))}).json()["id"]
            p = {**SMALL, "mode": "lao", "converge": "true"}
            before = c.get(f"/volumes/{vid}/render", params=p)
            assert before.status_code == 200
            pid = c.get("/stats").json()["renderer"]["render_pid"]
            os.kill(pid, signal.SIGKILL)  # idle: no frame is rendering
            seen, deadline = [], time.monotonic() + 60
            while time.monotonic() < deadline:
                r = c.get("/readyz")
                seen.append((r.status_code, r.json().get("detail", "")))
                if r.status_code == 200 and c.get("/stats").json()["renderer"].get("render_pid") not in (pid, None):
                    break
                time.sleep(0.02)
            else:
                raise AssertionError(f"no new render process within 60 s: {seen[-3:]}")
            assert any(code == 503 and "restarting" in detail and "killed by signal 9" in detail
                       for code, detail in seen), seen[:5]
            metrics = c.get("/metrics").text
            assert "voxlight_renderer_ready 1.0" in metrics
            assert 'voxlight_jobs_total{outcome="renderer_restarts"} 1.0' in metrics or \
                'voxlight_jobs{outcome="renderer_restarts"} 1.0' in metrics, metrics[-800:]
            after = c.get(f"/volumes/{vid}/render", params=p)  # the next frame: the new process's
            assert after.status_code == 200 and after.content == before.content
            assert c.get("/stats").json()["jobs"]["renderer_restarts"] == 1
    finally:
        s.stop()
