"""End-to-end HTTP latency of the service next to the in-process render+encode
time of the same frames: the service's own overhead.

    .venv/bin/python bench/http_latency.py [--quick] [--frames 5] [--converge-timeout 90] [--out NAME]

CT head (CT-Bone), 512x512 PNG (``--quick``: 256x256, fewer frames).  Three
measurements, each once in process (voxlight.gpu.renderer.Renderer.render +
voxlight.encode.encode_image, the request built by the service's own
``to_request`` so both sides do the same work) and once over HTTP (a real
``voxlight serve`` subprocess on 127.0.0.1, a keep-alive httpx client, one
session):

* ``camera``: camera-only frames (illumination converged first with
  ``converge=true``, then the azimuth varies) for diffuse, lao and scattering;
* ``light_change``: the first frame after a light change (steps=1) for global
  and scattering;
* ``time_to_converged``: from a light change to the illumination's convergence
  (``X-Refinement-Step`` - ``Averaged`` = ``Total`` - ``Averaged-Total``: each frame
  turns the camera, so its averaged passes start again and ``X-Converged`` would never come),
  requesting frames of the same session one after another (steps=1), capped by
  ``--converge-timeout`` seconds per run (a capped run reports the step reached).

The in-process part runs once before the server starts and once after it
has stopped (never at the same time: they would compete for the same CPU
cores); its figures are the medians over both passes' frames, so a drift in
the machine's speed between the passes shows and is shared out.  The HTTP
part runs twice (``--variants``): with the service's default settings
(``default``: idle refinement on, as a viewer sees it) and with
``VOXLIGHT_IDLE_REFINE=false`` (``no_idle_refine``: the bare request path).
Medians over ``--frames`` frames; ratio = HTTP / in-process; the median
Server-Timing figures split the HTTP time into queue/illumination/raycast/
readback/encode; ``cpu_contention`` says how much CPU other processes on the
shared machine took during each pass (read the timings against it).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import CT_HEAD, ServiceProcess, emit, machine  # noqa: E402

PRESET = "CT-Bone"
CAMERA_MODES = ("diffuse", "lao", "scattering")
LIGHT_MODES = ("global", "scattering")
CAMERA_LIGHT = (30.0, 20.0)  # light of the camera-only frames (converged once)


# --------------------------------------------------------------------------- server
Server = ServiceProcess


def upload(base_url: str, path: Path, timeout: float = 300.0) -> str:
    """POST /volumes; returns the new volume's id."""
    import httpx

    with open(path, "rb") as f:
        r = httpx.post(base_url + "/volumes", files={"file": (path.name, f)}, timeout=timeout)
    if r.status_code != 201:
        raise RuntimeError(f"upload failed: {r.status_code} {r.text[:500]}")
    return r.json()["id"]


def parse_server_timing(value: str) -> dict[str, float]:
    out = {}
    for part in value.split(","):
        name, _, dur = part.strip().partition(";dur=")
        if name and dur:
            try:
                out[name] = float(dur)
            except ValueError:
                pass
    return out


# --------------------------------------------------------------------------- CPU contention
def _busy_s() -> float:
    """CPU seconds the whole machine spent busy (all processes), from /proc/stat."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    idle = v[3] + (v[4] if len(v) > 4 else 0)
    return (sum(v[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _own_s(pids=()) -> float:
    import resource

    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            pass
    return total


class CpuMonitor:
    """How much of the machine's CPU other processes (other users of the shared
    cores) took while a phase ran: a number to read the timings against."""

    def __init__(self, pids=()) -> None:
        self.pids = list(pids)
        self.t, self.busy, self.own = time.perf_counter(), _busy_s(), _own_s(self.pids)

    def stop(self) -> dict:
        wall = time.perf_counter() - self.t
        busy, own = _busy_s() - self.busy, _own_s(self.pids) - self.own
        cpus = os.cpu_count() or 1
        return {"wall_s": round(wall, 1), "own_cpu_s": round(own, 1),
                "other_cpu_s": round(max(0.0, busy - own), 1),
                "other_cpu_fraction": round(max(0.0, busy - own) / (wall * cpus), 3) if wall > 0 else None}


def code_state() -> dict:
    """The commit the benchmark ran on and the tracked files changed in the working tree
    (several developers share it: a number measured on someone's half-done edit says so)."""
    root = Path(__file__).resolve().parents[1]

    def git(*a):
        try:
            return subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, timeout=10).stdout.rstrip("\n")
        except (OSError, subprocess.SubprocessError):
            return ""

    import voxlight

    changed = [line[3:] for line in git("status", "--porcelain", "--untracked-files=no").splitlines()]
    return {"commit": git("rev-parse", "--short", "HEAD").strip() or None, "modified_tracked_files": changed,
            "voxlight_imported_from": str(Path(voxlight.__file__).resolve().parent)}


# --------------------------------------------------------------------------- helpers
def med(xs) -> float | None:
    return round(statistics.median(xs), 2) if xs else None


def summary(xs) -> dict:
    return {"median_ms": med(xs), "min_ms": round(min(xs), 2), "max_ms": round(max(xs), 2), "runs": len(xs),
            "frames_ms": [round(x, 1) for x in xs]}


def params(mode: str, size: int, azimuth: float, light: tuple[float, float], **extra) -> dict:
    p = {"mode": mode, "preset": PRESET, "width": size, "height": size, "azimuth": azimuth,
         "elevation": 10.0, "light_azimuth": light[0], "light_elevation": light[1], "format": "png"}
    p.update(extra)
    return p


def light_for(phase: int, i: int) -> tuple[float, float]:
    """Distinct light directions per phase/frame, so no light-change frame is a cache hit."""
    return (round(60.0 + 97.0 * phase + 11.0 * i, 1), round(25.0 - 5.0 * (i % 3), 1))


# --------------------------------------------------------------------------- in process
class InProcess:
    def __init__(self, settings) -> None:
        from voxlight.encode import encode_image
        from voxlight.gpu.renderer import Renderer
        from voxlight.io import load_volume
        from voxlight.request import RefinePolicy
        from voxlight.service.schemas import RenderParams, to_request
        from voxlight.service.settings import renderer_config

        self._encode = encode_image
        self._params = RenderParams
        self._to_request = to_request
        self.settings = settings
        self._policy = RefinePolicy(step_ms=settings.frame_budget_ms)  # the service's step budget
        self.volume = load_volume(CT_HEAD)
        self.renderer = Renderer(renderer_config(settings))
        self.renderer.add_volume("head", self.volume)

    def frame(self, p: dict) -> tuple[float, object, dict]:
        """One frame as the render thread does it: (ms, refinement, timings)."""
        rp = self._params(**p)
        req = self._to_request(rp, self.volume, max_image_size=self.settings.max_image_size)
        t = time.perf_counter()
        frame = self.renderer.render("head", req, self._policy)
        t1 = time.perf_counter()
        self._encode(frame.rgba, rp.format, rp.quality)
        t2 = time.perf_counter()
        timings = dict(frame.timings_ms)
        timings["encode"] = (t2 - t1) * 1e3
        return (t2 - t) * 1e3, frame.refinement, timings

    def close(self) -> None:
        self.renderer.close()


# --------------------------------------------------------------------------- HTTP
class HTTP:
    def __init__(self, base_url: str, volume_id: str) -> None:
        import httpx

        self.client = httpx.Client(base_url=base_url, timeout=600)
        self.path = f"/volumes/{volume_id}/render"

    def frame(self, p: dict) -> tuple[float, object, dict]:
        from voxlight.request import RefinementState

        q = {k: (str(v).lower() if isinstance(v, bool) else v) for k, v in p.items()}
        t = time.perf_counter()
        r = self.client.get(self.path, params=q)
        body = r.content
        ms = (time.perf_counter() - t) * 1e3
        if r.status_code != 200:
            raise RuntimeError(f"GET {self.path} -> {r.status_code}: {r.text[:300]}")
        assert body
        ref = RefinementState(*(int(r.headers[f"x-refinement-{h}"]) for h in
                                ("step", "total", "averaged", "averaged-total")))
        return ms, ref, parse_server_timing(r.headers.get("server-timing", ""))

    def close(self) -> None:
        self.client.close()


# --------------------------------------------------------------------------- the measurements
def measure(side, size: int, frames: int, converge_runs: int, converge_timeout: float,
            session: str | None, log=print) -> dict:
    extra = {"session": session} if session else {}
    out: dict = {"camera": {}, "light_change": {}, "time_to_converged": {}}

    # (a) camera-only frames with converged illumination
    for mode in CAMERA_MODES:
        t = time.perf_counter()
        _, ref, _ = side.frame(params(mode, size, 0.0, CAMERA_LIGHT, converge=True, **extra))
        converge_ms = (time.perf_counter() - t) * 1e3
        for w in range(2):  # warm-up (programs, gradients)
            side.frame(params(mode, size, 3.0 + w, CAMERA_LIGHT, **extra))
        times, stages = [], []
        for i in range(frames):
            ms, ref, timings = side.frame(params(mode, size, 10.0 + 7.0 * i, CAMERA_LIGHT, **extra))
            times.append(ms)
            stages.append(timings)
        out["camera"][mode] = {**summary(times), "stages_median_ms": stage_medians(stages),
                               "converge_first_ms": round(converge_ms, 1),
                               "refinement": [ref.step, ref.total]}
        log(f"  camera {mode}: {out['camera'][mode]['median_ms']} ms")

    # (b) first frame after a light change (steps=1)
    for phase, mode in enumerate(LIGHT_MODES):
        side.frame(params(mode, size, 0.0, light_for(phase, -1), **extra))  # warm-up (programs)
        times, stages, refs = [], [], []
        for i in range(frames):
            ms, ref, timings = side.frame(params(mode, size, 20.0, light_for(phase, i), steps=1, **extra))
            times.append(ms)
            stages.append(timings)
            refs.append([ref.step, ref.total])
        out["light_change"][mode] = {**summary(times), "stages_median_ms": stage_medians(stages),
                                     "refinement_after_first": refs[-1]}
        log(f"  light change {mode}: {out['light_change'][mode]['median_ms']} ms")

    # (c) light change -> converged, one request after another
    for phase, mode in enumerate(LIGHT_MODES, start=len(LIGHT_MODES)):
        runs = []
        for i in range(converge_runs):
            light = light_for(phase, i)
            t = time.perf_counter()
            deadline = t + converge_timeout
            n, first_ms = 0, None
            while True:
                ms, ref, _ = side.frame(params(mode, size, 20.0 + n, light, steps=1, **extra))
                n += 1
                first_ms = ms if first_ms is None else first_ms
                # the light's convergence: the camera moves every frame, so each frame is a new
                # view whose averaged passes start again (gpu/accumulate.py)
                if ref.illumination_converged or time.perf_counter() > deadline:
                    break
            runs.append({"ms": round((time.perf_counter() - t) * 1e3, 1), "frames": n,
                         "converged": ref.illumination_converged, "step": ref.step, "total": ref.total,
                         "first_frame_ms": round(first_ms, 1)})
        conv = [r["ms"] for r in runs if r["converged"]]
        out["time_to_converged"][mode] = {
            "median_ms": med(conv), "all_converged": len(conv) == len(runs),
            "median_frames": med([r["frames"] for r in runs]), "runs": runs}
        log(f"  to converged {mode}: {runs}")
    return out


def pooled(before: dict, after: dict | None) -> dict:
    """In-process medians over the frames of both passes (before and after the server ran)."""
    if after is None:
        return before
    out: dict = {}
    for group, modes in before.items():
        out[group] = {}
        for mode, b in modes.items():
            a = after[group][mode]
            if group == "time_to_converged":
                runs = b["runs"] + a["runs"]
                conv = [r["ms"] for r in runs if r["converged"]]
                out[group][mode] = {"median_ms": med(conv), "all_converged": len(conv) == len(runs),
                                    "median_frames": med([r["frames"] for r in runs]), "runs": len(runs)}
            else:
                out[group][mode] = {"median_ms": med(b["frames_ms"] + a["frames_ms"]),
                                    "median_before_ms": b["median_ms"], "median_after_ms": a["median_ms"],
                                    "runs": b["runs"] + a["runs"]}
    return out


def stage_medians(stages: list[dict]) -> dict:
    keys = sorted({k for s in stages for k in s})
    return {k: med([s[k] for s in stages if k in s]) for k in keys}


def ratios(inproc: dict, http: dict) -> dict:
    out = {}
    for group in ("camera", "light_change", "time_to_converged"):
        for mode, h in http[group].items():
            a, b = inproc[group].get(mode, {}).get("median_ms"), h.get("median_ms")
            out[f"{group}.{mode}"] = {"in_process_ms": a, "http_ms": b,
                                      "http_over_in_process": round(b / a, 3) if a and b else None}
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="256x256, 3 frames, 1 convergence run, 30 s cap")
    p.add_argument("--size", type=int, default=None, help="image edge (default 512; --quick 256)")
    p.add_argument("--frames", type=int, default=None, help="frames per median (default 5; --quick 3)")
    p.add_argument("--converge-runs", type=int, default=None, help="light-change-to-converged runs (default 2)")
    p.add_argument("--converge-timeout", type=float, default=None,
                   help="cap in s of one light-change-to-converged run (default 60; --quick 30)")
    p.add_argument("--variants", default=None,
                   help="HTTP passes, comma-separated: default (service defaults), no_idle_refine (default both)")
    p.add_argument("--no-after", action="store_true", help="skip the in-process pass after the server")
    p.add_argument("--out", default=None, help="results name (default http_latency_cpu[_quick])")
    args = p.parse_args(argv)
    size = args.size or (256 if args.quick else 512)
    frames = args.frames or (3 if args.quick else 5)
    converge_runs = args.converge_runs or (1 if args.quick else 2)
    timeout = args.converge_timeout or (30.0 if args.quick else 60.0)
    name = args.out or ("http_latency_cpu_quick" if args.quick else "http_latency_cpu")

    from voxlight.service.settings import Settings

    settings = Settings()  # the service's defaults (frame budget, memory budget)
    log = lambda *a: print(*a, file=sys.stderr, flush=True)  # noqa: E731
    t_start = time.perf_counter()
    code_at_start = code_state()

    variants = {"default": {}, "no_idle_refine": {"idle_refine": "false"}}
    if args.variants:
        variants = {k: v for k, v in variants.items() if k in args.variants.split(",")}

    contention: dict = {}

    def in_process(label):
        log(f"in process ({label}) ...")
        ip = InProcess(settings)
        try:
            mon = CpuMonitor()
            m = measure(ip, size, frames, converge_runs, timeout, None, log)
            contention[f"in_process_{label.split()[0]}"] = mon.stop()
            return machine(ip.renderer.ctx), ip.renderer.illumination_voxels, m
        finally:
            ip.close()

    gl, illum_voxels, before = in_process("before the server")
    http, upload_ms = {}, {}
    for label, extra in variants.items():
        log(f"HTTP ({label}) ...")
        with Server(**extra) as server:
            t = time.perf_counter()
            vid = upload(server.url, CT_HEAD)
            upload_ms[label] = round((time.perf_counter() - t) * 1e3, 1)
            client = HTTP(server.url, vid)
            try:
                mon = CpuMonitor([server.proc.pid])
                http[label] = measure(client, size, frames, converge_runs, timeout, "bench-http-latency", log)
                contention[f"http_{label}"] = mon.stop()
            finally:
                client.close()
    after = None if args.no_after else in_process("after the server")[2]
    inproc = pooled(before, after)

    result = {
        "benchmark": "http_latency",
        "volume": "ct_head (CT-Bone)",
        "image": f"{size}x{size} png",
        "frames_per_median": frames,
        "converge_timeout_s": timeout,
        "machine": gl,
        "code": {"at_start": code_at_start, "at_end": code_state()},
        "illumination_voxels": illum_voxels,
        "service_settings": {"frame_budget_ms": settings.frame_budget_ms, "idle_refine": settings.idle_refine,
                             "idle_budget_ms": settings.idle_budget_ms, "queue_size": settings.queue_size},
        "upload_ms": upload_ms,
        "cpu_contention": contention,
        "ratios": {label: ratios(inproc, h) for label, h in http.items()},
        "in_process": inproc,
        "in_process_passes": {"before": before, "after": after},
        "http": http,
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    emit(result, name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
