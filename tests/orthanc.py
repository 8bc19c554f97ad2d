"""A real Orthanc PACS with its DICOMweb plugin, for the tests and the benchmark.

`Orthanc(workdir).start()` runs Debian's `Orthanc` binary on 127.0.0.1 and a
free port, with its own JSON configuration, a storage directory under
`workdir` and the DICOMweb plugin found through `dpkg -L orthanc-dicomweb`;
`stop()` ends that process (by its pid).  With `verbose=True` Orthanc logs
every HTTP request it serves ("(http) GET /dicom-web/..."), which is how the
tests count what voxlight asked for.  A system Orthanc service, if the
package started one, is not touched: this one has its own port and files.
"""

from __future__ import annotations

import base64
import glob
import json
import re
import shutil
import socket
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx

from service_process import LoggedProcess, free_port

_REQUEST_LINE = re.compile(r"\(http\) (GET|POST|PUT|DELETE) (\S+)")


def orthanc_binary() -> str | None:
    for cand in (shutil.which("Orthanc"), "/usr/sbin/Orthanc", "/usr/bin/Orthanc"):
        if cand and Path(cand).is_file():
            return cand
    return None


def dicomweb_plugin() -> str | None:
    """The plugin's shared library, as the Debian package lists it (its path differs by release)."""
    try:
        out = subprocess.run(["dpkg", "-L", "orthanc-dicomweb"], capture_output=True, text=True,
                             timeout=20).stdout.split()
    except (OSError, subprocess.SubprocessError):
        out = []
    cands = [p for p in out if re.search(r"libOrthancDicomWeb\.so", p) and Path(p).is_file()]
    cands += glob.glob("/usr/share/orthanc/plugins/libOrthancDicomWeb.so*")
    cands += glob.glob("/usr/lib/orthanc/libOrthancDicomWeb.so*")
    plugins_dir = [p for p in cands if "/plugins/" in p]  # the packaged plugin folder entry first
    return (plugins_dir or cands or [None])[0]


class Orthanc(LoggedProcess):
    def __init__(self, workdir: Path, *, users: dict[str, str] | None = None, verbose: bool = True) -> None:
        self.workdir = Path(workdir)
        self.users = users
        self.verbose = verbose
        self.port = 0
        self.log_path = self.workdir / "orthanc.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def dicomweb(self) -> str:
        return self.url + "/dicom-web"

    def _auth(self) -> dict:
        if not self.users:
            return {}
        user, pw = next(iter(self.users.items()))
        return {"Authorization": "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()}

    def client(self, timeout: float = 60) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers=self._auth(), timeout=timeout)

    def config(self) -> dict:
        return {
            "Name": "voxlight-test", "StorageDirectory": str(self.workdir / "storage"),
            "IndexDirectory": str(self.workdir / "storage"), "HttpPort": self.port,
            "DicomServerEnabled": False, "DicomPort": free_port(), "RemoteAccessAllowed": False,
            "AuthenticationEnabled": bool(self.users), "RegisteredUsers": self.users or {},
            "Plugins": [self.plugin], "StorageCompression": False, "HttpCompressionEnabled": False,
            "DicomWeb": {"Enable": True, "Root": "/dicom-web/", "EnableWado": False,
                         "StudiesMetadata": "Full", "SeriesMetadata": "Full"},
        }

    def start(self, port: int | None = None, timeout: float = 60) -> "Orthanc":
        binary, self.plugin = orthanc_binary(), dicomweb_plugin()
        if binary is None or self.plugin is None:
            raise RuntimeError("Orthanc or its DICOMweb plugin is not installed "
                               "(apt-get install orthanc orthanc-dicomweb)")
        self.port = port or self.port or free_port()
        self.workdir.mkdir(parents=True, exist_ok=True)
        cfg = self.workdir / "orthanc.json"
        cfg.write_text(json.dumps(self.config(), indent=1))
        self._spawn([binary, *(["--verbose"] if self.verbose else []), str(cfg)], cwd=self.workdir)
        self._wait_ready(self.url + "/dicom-web/studies", "Orthanc", timeout, headers=self._auth(), poll=0.1)
        return self

    def kill(self) -> None:
        """Stop at once (SIGKILL): a PACS that goes away in the middle of a transfer."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)
        self.stop()

    def requests(self) -> list[tuple[str, str]]:
        """(method, path) of every HTTP request Orthanc has logged so far (verbose mode)."""
        text = self.log_path.read_text(errors="replace") if self.log_path.is_file() else ""
        return _REQUEST_LINE.findall(text)

    def upload(self, files, workers: int = 4) -> list[str]:
        """POST each DICOM file to /instances; returns Orthanc's instance ids."""
        def one(path):
            with self.client() as c:
                r = c.post("/instances", content=Path(path).read_bytes(),
                           headers={"Content-Type": "application/dicom"})
                r.raise_for_status()
                return r.json()["ID"]

        with ThreadPoolExecutor(workers) as pool:
            return list(pool.map(one, files))

    def __enter__(self) -> "Orthanc":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class FaultProxy:
    """An HTTP proxy in front of a PACS that can misbehave on purpose (in this process, on 127.0.0.1).

    `faults` (change it between requests) may hold:
      "delay": seconds to hold each instance answer (after the PACS answered),
      "status": {"metadata" | "instance" | "qido": code} answered instead of the PACS,
      "truncate": True -- instance bodies lose their closing multipart boundary (the HTTP
                  framing stays correct, so only the multipart parser can notice),
      "empty_qido": True -- searches answer an empty list (a PACS that hides the series).
    When the PACS cannot be reached the proxy drops the connection without an answer.
    `seen` lists (kind, path) of every request.
    """

    def __init__(self, upstream: str) -> None:
        import http.server
        import threading

        self.upstream = upstream.rstrip("/")
        self.faults: dict = {}
        self.seen: list[tuple[str, str]] = []
        proxy = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                kind = ("metadata" if self.path.split("?")[0].endswith("/metadata") else
                        "instance" if "/instances/" in self.path else "qido")
                proxy.seen.append((kind, self.path))
                code = proxy.faults.get("status", {}).get(kind)
                if code:
                    return self._send(code, b'{"error": "injected"}', "application/json")
                if kind == "qido" and proxy.faults.get("empty_qido"):
                    return self._send(200, b"[]", "application/dicom+json")
                headers = {k: v for k, v in self.headers.items() if k.lower() in ("accept", "authorization")}
                try:
                    r = httpx.get(proxy.upstream + self.path, headers=headers, timeout=30)
                except httpx.TransportError:
                    self.close_connection = True
                    self.connection.shutdown(socket.SHUT_RDWR)
                    return
                body = r.content
                if kind == "instance":
                    time.sleep(proxy.faults.get("delay", 0))
                    if proxy.faults.get("truncate") and body.rstrip().endswith(b"--"):
                        body = body[:body.rstrip().rfind(b"\r\n--")]
                self._send(r.status_code, body, r.headers.get("content-type", "application/octet-stream"))

            def _send(self, code, body, ctype):
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", ctype)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):
                    pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.server.daemon_threads = True
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, name="fault-proxy", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> "FaultProxy":
        self._thread.start()
        return self

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()
