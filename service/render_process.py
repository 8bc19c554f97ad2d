"""A renderer in a process of its own (the service's default, VOXLIGHT_RENDER_PROCESS).

moderngl keeps the GIL during GL calls, and on a software rasteriser a frame
is mostly such calls: with the GL context on a thread of the service's
process, its event loop could not answer anything (/healthz, a 503 for a full
queue) until the call returned (a 1024^2 frame: 1 s).  Shorter GIL sections
help only where the work can be cut (the ray caster is dispatched in bands),
not inside one illumination dispatch, a glFinish or a texture upload.  Here
the context lives in a child process: the render thread only waits on a pipe,
which releases the GIL, so the HTTP side keeps its time whatever the GPU does.
It also contains what a driver fault does to a process: a renderer that
crashes takes only the child with it (`RendererLost`), and the render thread
starts another.

`RendererProcess(target, config)` implements voxlight.renderer.Renderer:
every call is sent to the child (pickled: volumes once per renderer, a frame's
RGBA back) and answered in order.  `target` is "module:callable" making the
renderer from `config` in the child (spawned, so nothing of the service's
threads or sockets is inherited).  Plain Python: imports nothing of the GPU
code itself.
"""

from __future__ import annotations

import ctypes
import importlib
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import pickle
import threading

from ..renderer import RendererLost
from ..request import NO_POLICY, Frame, RefinePolicy, RenderRequest
from ..volume import Volume

_CALLS = ("add_volume", "remove_volume", "render", "refine_idle", "idle_pending", "stats", "close")


class RendererProcess:
    def __init__(self, target: str, config, start_timeout_s: float = 120.0) -> None:
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, target, config), name="voxlight-renderer",
                                 daemon=True)
        self._proc.start()
        child.close()
        self._closing = False
        if not self._conn.poll(start_timeout_s):
            self._kill()
            raise RendererLost(f"the render process did not start within {start_timeout_s:g} s")
        self.pid = self._answer()  # its pid, or the renderer's start-up error

    def _call(self, op: str, *args):
        try:
            self._conn.send((op, args))
        except OSError:
            self._lost()
        return self._answer()

    def _answer(self):
        try:
            ok, value = self._conn.recv()
        except (EOFError, OSError):
            self._lost()
        if ok:
            return value
        raise value

    def _lost(self):
        self._proc.join(1)
        raise RendererLost(f"the render process ended ({_ended(self._proc.exitcode)})") from None

    def add_volume(self, key: str, volume: Volume) -> None:
        self._call("add_volume", key, volume)

    def remove_volume(self, key: str) -> None:
        self._call("remove_volume", key)

    def render(self, key: str, request: RenderRequest, policy: RefinePolicy = NO_POLICY) -> Frame:
        return self._call("render", key, request, policy)

    def refine_idle(self, budget_ms: float) -> bool:
        return self._call("refine_idle", budget_ms)

    def idle_pending(self) -> bool:
        return self._call("idle_pending")

    def stats(self) -> dict:
        return {**self._call("stats"), "render_pid": self.pid}

    def watch(self, on_exit) -> None:
        """Call `on_exit(reason)`, from a thread of its own, as soon as the process ends other than
        by close(): an idle renderer killed (a driver fault, the OOM killer) is noticed at once,
        not by the next frame."""
        def wait() -> None:
            mp_connection.wait([self._proc.sentinel])
            if not self._closing:
                self._proc.join(1)
                on_exit(f"the render process ended ({_ended(self._proc.exitcode)})")

        threading.Thread(target=wait, name="voxlight-renderer-watch", daemon=True).start()

    def close(self) -> None:
        self._closing = True
        try:
            if self._proc.is_alive():
                self._call("close")
        except Exception:  # noqa: BLE001 - it is going anyway
            pass
        self._proc.join(10)
        self._kill()

    def _kill(self) -> None:
        self._closing = True
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(5)
        self._conn.close()


def _ended(code) -> str:
    if code is None:
        return "still running, but its pipe broke"
    return f"killed by signal {-code}" if code < 0 else f"exit code {code}"


def _portable(exc: BaseException) -> BaseException:
    """The exception as the parent can unpickle it (else a RuntimeError naming it)."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001
        return RuntimeError(f"{type(exc).__name__}: {exc}")


RENDER_NICENESS = 10
"""The child runs below the service's priority: on a software rasteriser its threads would
take every core, and the HTTP side must still answer at once (a 503, /healthz)."""


# Large allocations (llvmpipe's textures are malloc'd: the budget's evictions free tens of MB
# at a time) are given back to the system when freed.  glibc raises its mmap threshold after
# each such free, so later textures of a few MB came from the heap, and its fragments stayed:
# 10 min of TF changes at a full budget, +50 MB of RSS and rising with gpu_bytes flat; with a
# fixed threshold flat (RELIABILITY.md).  MALLOC_MMAP_THRESHOLD_ set by an operator wins.
MMAP_THRESHOLD_BYTES = 128 << 10
_M_MMAP_THRESHOLD = -3  # glibc's mallopt parameter


def release_large_frees() -> None:
    """Have glibc give large freed blocks back to the system (render process, and the service
    process while it reads PACS answers)."""
    if "MALLOC_MMAP_THRESHOLD_" in os.environ:
        return
    try:
        ctypes.CDLL(None).mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES)
    except (OSError, AttributeError):  # not glibc: its own allocator's rules
        pass


def _serve(conn, target: str, config) -> None:
    """The child: make the renderer, then answer calls until `close` or the pipe ends."""
    release_large_frees()
    try:
        os.nice(RENDER_NICENESS)
    except OSError:
        pass
    try:
        module, name = target.split(":")
        renderer = getattr(importlib.import_module(module), name)(config)
    except BaseException as exc:  # noqa: BLE001 - the parent reports it (no GL context ...)
        conn.send((False, _portable(exc)))
        return
    conn.send((True, os.getpid()))
    while True:
        try:
            op, args = conn.recv()
        except (EOFError, OSError):
            break
        try:
            value = getattr(renderer, op)(*args) if op in _CALLS else None
            conn.send((True, value))
        except BaseException as exc:  # noqa: BLE001 - answered to the caller
            conn.send((False, _portable(exc)))
        if op == "close":
            break
