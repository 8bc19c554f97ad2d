"""Run `voxlight serve` as a subprocess on 127.0.0.1 and a free port, with
VOXLIGHT_* settings: the real server for the HTTP tests and the benchmarks
(bench/common.py imports it from here; it is not part of the installed package).
`LoggedProcess` is what it shares with the tests' Orthanc (tests/orthanc.py)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def terminate(proc: subprocess.Popen | None, grace: float = 20.0) -> None:
    """SIGTERM, then SIGKILL after `grace` seconds: a server started by a test or a benchmark."""
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


class LoggedProcess:
    """A server subprocess whose output goes to `log_path`, ready once a URL answers 200."""

    log_path: Path
    proc: subprocess.Popen | None = None
    _log = None

    def _spawn(self, cmd: list[str], **popen) -> None:
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, **popen)

    def _wait_ready(self, url: str, what: str, timeout: float, headers: dict | None = None,
                    poll: float = 0.2) -> None:
        import httpx

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"{what} exited ({self.proc.returncode}):\n{self.log_tail()}")
            try:
                if httpx.get(url, headers=headers, timeout=2).status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(poll)
        self.stop()
        raise RuntimeError(f"{what} did not become ready:\n{self.log_tail()}")

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self) -> None:
        terminate(self.proc)
        self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None


class ServiceProcess(LoggedProcess):
    """`voxlight serve` on 127.0.0.1, a free port and a data dir (a temporary one by default).

    `ready_path` is polled until it answers 200; `log_level` is the server's.  With
    `fake_renderer` it runs tests/fake_serve.py instead: the same server with the tests' numpy
    renderer, for the service's own behaviour where a GL context is not the point.
    """

    ready_path = "/readyz"
    log_level = "warning"

    def __init__(self, data_dir: Path | None = None, log_path: Path | None = None, *,
                 fake_renderer: bool = False, **settings) -> None:
        self._tmp = None
        self.fake_renderer = fake_renderer
        if data_dir is None:
            self._tmp = tempfile.mkdtemp(prefix="voxlight-bench-")
            data_dir = Path(self._tmp) / "data"
        self.data_dir = Path(data_dir)
        self.log_path = Path(log_path) if log_path else self.data_dir.parent / "server.log"
        self.settings = settings
        self.port = 0

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 120.0) -> "ServiceProcess":
        self.port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("VOXLIGHT_")}
        env["VOXLIGHT_LOG_LEVEL"] = self.log_level
        env.update({f"VOXLIGHT_{k.upper()}": str(v) for k, v in self.settings.items()})
        voxlight = Path(sys.executable).with_name("voxlight")
        if self.fake_renderer:
            cmd = [sys.executable, str(Path(__file__).with_name("fake_serve.py"))]
        else:
            cmd = ([str(voxlight)] if voxlight.exists() else [sys.executable, "-m", "voxlight.cli"]) + ["serve"]
        cmd += ["--host", "127.0.0.1", "--port", str(self.port), "--data-dir", str(self.data_dir)]
        self._spawn(cmd, env=env)
        self._wait_ready(self.url + self.ready_path, "server", timeout)
        return self

    def stop(self) -> None:
        super().stop()
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> "ServiceProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
