"""A numpy stand-in for `voxlight.gpu.renderer.Renderer`: the test double of the
`voxlight.renderer.Renderer` protocol (tests/test_renderer_protocol.py checks it).

For tests of the service's own behaviour (queueing, latest wins, headers)
where a GL context is not the point.  It follows the renderer's contract:
illumination states keyed by the same typed keys as the real cache
(voxlight/cache_keys.py: volume, TF, the parameters of each part, the light
for shadows), so camera changes keep them and light changes start a new one
(cached by light direction), one refinement step per `refine_steps`, `refine_idle` advances the
most recently used state.  The picture is a maximum intensity projection.
"""

from __future__ import annotations

import math
import time

import numpy as np

import voxlight.gpu.illumination.terms  # noqa: F401  (the terms register their key plans: the same keys as the cache)
from voxlight.cache_keys import IlluminationConfig, plan_state
from voxlight.modes import MODES
from voxlight.request import NO_POLICY, Frame, RefinementState, RefinePolicy, RenderRequest
from voxlight.volume import Volume


class FakeRenderer:
    def __init__(self, delay_s: float = 0.0, step_s: float = 0.0) -> None:
        self.delay_s = delay_s
        self.step_s = step_s  # the time one refinement step takes (sleeps), 0: none
        self._volumes: dict = {}
        self._states: dict[tuple, list[int]] = {}
        self._last: tuple | None = None
        self.cache = {"hits": 0, "misses": 0, "evictions": 0}
        self.illumination_config = IlluminationConfig()

    def add_volume(self, key: str, volume: Volume) -> None:
        self._volumes[key] = volume

    def remove_volume(self, key: str) -> None:
        self._volumes.pop(key, None)
        for k in [k for k in self._states if k[0] == key]:
            del self._states[k]

    @staticmethod
    def _total(request: RenderRequest) -> int:
        il, terms = request.illumination, MODES[request.mode].illumination
        if not terms:
            return 0
        if "scatter" in terms:
            return 2 + math.ceil(il.scatter_directions / 2)
        if "shadow" in terms:
            return 2
        return math.ceil(il.lao_directions / 4)

    def _state_key(self, key, request: RenderRequest) -> tuple:
        plan = plan_state(key, self._volumes[key], request.tf.key, request.illumination, request.light.direction,
                          MODES[request.mode].illumination, self.illumination_config, request.illumination_box)
        return (key, plan.parts)

    def render(self, key: str, request: RenderRequest, policy: RefinePolicy = NO_POLICY) -> Frame:
        vol = self._volumes[key]
        t0 = time.perf_counter()
        total = self._total(request)
        sk = self._state_key(key, request)
        if sk in self._states:
            self.cache["hits"] += 1
        else:
            self.cache["misses"] += 1
            self._states[sk] = [0, total]
        st = self._states[sk]
        steps = total if request.converge else 0 if (policy.defer and st[0] > 0) else request.refine_steps
        limit = policy.limit_ms
        for _ in range(steps):  # like the renderer: no step starts after the refinement limit
            if st[0] >= total or (limit is not None and (time.perf_counter() - t0) * 1e3 >= limit):
                break
            time.sleep(self.step_s)
            st[0] += 1
        self._last = sk
        if self.delay_s:
            time.sleep(self.delay_s)
        t1 = time.perf_counter()
        rgba = self._image(vol.data, request, st[0], max(total, 1))
        t2 = time.perf_counter()
        return Frame(rgba, RefinementState(st[0], total),
                     {"illumination": (t1 - t0) * 1e3, "raycast": (t2 - t1) * 1e3, "readback": 0.0})

    def _image(self, data, request: RenderRequest, step: int, total: int) -> np.ndarray:
        cam = request.camera
        axis = 1 if abs(math.cos(math.radians(cam.azimuth))) >= abs(math.sin(math.radians(cam.azimuth))) else 2
        if abs(cam.elevation) > 45:
            axis = 0
        mip = data.max(axis=axis).astype(np.float32)
        if axis != 0:
            mip = mip[::-1]  # superior up
        lo, hi = float(mip.min()), float(mip.max())
        norm = (mip - lo) / (hi - lo) if hi > lo else np.zeros_like(mip)
        ys = (np.arange(request.height) * norm.shape[0] // request.height)
        xs = (np.arange(request.width) * norm.shape[1] // request.width)
        img = norm[np.ix_(ys, xs)]
        shade = 0.5 + 0.5 * step / total
        tint = 0.5 + 0.5 * math.cos(math.radians(request.light.azimuth - cam.azimuth))
        out = np.empty((request.height, request.width, 4), np.uint8)
        out[..., 0] = np.clip(img * 255 * shade, 0, 255)
        out[..., 1] = np.clip(img * 255 * shade * (0.6 + 0.4 * tint), 0, 255)
        out[..., 2] = np.clip(img * 200 * (0.5 + 0.5 * (cam.azimuth % 360) / 360), 0, 255)
        out[..., 3] = 255
        return out

    def idle_pending(self) -> bool:
        st = self._states.get(self._last) if self._last else None
        return st is not None and st[0] < st[1]

    def refine_idle(self, budget_ms: float) -> bool:
        st = self._states.get(self._last) if self._last else None
        if st is None or st[0] >= st[1]:
            return False
        time.sleep(min(budget_ms, 20) / 1e3)
        st[0] += 1
        return st[0] < st[1]

    def stats(self) -> dict:
        return {"gpu_bytes": sum(v.data.nbytes for v in self._volumes.values()),
                "volumes": len(self._volumes), "states": len(self._states), "cache": dict(self.cache)}

    def close(self) -> None:
        self._volumes.clear()


def recording_renderer():
    """A FakeRenderer class that appends every request it renders to a list, and that list: a
    test's `make_renderer=` for what reached the renderer."""
    seen: list[RenderRequest] = []

    class Recording(FakeRenderer):
        def render(self, key, request, *args, **kw):
            seen.append(request)
            return super().render(key, request, *args, **kw)

    return Recording, seen
