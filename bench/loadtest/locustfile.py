"""Locust scenario: web viewers orbiting a volume on a voxlight service.

    locust -f bench/loadtest/locustfile.py --headless -u 4 -r 4 -t 30s --host http://127.0.0.1:PORT

(`bench/loadtest/run.py` starts a server, uploads the CT head and runs this
for several user counts.)  Only 127.0.0.1 / localhost hosts are accepted.

Each simulated viewer has its own ``session`` and, one request after another
(think time ``LOADTEST_WAIT`` s, default 0..0.1), orbits the volume: the
azimuth grows by a few degrees per request.  Per request, by chance:

* 1 in 30 (``LOADTEST_P_PRESET``) changes the preset   -> name ``preset_change``
* 1 in 10 (``LOADTEST_P_LIGHT``) moves the light        -> name ``light_change``
* otherwise a camera-only drag frame, 256x256 JPEG       -> name ``camera``
  and every 8th camera request (``LOADTEST_STILL_EVERY``) a 512x512 PNG
  still                                                  -> name ``camera_still``

Drag frames use the viewer page's interaction settings (JPEG quality 70, half
the samples per voxel, ``interactive=true``, ``steps=LOADTEST_DRAG_STEPS``,
default 0: no refinement while the camera is dragged), as the viewer page does
(a busy service may render them with fewer rays, ``X-Voxlight-Degraded``,
recorded per sample as ``lowered``: the edge they were rendered at); stills,
light and preset changes (and the first frame) carry ``steps=LOADTEST_STEPS``
(default 1), so refinement advances with them and with the service's idle
refinement.  After each change
(and the user's first frame) the time until a response says
the illumination's convergence (``X-Refinement-Step`` - ``Averaged`` =
``Total`` - ``Averaged-Total``; the viewers orbit, so each frame is a new view whose
averaged passes start again and ``X-Converged`` never comes) is recorded as a custom entry of request type
``CONVERGE`` named ``after_light_change`` / ``after_preset_change`` /
``after_start`` (changes that overlap, say a light move while the preset
change before it is still refining, each get their own time to the same
converged frame); a change still unconverged when the test stops records the
time it waited as ``CONVERGE_PENDING``.

Status accounting: a 503 (the service's designed back-pressure: a full render
queue) is a failure renamed ``503:<name>`` so it neither hides in nor skews
the latency of the frames, and the user waits its ``Retry-After`` (at most
``LOADTEST_RETRY_AFTER_CAP`` s, default 5; 0: retry at once) before the next
request; a 409 (superseded; should not happen with one
request in flight per session) is ``409:<name>``; any other non-200 is a
failure under its own name.

Environment: ``LOADTEST_VOLUME`` (volume id, default ``demo``), ``LOADTEST_MODE``
(default ``lao_diffuse``), ``LOADTEST_PRESETS`` (comma-separated; default
depends on the volume), ``LOADTEST_SAMPLES`` (a JSONL file: every request's
name, type, time and status, written when the test stops, for exact
percentiles), ``LOADTEST_SEED``, ``LOADTEST_FIT`` (``volume``: the framing before issue 9's ``fit=visible``
default, for comparisons with runs before it).
"""

from __future__ import annotations

import itertools
import json
import os
import random
import re
import time
from urllib.parse import urlparse

from locust import HttpUser, between, events, task
from locust.exception import StopUser

VOLUME = os.environ.get("LOADTEST_VOLUME", "demo")
MODE = os.environ.get("LOADTEST_MODE", "lao_diffuse")
STEPS = int(os.environ.get("LOADTEST_STEPS", "1"))
DRAG_STEPS = int(os.environ.get("LOADTEST_DRAG_STEPS", "0"))
P_LIGHT = float(os.environ.get("LOADTEST_P_LIGHT", str(1 / 10)))
P_PRESET = float(os.environ.get("LOADTEST_P_PRESET", str(1 / 30)))
STILL_EVERY = int(os.environ.get("LOADTEST_STILL_EVERY", "8"))
DRAG_SIZE = int(os.environ.get("LOADTEST_DRAG_SIZE", "256"))
STILL_SIZE = int(os.environ.get("LOADTEST_STILL_SIZE", "512"))
WAIT = tuple(float(x) for x in os.environ.get("LOADTEST_WAIT", "0,0.1").split(","))
_default_presets = "CT-Bone,CT-Soft-Tissue,CT-Muscle,CT-AAA"
PRESETS = [p for p in os.environ.get("LOADTEST_PRESETS", _default_presets).split(",") if p]
SAMPLES_PATH = os.environ.get("LOADTEST_SAMPLES")
RETRY_AFTER_CAP = float(os.environ.get("LOADTEST_RETRY_AFTER_CAP", "5"))  # 0: retry at once
FIT = os.environ.get("LOADTEST_FIT")  # what zoom 1 frames (visible / volume); unset: the service's default
_rng = random.Random(int(os.environ.get("LOADTEST_SEED", "1")))
_user_ids = itertools.count(1)

_samples: list[dict] = []
_t0 = time.time()


@events.request.add_listener
def _record(request_type, name, response_time, response_length, exception=None, response=None, **kw):
    degraded = response.headers.get("x-voxlight-degraded") if response is not None else None
    lowered = re.search(r"rendered at (\d+)x", degraded or "")
    timing = response.headers.get("server-timing", "") if response is not None else ""
    _samples.append({"t": round(time.time() - _t0, 3), "type": request_type, "name": name,
                     "ms": round(float(response_time), 2), "bytes": response_length,
                     "lowered": int(lowered.group(1)) if lowered else None,
                     "server_ms": {k: float(v) for k, v in re.findall(r"(\w+);dur=([\d.]+)", timing)},
                     "error": None if exception is None else f"{type(exception).__name__}: {exception}"[:200]})


@events.test_start.add_listener
def _check_host(environment, **kw):
    host = urlparse(environment.host or "").hostname
    if host not in ("127.0.0.1", "localhost"):
        import logging

        logging.getLogger("loadtest").error("this scenario only targets 127.0.0.1 (got host %r); quitting",
                                            environment.host)
        if environment.runner is not None:
            environment.runner.quit()


@events.quitting.add_listener
def _write_samples(environment, **kw):
    if SAMPLES_PATH:
        with open(SAMPLES_PATH, "w") as f:
            for s in _samples:
                f.write(json.dumps(s) + "\n")


def light_converged(headers) -> bool:
    """Whether a frame's illumination has converged (voxlight.request.RefinementState
    illumination_converged, from its X-Refinement-* headers)."""
    step, total, averaged, averaged_total = (int(headers.get(f"x-refinement-{h}", 0)) for h in
                                             ("step", "total", "averaged", "averaged-total"))
    return step - averaged >= total - averaged_total


class Viewer(HttpUser):
    """One web viewer: orbit, sometimes move the light, rarely switch preset."""

    _think = between(*WAIT)

    def wait_time(self) -> float:
        """Think time, or the Retry-After of a 503 (as a well-behaved client does)."""
        backoff, self.backoff = getattr(self, "backoff", 0.0), 0.0
        return max(backoff, self._think())

    def on_start(self) -> None:
        host = urlparse(self.host or "").hostname
        if host not in ("127.0.0.1", "localhost"):
            raise StopUser()
        n = next(_user_ids)
        self.rng = random.Random(_rng.random())
        self.session = f"lt-{n}-{os.getpid()}"
        self.azimuth = self.rng.uniform(0, 360)
        self.elevation = self.rng.uniform(-10, 25)
        self.light = [self.rng.uniform(-60, 60), self.rng.uniform(10, 50)]
        self.preset = PRESETS[(n - 1) % len(PRESETS)] if PRESETS else None
        self.camera_frames = 0
        self.pending: list[tuple[str, float]] = []  # changes not converged yet: (kind, perf_counter)
        self.frame("start", DRAG_SIZE, "jpeg")

    # --- one request ----------------------------------------------------------
    def frame(self, kind: str, size: int, fmt: str) -> None:
        name = {"start": "first_frame", "camera": "camera", "still": "camera_still",
                "light": "light_change", "preset": "preset_change"}[kind]
        params = {"mode": MODE, "width": size, "height": size, "azimuth": round(self.azimuth % 360, 2),
                  "elevation": round(self.elevation, 2), "light_azimuth": round(self.light[0], 2),
                  "light_elevation": round(self.light[1], 2), "format": fmt, "session": self.session,
                  "steps": DRAG_STEPS if kind == "camera" else STEPS}
        if fmt == "jpeg":
            params.update(quality=70, samples_per_voxel=0.5)
        if kind == "camera":
            params["interactive"] = "true"
        if FIT:
            params["fit"] = FIT
        if self.preset:
            params["preset"] = self.preset
        if kind in ("start", "light", "preset"):
            self.pending.append((kind, time.perf_counter()))
        with self.client.get(f"/volumes/{VOLUME}/render", params=params, name=name,
                             catch_response=True) as r:
            if r.status_code == 200:
                r.success()
                if self.pending and light_converged(r.headers):
                    for change in self.pending:
                        self._fire("CONVERGE", change)
                    self.pending = []
            elif r.status_code in (503, 409):
                r.request_meta["name"] = f"{r.status_code}:{name}"
                r.failure(f"{r.status_code} {'back-pressure' if r.status_code == 503 else 'superseded'}")
                if r.status_code == 503 and RETRY_AFTER_CAP > 0:
                    try:
                        backoff = float(r.headers.get("retry-after", "1"))
                    except ValueError:
                        backoff = 1.0
                    self.backoff = min(RETRY_AFTER_CAP, max(0.0, backoff))
            else:
                r.failure(f"HTTP {r.status_code}: {r.text[:120]}")

    def on_stop(self) -> None:
        for change in getattr(self, "pending", []):
            self._fire("CONVERGE_PENDING", change)
        self.pending = []

    def _fire(self, request_type: str, pending: tuple[str, float]) -> None:
        kind, t = pending
        events.request.fire(request_type=request_type, name=f"after_{kind}_change" if kind != "start"
                            else "after_start", response_time=(time.perf_counter() - t) * 1e3,
                            response_length=0, exception=None, context={})

    # --- the viewer's behaviour ----------------------------------------------
    @task
    def step(self) -> None:
        x = self.rng.random()
        self.azimuth += self.rng.uniform(2, 6)
        if x < P_PRESET and len(PRESETS) > 1:
            self.preset = self.rng.choice([p for p in PRESETS if p != self.preset])
            self.frame("preset", DRAG_SIZE, "jpeg")
        elif x < P_PRESET + P_LIGHT:
            self.light[0] += self.rng.choice((-1, 1)) * self.rng.uniform(15, 45)
            self.light[1] = min(80.0, max(-20.0, self.light[1] + self.rng.uniform(-15, 15)))
            self.frame("light", DRAG_SIZE, "jpeg")
        else:
            self.camera_frames += 1
            if STILL_EVERY and self.camera_frames % STILL_EVERY == 0:
                self.frame("still", STILL_SIZE, "png")
            else:
                self.frame("camera", DRAG_SIZE, "jpeg")
