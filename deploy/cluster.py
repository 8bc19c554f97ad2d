"""`make cluster`: several voxlight replicas on loopback ports sharing one data
directory, behind nginx running the same router configuration as the Kubernetes
router (deploy/router.conf.template, filled in by deploy/router.py).

It runs in the foreground and prints every process's output with its name;
Ctrl-C or SIGTERM stops everything.  A replica that exits is started again, as
Kubernetes would restart its pod, so failover and the return of a replica can
be watched.  Replica settings come from VOXLIGHT_* in the environment
(`VOXLIGHT_API_KEY=... make cluster`).  nginx starts only once every replica
answers /readyz, so the router never answers 502 for a cluster that is still
starting; then <state-dir>/cluster.json names the router's URL and each
replica's address and PID (the cluster test reads it).  The data directory is
the service's own (`$XDG_DATA_HOME/voxlight`, else ~/.local/share/voxlight:
outside the checkout, like every way of starting the service) unless
--data-dir names another.

    python deploy/cluster.py [--replicas 3] [--listen 127.0.0.1:8080] [--replica-ports 8001]
                             [--data-dir DIR] [--state-dir DIR]
                             [--image voxlight:cpu [--engine podman] [--run-arg=...]]

--replica-ports P: replica i listens on P+i (0: free ports).  --listen HOST:0
picks a free port for the router.  --image runs each replica as a container of
that image (host network and PID namespace, the data directory mounted at /data).
"""

from __future__ import annotations

import argparse
import ctypes
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import router  # noqa: E402  (deploy/router.py, beside this file)
from voxlight.service.settings import default_data_dir  # noqa: E402  (the one rule for where data lives)

READY_TIMEOUT_S = 180.0
STOP_TIMEOUT_S = 20.0
CONTAINER_UID = 10001  # the image's user (deploy/Dockerfile)
_PR_SET_PDEATHSIG = 1

# nginx's main configuration here; in Kubernetes the nginx image's own one
# includes the router configuration the same way (from conf.d, inside http{}).
NGINX_MAIN = """worker_processes 1;
pid {state}/nginx.pid;
error_log stderr notice;
events {{ worker_connections 1024; }}
http {{
    client_body_temp_path {state}/tmp/body;
    proxy_temp_path {state}/tmp/proxy;
    fastcgi_temp_path {state}/tmp/fastcgi;
    uwsgi_temp_path {state}/tmp/uwsgi;
    scgi_temp_path {state}/tmp/scgi;
    include {state}/router.conf;
}}
"""


class ClusterError(RuntimeError):
    pass


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:
    """Children end when this process ends, even by SIGKILL (Linux)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except Exception:  # noqa: BLE001 - not Linux: stopping relies on the signal handlers
        pass


def http_status(url: str, timeout: float = 2.0) -> int | None:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code
    except (OSError, ValueError):
        return None


@dataclass
class Child:
    name: str
    argv: list[str]
    env: dict[str, str]
    addr: str | None = None
    proc: subprocess.Popen | None = None
    started: float = 0.0
    backoff: float = 0.5  # doubled before each quick restart: 1 s, 2 s, ... 30 s
    restart_at: float | None = None
    output: list[str] = field(default_factory=list)  # the last lines, for error messages


class Cluster:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.data_dir = Path(args.data_dir).resolve()
        self._tmp = None
        if args.state_dir:
            self.state = Path(args.state_dir).resolve()
            self.state.mkdir(parents=True, exist_ok=True)
        else:
            self._tmp = tempfile.mkdtemp(prefix="voxlight-cluster-")
            self.state = Path(self._tmp)
        self.state.chmod(0o755)  # nginx's workers (nobody, when started as root) use tmp/ in it
        host, _, port = args.listen.rpartition(":")
        self.listen = f"{host or '127.0.0.1'}:{int(port) or free_port(host or '127.0.0.1')}"
        self.replicas: list[Child] = []
        self.router: Child | None = None
        self.stopping = False
        self._out_lock = threading.Lock()

    # --- output -----------------------------------------------------------
    def say(self, name: str, line: str) -> None:
        with self._out_lock:
            sys.stdout.write(f"{name:>7} | {line.rstrip()}\n")
            sys.stdout.flush()

    def _forward(self, child: Child, proc: subprocess.Popen) -> None:
        for raw in proc.stdout:
            line = raw.decode(errors="replace")
            child.output = (child.output + [line])[-40:]
            self.say(child.name, line)

    # --- processes --------------------------------------------------------
    def spawn(self, child: Child) -> None:
        proc = subprocess.Popen(child.argv, env=child.env, stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=_die_with_parent)
        child.proc, child.started, child.restart_at = proc, time.monotonic(), None
        threading.Thread(target=self._forward, args=(child, proc), daemon=True).start()

    def replica_child(self, i: int, port: int) -> Child:
        addr = f"127.0.0.1:{port}"
        env = dict(os.environ)
        env.setdefault("VOXLIGHT_TRUSTED_PROXIES", router.LOCAL_ROUTER_SOURCE)  # the router's address only
        a = self.args
        if a.image:
            settings = {k: v for k, v in env.items() if k.startswith("VOXLIGHT_")}
            settings.update(VOXLIGHT_HOST="127.0.0.1", VOXLIGHT_PORT=str(port), VOXLIGHT_DATA_DIR="/data")
            argv = [*shlex.split(a.engine), "run", "--rm", "--replace", "--name", f"voxlight-{port}",
                    "--network", "host", "--pid", "host", "-v", f"{self.data_dir}:/data",
                    *a.run_arg, *[f"--env={k}={v}" for k, v in sorted(settings.items())], a.image]
        else:
            exe = Path(sys.executable).with_name("voxlight")
            argv = [str(exe)] if exe.exists() else [sys.executable, "-m", "voxlight.cli"]
            argv += ["serve", "--host", "127.0.0.1", "--port", str(port), "--data-dir", str(self.data_dir)]
        return Child(f"r{i}", argv, env, addr=addr)

    def start(self) -> None:
        nginx = shutil.which("nginx") or shutil.which("nginx", path="/usr/sbin:/sbin")
        if nginx is None:
            raise ClusterError("nginx is not installed: run deploy/install-system-deps.sh --cluster")
        self.data_dir.mkdir(parents=True, exist_ok=True)
        if self.args.image and os.geteuid() == 0:
            os.chown(self.data_dir, CONTAINER_UID, CONTAINER_UID)
        base = self.args.replica_ports
        ports = [base + i if base else free_port() for i in range(self.args.replicas)]
        self.replicas = [self.replica_child(i, p) for i, p in enumerate(ports)]
        for r in self.replicas:
            self.spawn(r)

        (self.state / "tmp").mkdir(exist_ok=True)
        (self.state / "router.conf").write_text(
            router.local_config(self.listen, [r.addr for r in self.replicas]), encoding="utf-8")
        main_conf = self.state / "nginx.conf"
        main_conf.write_text(NGINX_MAIN.format(state=self.state), encoding="utf-8")
        base_argv = [nginx, "-p", str(self.state), "-c", str(main_conf), "-e", "stderr"]
        test = subprocess.run([*base_argv, "-t", "-q"], capture_output=True, text=True)
        if test.returncode != 0:
            raise ClusterError(f"nginx refuses the router configuration:\n{test.stderr}")
        deadline = time.monotonic() + READY_TIMEOUT_S
        pending = list(self.replicas)
        while pending:  # before the router listens: a client then meets a refused connection, not a 502
            for r in list(pending):
                if r.proc.poll() is not None:
                    raise ClusterError(f"replica {r.name} ({r.addr}) exited with {r.proc.returncode} "
                                       f"while starting:\n{''.join(r.output)}")
                if http_status(f"http://{r.addr}/readyz") == 200:
                    pending.remove(r)
            if time.monotonic() > deadline:
                raise ClusterError(f"replicas {[r.name for r in pending]} not ready in {READY_TIMEOUT_S:.0f} s")
            time.sleep(0.25)
        self.router = Child("router", [*base_argv, "-g", "daemon off;"], dict(os.environ))
        self.spawn(self.router)
        while http_status(f"http://{self.listen}/healthz") != 200:
            self._check_router()
            if time.monotonic() > deadline:
                raise ClusterError(f"the router on {self.listen} does not answer")
            time.sleep(0.1)
        self.write_state()
        self.say("cluster", f"ready: http://{self.listen}/ -> "
                 + ", ".join(f"{r.name} {r.addr}" for r in self.replicas)
                 + f" (data {self.data_dir}); Ctrl-C stops")

    def _check_router(self) -> None:
        if self.router is not None and self.router.proc.poll() is not None:
            raise ClusterError(f"nginx exited with {self.router.proc.returncode}:\n{''.join(self.router.output)}")

    def write_state(self) -> None:
        state = {"router": f"http://{self.listen}", "router_pid": self.router.proc.pid,
                 "data_dir": str(self.data_dir),
                 "replicas": [{"name": r.name, "addr": r.addr,
                               "pid": r.proc.pid if r.proc and r.proc.poll() is None else None}
                              for r in self.replicas]}
        tmp = self.state / "cluster.json.tmp"
        tmp.write_text(json.dumps(state, indent=1), encoding="utf-8")
        os.replace(tmp, self.state / "cluster.json")

    def supervise(self) -> None:
        """Until stopped: restart replicas that exit; nginx exiting ends the cluster."""
        while not self.stopping:
            self._check_router()
            now = time.monotonic()
            for r in self.replicas:
                if r.restart_at is None and r.proc.poll() is not None:
                    code = r.proc.returncode
                    how = f"signal {signal.Signals(-code).name}" if code < 0 else f"status {code}"
                    r.backoff = 1.0 if now - r.started > 30 else min(30.0, r.backoff * 2)
                    r.restart_at = now + r.backoff
                    self.say("cluster", f"{r.name} ({r.addr}) exited with {how}; starting it again in "
                             f"{r.backoff:.0f} s")
                    self.write_state()
                elif r.restart_at is not None and now >= r.restart_at:
                    self.spawn(r)
                    self.write_state()
            time.sleep(0.2)

    def stop(self) -> None:
        self.stopping = True
        procs = []
        if self.router is not None and self.router.proc is not None:
            procs.append((self.router.proc, signal.SIGQUIT))  # graceful: in-flight requests finish
        procs += [(r.proc, signal.SIGTERM) for r in self.replicas if r.proc is not None]
        for proc, sig in procs:
            if proc.poll() is None:
                try:
                    proc.send_signal(sig)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for proc, _ in procs:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)
        if self.args.image:
            for r in self.replicas:  # a container whose client was killed
                subprocess.run([*shlex.split(self.args.engine), "rm", "-f", "--ignore",
                                r.argv[r.argv.index("--name") + 1]], capture_output=True)
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="deploy/cluster.py", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--replicas", type=int, default=3)
    p.add_argument("--listen", default="127.0.0.1:8080", help="the router's address (port 0: a free one)")
    p.add_argument("--replica-ports", type=int, default=8001,
                   help="replica i listens on this port + i (0: free ports)")
    p.add_argument("--data-dir", type=Path, default=default_data_dir(),
                   help="the volume store all replicas share (default: the service's own, outside the checkout)")
    p.add_argument("--state-dir", help="nginx's files and cluster.json (default: a temporary folder)")
    p.add_argument("--image", help="run the replicas as containers of this image")
    p.add_argument("--engine", default="podman", help="container engine command (with --image)")
    p.add_argument("--run-arg", action="append", default=[],
                   help="extra argument of the engine's `run` (with --image; repeatable)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.replicas < 1:
        print("cluster: --replicas must be at least 1", file=sys.stderr)
        return 2
    cluster = Cluster(args)

    def on_signal(signum, frame):
        cluster.stopping = True
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    code = 0
    try:
        cluster.start()
        cluster.supervise()
    except KeyboardInterrupt:
        cluster.say("cluster", "stopping")
    except ClusterError as exc:
        cluster.say("cluster", f"error: {exc}")
        code = 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        cluster.stop()
    cluster.say("cluster", "stopped")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
