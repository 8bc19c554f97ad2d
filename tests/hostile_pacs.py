"""A hostile DICOMweb server on loopback (issue 22, rows 7-10): a fake PACS that trickles, floods,
holds and lies, for tests/test_reliability_round2_pacs.py and the soak's hostile sources
(bench/soak_cluster.py). Only the standard library and pydicom; it binds 127.0.0.1."""

from __future__ import annotations

import http.server
import json
import select
import socket
import threading
import time
from pathlib import Path

ROOT = "/dicom-web"
JSON = "application/dicom+json"
MULTIPART = 'multipart/related; type="application/dicom"; boundary=b'


class HostilePacs:
    """A DICOMweb server on 127.0.0.1 serving one small CT series, misbehaving as `mode` says:

    mode["metadata"]: "ok" | "trickle" (a byte every `trickle_s`, then the rest when it is let go)
                      | "flood" (`flood_bytes` of valid DICOM JSON, close-delimited) | "bad_uid" (one
                      instance's SOP Instance UID is a path)
    mode["qido"]:     "ok" | "hold" (no answer until the client hangs up or `hold_s` pass) | "trickle"
                      | "flood"
    mode["instance"]: "ok" | "trickle" | "flood" (`flood_bytes` of one part, close-delimited)
    `held_instances`: SOP Instance UIDs whose answer waits until `let_go` is set (or `hold_s` pass),
    so a fetch is caught with its other instances in.
    Metadata is served for any series UID (the same instances). `paths` lists every request's path;
    `held` is how many searches it holds now, `most_held` the most at once, `most_metadata` the most
    metadata answers under way at once; `hung_up` counts held searches whose client (voxlight) closed the connection, and
    `sent` the bytes each flood got out.
    """

    def __init__(self, series: dict) -> None:
        import pydicom

        self.mode = {"metadata": "ok", "qido": "ok", "instance": "ok"}
        self.trickle_s, self.hold_s, self.flood_bytes = 0.25, 30.0, 300 << 20
        self.paths: list[str] = []
        self.held = self.most_held = self.hung_up = 0
        self.metadata_now = self.most_metadata = 0
        self.sent: list[int] = []
        self.held_instances: set[str] = set()
        self.let_go = threading.Event()
        self.study, self.series = series["study"], series["series"]
        self.instances, self.metadata = {}, []
        for f in series["files"]:
            ds = pydicom.dcmread(str(f))
            self.instances[str(ds.SOPInstanceUID)] = Path(f).read_bytes()
            del ds.PixelData
            self.metadata.append(ds.to_json_dict())
        self._lock = threading.Lock()
        pacs = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                path = self.path.split("?")[0]
                with pacs._lock:
                    pacs.paths.append(path)
                if not path.startswith(ROOT + "/"):
                    return self._send(404, b"{}")
                if path.endswith("/metadata"):
                    return pacs._metadata(self)
                if "/instances/" in path:
                    sop = path.rsplit("/", 1)[1]
                    body = pacs.instances.get(sop)
                    if body is None:
                        return self._send(404, b"{}")
                    if sop in pacs.held_instances:
                        pacs.let_go.wait(pacs.hold_s)
                    part = (b"--b\r\nContent-Type: application/dicom\r\n\r\n" + body + b"\r\n--b--\r\n")
                    if pacs.mode["instance"] == "trickle":
                        return pacs._trickle(self, part, MULTIPART)
                    if pacs.mode["instance"] == "flood":
                        return pacs._flood(self, part[:part.index(b"\r\n\r\n") + 4], b"\0" * (1 << 20),
                                           b"\r\n--b--\r\n", MULTIPART)
                    return self._send(200, part, MULTIPART)
                return pacs._qido(self)

            def _send(self, code, body, ctype="application/dicom+json"):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.server.request_queue_size = 128
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}{ROOT}"
        threading.Thread(target=self.server.serve_forever, name="hostile-pacs", daemon=True).start()

    def hold_last(self, n: int) -> None:
        """Hold the answers of the series' last `n` instances (in the order of its files) until `let_go`."""
        self.held_instances = set(list(self.instances)[-n:])

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()

    # --- answers
    def _metadata(self, h) -> None:
        with self._lock:
            self.metadata_now += 1
            self.most_metadata = max(self.most_metadata, self.metadata_now)
        try:
            self._metadata_answer(h)
        finally:
            with self._lock:
                self.metadata_now -= 1

    def _metadata_answer(self, h) -> None:
        mode = self.mode["metadata"]
        meta = json.loads(json.dumps(self.metadata))
        if mode == "bad_uid":
            meta[1]["00080018"]["Value"] = ["../../../../admin/secret"]
        body = json.dumps(meta).encode()
        if mode == "trickle":
            return self._trickle(h, body)
        if mode == "flood":
            return self._flood_json(h, meta[0])
        h._send(200, body)

    def _qido(self, h) -> None:
        mode = self.mode["qido"]
        body = json.dumps([{"0020000D": {"vr": "UI", "Value": [self.study]},
                            "0020000E": {"vr": "UI", "Value": [self.series]},  # (a series search's answer)
                            "00080061": {"vr": "CS", "Value": ["CT"]}}]).encode()
        if mode == "hold":
            return self._hold(h)
        if mode == "trickle":
            return self._trickle(h, body)
        if mode == "flood":
            return self._flood_json(h, {"0020000D": {"vr": "UI", "Value": [self.study]}})
        h._send(200, body)

    def _open(self, h, ctype: str) -> None:
        """Status and headers of a close-delimited answer (no length: only its end says it is whole)."""
        h.close_connection = True
        h.send_response(200)
        h.send_header("Content-Type", ctype)
        h.send_header("Connection", "close")
        h.end_headers()

    def _trickle(self, h, body: bytes, ctype: str = JSON) -> None:
        self._open(h, ctype)
        try:
            for i in range(len(body)):
                h.wfile.write(body[i:i + 1])
                h.wfile.flush()
                if self.trickle_s:  # 0: let go, the rest at once
                    time.sleep(self.trickle_s)
        except OSError:
            pass  # voxlight gave up: what it should do

    def _flood_json(self, h, item: dict) -> None:
        pad = dict(item)
        pad["00091010"] = {"vr": "LO", "Value": ["x" * 60000]}  # a private tag: valid JSON, all padding
        one = json.dumps(pad).encode() + b","
        self._flood(h, b"[", one * max(1, (1 << 20) // len(one)), json.dumps(item).encode() + b"]", JSON)

    def _flood(self, h, first: bytes, chunk: bytes, last: bytes, ctype: str) -> None:
        self._open(h, ctype)
        sent = 0
        try:
            h.wfile.write(first)
            while sent < self.flood_bytes:
                h.wfile.write(chunk)
                sent += len(chunk)
            h.wfile.write(last)
        except OSError:
            pass
        with self._lock:
            self.sent.append(sent)

    def _hold(self, h) -> None:
        with self._lock:
            self.held += 1
            self.most_held = max(self.most_held, self.held)
        try:
            end = time.monotonic() + self.hold_s
            sock = h.connection
            while time.monotonic() < end:
                ready, _, _ = select.select([sock], [], [], 0.05)
                if ready and not sock.recv(1, socket.MSG_PEEK):  # EOF: the client closed the connection
                    with self._lock:
                        self.hung_up += 1
                    return
        finally:
            with self._lock:
                self.held -= 1
        h._send(200, b"[]")
