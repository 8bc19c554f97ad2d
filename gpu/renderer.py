"""The renderer interface that the service, the CLI, tests and benchmarks use.

One Renderer owns one GL context and must be used from the thread that
created it (construction included).  It delegates view-independent
illumination to the illumination cache.

Memory: every GPU allocation is counted in `gpu_bytes()` (volume textures,
each TF's lookup, skip and alpha tables and derived volumes such as the
pre-classified extinction, gradients, illumination states, baked and pre-lit
light, frame targets) and, after each frame and idle step, the least recently
used of them are released until the total is within `memory_budget`; what
the frame just used (its volume, TF, gradient, illumination state and baked
light) is kept, so the total exceeds the budget only while one frame alone
needs more.  Whatever is released is rebuilt when next needed.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import moderngl
import numpy as np

from ..camera import Camera, direction_from_angles
from ..config import RendererConfig
from ..modes import MODES
from ..renderer import GpuOutOfMemory, RendererLost
from ..request import Frame, RefinementState, RenderRequest, Shading
from ..volume import Volume
from .context import create_context, describe
from .illumination.cache import StateEvicted
from .raycast import GradientPass, RaycastPass, read_rgba
from .shaderlib import ProgramCache
from .volume_gpu import VolumeGPU

CONVERGED = RefinementState(0, 0)

# Illumination voxels kept at full resolution before blocks are coarsened
# (levels of detail).  A software rasteriser samples ~50-80 M texels/s, so on
# llvmpipe the CT head's 3.4 M non-empty voxels are stored at half resolution
# (one LAO direction ~0.2 s instead of ~1.5 s); a GPU keeps full resolution.
CPU_ILLUMINATION_VOXELS = 1 << 19
GPU_ILLUMINATION_VOXELS = 1 << 28

# The LAO gain is measured on small frames from these views (azimuth, elevation) around the volume.
AMBIENT_PROBE_VIEWS = ((0.0, 20.0), (120.0, 20.0), (240.0, 20.0))
AMBIENT_PROBE_SIZE = 48
MAX_AMBIENT_GAIN = 8.0
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709


def default_illumination_voxels(ctx: moderngl.Context) -> int:
    renderer = (ctx.info.get("GL_RENDERER") or "").lower()
    software = any(name in renderer for name in ("llvmpipe", "softpipe", "swrast", "lavapipe"))
    return CPU_ILLUMINATION_VOXELS if software else GPU_ILLUMINATION_VOXELS


@dataclass
class _Resident:
    volume: Volume
    gpu: VolumeGPU | None = None
    gradient: moderngl.Texture3D | None = None

    @property
    def nbytes(self) -> int:
        n = self.gpu.nbytes if self.gpu else 0
        if self.gradient is not None:
            n += _texture3d_bytes(self.gradient)
        return n


def _texture3d_bytes(tex) -> int:
    """Bytes of an RGBA8 / R32F-sized 3D texture: 4 a voxel (the gradient's format)."""
    return int(tex.width * tex.height * tex.depth * 4)


@dataclass
class _Stats:
    frames: int = 0
    uploads: int = 0
    volume_evictions: int = 0
    evictions: dict = field(default_factory=dict)  # kind -> how many parts the budget released


class Renderer:
    """`config` (voxlight.config.RendererConfig) sets it up; keyword `overrides` replace
    fields of it (e.g. Renderer(memory_budget_bytes=1 << 30) in tests and benchmarks).
    `exact_shadows`: march the direct light to the light source per sample instead of reading
    the shadow volume (the reference renders of bench/quality.py; far too slow for interactive
    frames, and baked illumination is not used with it)."""

    def __init__(self, config: RendererConfig | None = None, *, ctx: moderngl.Context | None = None,
                 exact_shadows: bool = False, **overrides):
        config = config or RendererConfig()
        self.config = config = replace(config, **overrides) if overrides else config
        self.ctx = ctx or create_context(config.gl_backend, config.egl_device)
        self.illumination_voxels = config.illumination_voxels or default_illumination_voxels(self.ctx)
        self._own_ctx = ctx is None
        self.programs = ProgramCache(self.ctx)
        self.raycaster = RaycastPass(self.programs, config.raycast_local_size, config.dispatch_band_rows,
                                     exact_shadows)
        self.gradients = GradientPass(self.programs)
        self.memory_budget = int(config.memory_budget_bytes)
        self._volumes: OrderedDict[str, _Resident] = OrderedDict()
        self._stats = _Stats()
        self._recent = None  # the illumination state of the latest frame (idle refinement)
        self._recent_look = None  # (mode, shading) of that frame: what a converged state is baked for
        self._illumination = None
        self._baked = None  # CombinedIllumination, created with the illumination cache
        self.bake_illumination = config.bake_illumination and not exact_shadows
        self._uses: dict[tuple, int] = {}  # what a frame used -> when (a counter): the eviction order
        self._clock = 0
        self._recent_items: set[tuple] = set()  # what the latest frame used (kept by the budget)

    # --- volumes --------------------------------------------------------
    def add_volume(self, key: str, volume: Volume) -> None:
        self.remove_volume(key)
        self._volumes[key] = _Resident(volume)

    def remove_volume(self, key: str) -> None:
        res = self._volumes.pop(key, None)
        if res is not None:
            self._unload(res)

    def has_volume(self, key: str) -> bool:
        return key in self._volumes

    def _unload(self, res: _Resident) -> None:
        if res.gpu is not None:
            if self._illumination is not None:
                self._illumination.drop_volume(res.gpu)
                self._baked.drop_volume(res.gpu)
            if self._recent is not None and getattr(self._recent, "vgpu", None) is res.gpu:
                self._recent = None
            res.gpu.release()
            res.gpu = None
        if res.gradient is not None:
            res.gradient.release()
            res.gradient = None

    def _resident(self, key: str) -> _Resident:
        res = self._volumes.get(key)
        if res is None:
            raise KeyError(f"no volume {key!r} was added to this renderer")
        self._volumes.move_to_end(key)
        if res.gpu is None:
            res.gpu = VolumeGPU(self.ctx, res.volume)
            self._stats.uploads += 1
        return res

    # --- memory budget --------------------------------------------------
    def _use(self, items: set[tuple]) -> None:
        self._clock += 1
        for item in items:
            self._uses[item] = self._clock

    def _parts(self):
        """(item, bytes, release) of everything evictable; item names it as _use does."""
        for key, res in self._volumes.items():
            vgpu = res.gpu
            if vgpu is None:
                continue
            yield ("volume", key), res.nbytes, lambda r=res: self._evict_volume(r)
            if res.gradient is not None:
                yield ("gradient", key), _texture3d_bytes(res.gradient), lambda r=res: self._drop_gradient(r)
            for tf_key in vgpu.tf_keys():
                yield ("tf", key, tf_key), vgpu.tf_nbytes(tf_key), lambda r=res, k=tf_key: r.gpu and r.gpu.drop_tf(k)
        if self._illumination is not None:
            for ckey, n in self._illumination.entries():
                yield ("illum", ckey), n, lambda k=ckey: self._illumination.evict(k)
            for item, n in self._baked.entries():
                yield ("bake", item), n, lambda i=item: self._baked.evict(i)

    def _enforce_budget(self, keep: set[tuple]) -> None:
        """Release the least recently used parts, never those in `keep`, until within the budget."""
        if self.gpu_bytes() <= self.memory_budget:
            return
        for item, _, release in sorted(self._parts(), key=lambda p: self._uses.get(p[0], 0)):
            if self.gpu_bytes() <= self.memory_budget:
                break
            if item in keep:
                continue
            release()
            self._uses.pop(item, None)
            self._stats.evictions[item[0]] = self._stats.evictions.get(item[0], 0) + 1

    def _evict_volume(self, res: _Resident) -> None:
        if res.gpu is not None:
            self._unload(res)
            self._stats.volume_evictions += 1

    @staticmethod
    def _drop_gradient(res: _Resident) -> None:
        if res.gradient is not None:
            res.gradient.release()
            res.gradient = None

    def _frame_items(self, key: str, request: RenderRequest, state, gradient: bool) -> set[tuple]:
        items = {("volume", key), ("tf", key, request.tf.key)}
        if gradient:
            items.add(("gradient", key))
        if state is not None:
            items.update(("illum", k) for k in state.cache_keys())
            if self._baked is not None:
                bkey = self._baked.key_of(state, request.mode, request.shading)
                items.update({("bake", ("baked", bkey)), ("bake", ("prelit", bkey)), ("bake", ("pending", bkey))})
        return items

    def gpu(self, key: str) -> VolumeGPU:
        """The resident GPU volume (uploading it if needed)."""
        return self._resident(key).gpu

    # --- illumination ---------------------------------------------------
    @property
    def illumination(self):
        if self._illumination is None:
            from .illumination.cache import IlluminationCache
            from .illumination.combine import CombinedIllumination
            c = self.config
            keys = replace(c.illumination, lod_budget_voxels=self.illumination_voxels)
            self._illumination = IlluminationCache(
                self.ctx, self.programs, self.memory_budget // 2, keys,
                lao_directions_per_step=c.lao_directions_per_step,
                scatter_directions_per_step=c.scatter_directions_per_step)
            self._baked = CombinedIllumination(self.programs, prelit_max_bytes=c.prelit_max_bytes)
        return self._illumination

    def illumination_state(self, key: str, request: RenderRequest):
        needs = MODES[request.mode].illumination
        if not needs:
            return None
        vgpu = self.gpu(key)
        light = direction_from_angles(request.light_azimuth, request.light_elevation)
        return self.illumination.state(vgpu, request.tf, request.illumination, light, needs)

    # --- frames ---------------------------------------------------------
    def render(self, key: str, request: RenderRequest, composite: str = "dvr",
               preintegrate: bool = True) -> Frame:
        """One frame; a failure of the GPU is raised as a voxlight.renderer.GpuFault (an
        out-of-memory after releasing every cache, a lost context for the caller to replace
        this renderer)."""
        try:
            return self._render(key, request, composite, preintegrate)
        except moderngl.Error as exc:
            fault = self._fault(exc)
            if fault is None:
                raise
            raise fault from exc

    def _fault(self, exc: Exception):
        text = str(exc)
        if "OUT_OF_MEMORY" in text.upper() or "out of memory" in text.lower():
            self.release_caches()
            return GpuOutOfMemory(f"the GPU ran out of memory ({text.splitlines()[0][:120]}); its caches "
                                  f"were released: retry")
        if "CONTEXT_LOST" in text.upper() or not self._context_alive():
            return RendererLost(f"the GL context was lost ({text.splitlines()[0][:120]})")
        return None

    def _context_alive(self) -> bool:
        try:
            self.ctx.finish()
            return self.ctx.error != "GL_CONTEXT_LOST"
        except Exception:  # noqa: BLE001
            return False

    def release_caches(self) -> None:
        """Release everything but the volume textures (after an out-of-memory)."""
        if self._illumination is not None:
            self._illumination.clear()
            self._baked.release()
        self._recent = None
        for res in self._volumes.values():
            self._drop_gradient(res)
            if res.gpu is not None:
                for tf_key in res.gpu.tf_keys():
                    res.gpu.drop_tf(tf_key)
        self.raycaster.release()

    def _render(self, key: str, request: RenderRequest, composite: str, preintegrate: bool) -> Frame:
        timings: dict[str, float] = {}
        res = self._resident(key)
        t = time.perf_counter()
        state = self.illumination_state(key, request)
        if state is not None:
            limit = request.refine_limit_ms

            def in_time() -> bool:  # a step may start until the request's refinement limit
                return limit is None or (time.perf_counter() - t) * 1e3 < limit

            if request.converge:
                while not state.refinement.converged and in_time():
                    state.refine()
            elif not (request.defer_refinement and state.refinement.step > 0):
                for _ in range(max(0, request.refine_steps)):
                    if state.refinement.converged or not in_time():
                        break
                    state.refine(request.time_budget_ms)
            self.ctx.finish()
        timings["illumination"] = (time.perf_counter() - t) * 1e3

        shading, measure_ms = self._normalised_shading(key, request, state)
        if measure_ms is not None:
            timings["exposure"] = measure_ms  # the LAO gain was measured for this frame
        if shading is not request.shading:
            request = replace(request, shading=shading)
        if state is not None:
            self._recent = state
            self._recent_look = (request.mode, request.shading)

        t = time.perf_counter()
        target = self._cast(res, key, request, state, composite, preintegrate, self.bake_illumination)
        timings["raycast"] = (time.perf_counter() - t) * 1e3

        t = time.perf_counter()
        rgba = read_rgba(target).copy()
        timings["readback"] = (time.perf_counter() - t) * 1e3
        self._stats.frames += 1
        self._recent_items = self._frame_items(key, request, state, MODES[request.mode].gradient)
        self._use(self._recent_items)
        self._enforce_budget(self._recent_items)
        refinement = state.refinement if state is not None else CONVERGED
        return Frame(rgba=rgba, refinement=refinement, timings_ms=timings)

    def _cast(self, res: _Resident, key: str, request: RenderRequest, state, composite: str,
              preintegrate: bool, bake: bool) -> moderngl.Texture:
        gradient = None
        if MODES[request.mode].gradient:
            if res.gradient is None:
                res.gradient = self.gradients.create(res.gpu)
            self.gradients.cover(res.gradient, res.gpu, res.gpu.tf_textures(request.tf).occupancy)
            gradient = res.gradient
        baked = prelit = None
        if state is not None and bake and composite == "dvr":
            prelit = self._baked.prelit(state, request.mode, request.shading)
            if prelit is None:
                baked = self._baked.get(state, request.mode, request.shading)
        target = self.raycaster.run(res.gpu, request, gradient=gradient, illumination=state,
                                    composite=composite, preintegrate=preintegrate, baked=baked, prelit=prelit)
        self.ctx.memory_barrier()
        self.ctx.finish()
        return target

    # --- exposure of the ambient (LAO) light ------------------------------
    def _normalised_shading(self, key: str, request: RenderRequest, state) -> tuple[Shading, float | None]:
        """The request's shading with the LAO gain that keeps the picture as bright as `diffuse`.

        LAO is ambient light attenuated by the material around a point: in semi-transparent
        tissue (an MR head's skin, soft tissue in CT) every point the ray sees is occluded in
        most directions, so LAO times the diffuse light is much darker than the diffuse picture
        (MR head: about half), however well a flat surface would be lit.  The gain is measured
        per LAO state, as the ratio of the mean luminance of small probe frames of `diffuse`
        and of the mode with the raw LAO (AMBIENT_PROBE_VIEWS around the volume), so the depth
        cues stay and the overall brightness is the diffuse picture's; Shading.lao_gain
        multiplies it.  Before the LAO has a first direction the gain is 1; it is measured again
        once the LAO has converged.  Returns (shading, ms spent measuring or None)."""
        if state is None or not state.has_lao or not state.lao_started:
            return request.shading, None
        measure_ms = None
        if state.ambient_scales is None or (state.lao_converged and not state.ambient_scales_converged):
            # from the first directions, then again from the converged LAO
            t = time.perf_counter()
            state.ambient_scales = self._measure_ambient_scales(key, request, state)
            measure_ms = (time.perf_counter() - t) * 1e3
        scale = state.ambient_scales[1 if request.mode == "lao" else 0]
        return replace(request.shading, lao_gain=request.shading.lao_gain * scale), measure_ms

    def _measure_ambient_scales(self, key: str, request: RenderRequest, state) -> tuple[float, float]:
        """(gain for lao_diffuse and the ambient term of global / scattering, gain for lao)."""
        res = self._resident(key)
        raw = replace(request.shading, lao_gain=1.0)
        lao_state = self.illumination.state(res.gpu, request.tf, request.illumination,
                                            direction_from_angles(request.light_azimuth, request.light_elevation),
                                            frozenset({"lao"}))
        lum = {"diffuse": 0.0, "lao_diffuse": 0.0, "lao": 0.0}
        for azimuth, elevation in AMBIENT_PROBE_VIEWS:
            for mode in lum:
                probe = replace(request, mode=mode, width=AMBIENT_PROBE_SIZE, height=AMBIENT_PROBE_SIZE,
                                camera=Camera(azimuth=azimuth, elevation=elevation), shading=raw, seed=1,
                                background=(0.0, 0.0, 0.0, 1.0), refine_steps=0, converge=False)
                target = self._cast(res, key, probe, None if mode == "diffuse" else lao_state, "dvr", True, False)
                rgb = read_rgba(target)[..., :3].astype(np.float64)
                lum[mode] += float((rgb @ LUMA).sum())
        if lum["diffuse"] <= 0.0:
            return (1.0, 1.0)  # nothing visible: nothing to match
        return tuple(float(np.clip(lum["diffuse"] / max(lum[m], 1e-9), 1.0 / MAX_AMBIENT_GAIN, MAX_AMBIENT_GAIN))
                     for m in ("lao_diffuse", "lao"))

    def refine_idle(self, budget_ms: float) -> bool:
        """Idle work on the most recently used illumination state: refine it, and once it has
        converged bake its pre-lit volume for the camera frames to come.  False when nothing is left."""
        state = self._recent
        if state is None:
            return False
        try:
            return self._refine_idle(state, budget_ms)
        except StateEvicted:  # the memory budget released it for later frames' states
            self._recent = None
            return False

    def _refine_idle(self, state, budget_ms: float) -> bool:
        if state.refinement.converged:
            # Bake the pre-lit volume for the camera frames to come, a slice at a time.
            more = self._prelit_pending() and self._baked.bake_prelit_slice(state, *self._recent_look, budget_ms)
            self._enforce_budget(self._recent_items)
            return more
        deadline = time.perf_counter() + budget_ms / 1e3
        while not state.refinement.converged and time.perf_counter() < deadline:
            state.refine(budget_ms)
        self.ctx.finish()
        self._enforce_budget(self._recent_items)
        return True

    def idle_pending(self) -> bool:
        """Whether refine_idle has work: the latest state is refining or waits for its bake."""
        state = self._recent
        return state is not None and (not state.refinement.converged or self._prelit_pending())

    def _prelit_pending(self) -> bool:
        state = self._recent
        return (self.bake_illumination and state is not None and self._recent_look is not None
                and self._baked.prelit_pending(state, *self._recent_look))

    # --- bookkeeping ----------------------------------------------------
    def gpu_bytes(self) -> int:
        n = sum(r.nbytes for r in self._volumes.values()) + self.raycaster.nbytes
        if self._illumination is not None:
            n += self._illumination.nbytes + self._baked.nbytes
        return n

    def stats(self) -> dict:
        cache = self._illumination.stats() if self._illumination is not None else {}
        return {
            "gpu_bytes": self.gpu_bytes(),
            "memory_budget": self.memory_budget,
            "volumes": len(self._volumes),
            "resident_volumes": sum(1 for r in self._volumes.values() if r.gpu is not None),
            "frames": self._stats.frames,
            "uploads": self._stats.uploads,
            "volume_evictions": self._stats.volume_evictions,
            "evictions": dict(self._stats.evictions),
            "illumination_voxels": self.illumination_voxels,
            "cache": cache,
            "gl": describe(self.ctx),
        }

    def close(self) -> None:
        if self._baked is not None:
            self._baked.release()
        for res in self._volumes.values():
            self._unload(res)
        self._volumes.clear()
        self.raycaster.release()
        self.programs.release()
        if self._own_ctx:
            self.ctx.release()
