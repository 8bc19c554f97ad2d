"""Run `voxlight serve` as a subprocess on 127.0.0.1 and a free port, with
VOXLIGHT_* settings: the real server for the HTTP tests and the benchmarks
(bench/common.py imports it from here; it is not part of the installed package)."""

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


class ServiceProcess:
    """`voxlight serve` on 127.0.0.1, a free port and a data dir (a temporary one by default).

    `ready_path` is polled until it answers 200; `log_level` is the server's.
    """

    ready_path = "/readyz"
    log_level = "warning"

    def __init__(self, data_dir: Path | None = None, log_path: Path | None = None, **settings) -> None:
        self._tmp = None
        if data_dir is None:
            self._tmp = tempfile.mkdtemp(prefix="voxlight-bench-")
            data_dir = Path(self._tmp) / "data"
        self.data_dir = Path(data_dir)
        self.log_path = Path(log_path) if log_path else self.data_dir.parent / "server.log"
        self.settings = settings
        self.proc: subprocess.Popen | None = None
        self.port = 0
        self._log = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 120.0) -> "ServiceProcess":
        import httpx

        self.port = free_port()
        env = {k: v for k, v in os.environ.items() if not k.startswith("VOXLIGHT_")}
        env["VOXLIGHT_LOG_LEVEL"] = self.log_level
        env.update({f"VOXLIGHT_{k.upper()}": str(v) for k, v in self.settings.items()})
        voxlight = Path(sys.executable).with_name("voxlight")
        cmd = ([str(voxlight)] if voxlight.exists() else [sys.executable, "-m", "voxlight.cli"])
        cmd += ["serve", "--host", "127.0.0.1", "--port", str(self.port), "--data-dir", str(self.data_dir)]
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited ({self.proc.returncode}):\n{self.log_tail()}")
            try:
                if httpx.get(self.url + self.ready_path, timeout=2).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"server did not become ready:\n{self.log_tail()}")

    def log_tail(self, n: int = 3000) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n:]
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.proc = None
        if self._log is not None:
            self._log.close()
            self._log = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None

    def __enter__(self) -> "ServiceProcess":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
