"""The renderer interface that the service, the CLI, tests and benchmarks use.

One Renderer owns one GL context and must be used from the thread that
created it (construction included).  It delegates view-independent
illumination to the illumination cache.

Memory (gpu/memory.py MemoryBudget): every GPU allocation is counted in `gpu_bytes()` (volume textures,
each TF's lookup, skip and alpha tables and derived volumes such as the
pre-classified extinction, gradients, illumination states, baked and pre-lit
light, frame targets).  Room is made before each allocation: `self.ctx` asks the
budget for the bytes first, and the budget releases the least recently used of
them that this frame has not touched (its volume, TF, gradient, illumination
state and baked light are pinned as the frame reaches them) until it fits, so
the total never exceeds `memory_budget`; a bake that cannot fit is skipped (the
frame is cast from the state's parts), anything else fails the frame with
GpuOutOfMemory before it is made.  After each frame and idle step the total is
enforced again.  Whatever is released is rebuilt when next needed.  The sums of
averaged frames (gpu/accumulate.py) are on the CPU, bounded on their own and
counted in `stats()`.

Progressive refinement: a still frame whose illumination has converged (or
whose mode has none) is the mean of the view's jittered passes so far
(gpu/accumulate.py); each frame adds one (`converge`: all of them), idle time
adds the rest.  A drag frame (`interactive`) is one pass and leaves the
averages alone.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, replace

import moderngl
import numpy as np

from ..budget import MIN_SAMPLES_PER_VOXEL
from ..camera import Camera
from ..config import RendererConfig
from ..modes import MODES
from ..renderer import GpuOutOfMemory, RendererLost
from ..segmentation import LABELS_KEY_SEP, label_colours, labels_key
from ..request import NO_POLICY, Frame, RefinementState, RefinePolicy, RenderRequest, Shading
from ..volume import Volume
from .accumulate import Accumulator, Averaged, pass_request, view_key
from .context import create_context, describe, release_fields, release_values
from .labels import LabelGPU, LabelledTF
from . import gradient_opacity
from .illumination.terms import StateEvicted
from .levels import LevelUpload, open_levels, probe_sampling
from .memory import MemoryBudget, OverBudget, Pool, texture_bytes
from .raycast import GradientPass, RaycastPass, read_rgba
from .shaderlib import ProgramCache
from .volume_gpu import VolumeGPU

IDLE_COST_SMOOTHING = 0.5  # weight of the newest slice in the cost of a row of an idle pass
NO_ILLUMINATION = RefinementState(0, 0)  # a mode without illumination state: no work before averaging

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
EXPOSURE_GAINS_KEPT = 256  # the matched exposures of the latest states (Renderer._matched_exposure)
# Idle time casts averaged passes only once no frame has been rendered for this long (with
# several viewers the latest still view is soon superseded), checking every AVERAGING_WAIT_S.
AVERAGING_QUIET_S = 0.3
AVERAGING_WAIT_S = 0.01
PROBE_EXPOSURE = 0.5  # its probes at half the light: a saturated lit face would hide how bright it is
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709


def gain_probes(term: str) -> tuple[str, ...]:
    """The modes whose probe frames measure a term's gain (Renderer._term_gains): every mode that
    uses the term, or the mode its `gain_probe` names.  A probe is cast with a state of the term
    alone, so a mode that also needs other illumination terms must name a probe mode."""
    probes = []
    for m in MODES.values():
        if term not in m.terms:
            continue
        probe = MODES[m.gain_probe or m.name]
        if probe.illumination != {term}:
            raise ValueError(f"mode {m.name}: its {term} gain is measured on {probe.name}, which needs "
                             f"{sorted(probe.illumination)}; give it a gain_probe that needs only {term}")
        if probe.name not in probes:
            probes.append(probe.name)
    return tuple(probes)


def default_illumination_voxels(ctx: moderngl.Context) -> int:
    renderer = (ctx.info.get("GL_RENDERER") or "").lower()
    software = any(name in renderer for name in ("llvmpipe", "softpipe", "swrast", "lavapipe"))
    return CPU_ILLUMINATION_VOXELS if software else GPU_ILLUMINATION_VOXELS


@dataclass
class _Resident:
    volume: Volume
    gpu: VolumeGPU | None = None  # the level frames are cast from (gpu/levels.py)
    gradient: moderngl.Texture3D | None = None
    pending: LevelUpload | None = None  # the stored level, uploading behind a large volume's first level
    levels: int = 0  # 1 when it opened with a first level: its refinement counts the stored level's upload

    @property
    def nbytes(self) -> int:
        n = self.gpu.nbytes if self.gpu else 0
        if self.gradient is not None:
            n += texture_bytes(self.gradient)
        if self.pending is not None:
            n += self.pending.nbytes
        return n


def _reads_gradient(request: RenderRequest, composite: str = "dvr") -> bool:
    """Whether the frame's ray caster reads the gradient texture: its mode shades with it, or its
    TF has a gradient opacity (and it composites, not projects: gpu/variant.py)."""
    composite = MODES[request.mode].composite if composite == "dvr" else composite
    return MODES[request.mode].gradient or gradient_opacity.applies(request.tf, composite)


@dataclass(frozen=True)
class _View:
    """The latest still frame's view, as requested (before the LAO gain): what idle time averages."""

    key: str
    request: RenderRequest
    composite: str
    preintegrate: bool
    state: object | None  # its illumination state (None: the mode has none)


@dataclass
class _Stats:
    frames: int = 0
    uploads: int = 0
    volume_evictions: int = 0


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
        self.budget = MemoryBudget(config.memory_budget_bytes)
        # every allocation through self.ctx asks the budget to make room first (gpu/memory.py)
        self.ctx = self.budget.context(ctx or create_context(config.gl_backend, config.egl_device))
        self.illumination_voxels = config.illumination_voxels or default_illumination_voxels(self.ctx)
        self._own_ctx = ctx is None
        self.programs = ProgramCache(self.ctx)
        self.raycaster = RaycastPass(self.programs, config.raycast_local_size, config.dispatch_band_rows,
                                     exact_shadows)
        self.gradients = GradientPass(self.programs)
        self.budget.add(Pool(lambda: sum(r.nbytes for r in self._volumes.values()), self._resident_parts))
        self.budget.add(Pool(self._target_bytes))  # frame targets: counted, released with the renderer
        self._volumes: OrderedDict[str, _Resident] = OrderedDict()
        self._label_maps: dict[str, Volume] = {}  # segmentations' label maps (add_volume), by labels_key
        self._labels: dict[str, LabelGPU] = {}  # their textures, made by a frame that draws them
        self.budget.add(Pool(lambda: sum(lab.nbytes for lab in self._labels.values())))
        self._stats = _Stats()
        self._recent = None  # the illumination state of the latest frame (idle refinement)
        self._recent_look = None  # (mode, shading) of that frame: what a converged state is baked for
        self._illumination = None
        self._baked = None  # CombinedIllumination, created with the illumination cache
        self.bake_illumination = config.bake_illumination and not exact_shadows
        self._exposure_gains: OrderedDict[tuple, tuple[float, bool]] = OrderedDict()  # _matched_exposure
        self._last_frame_end = 0.0  # when the latest frame was rendered (refine_idle's quiet spell)
        self._recent_items: set[tuple] = set()  # what the latest frame used (kept by the budget)
        self.averages = Accumulator(config.averaged_frames)
        self._view: _View | None = None  # the latest still view (idle time averages its passes)
        self._view_average: Averaged | None = None  # its average, once a frame or idle time started it
        self._idle_target: moderngl.Texture | None = None  # an idle pass is cast into it, a slice at a time
        self._idle_pass: tuple | None = None  # (average, pass index, rows cast) of the pass in _idle_target
        self._idle_row_ms = 1.0  # what a row of an idle pass costs (an average of the latest slices)
        self._persist = None  # converged illumination parts on disk (gpu/illumination/persist.py)
        if config.illumination_store_dir is not None:
            from ..illumination_store import IlluminationStore
            from .illumination.persist import StatePersistence

            self._persist = StatePersistence(IlluminationStore(config.illumination_store_dir,
                                                               config.illumination_store_bytes))

    # --- volumes --------------------------------------------------------
    def add_volume(self, key: str, volume: Volume) -> None:
        self.remove_volume(key)
        if LABELS_KEY_SEP in key:  # a segmentation's label map (voxlight/segmentation.py labels_key)
            self._label_maps[key] = volume
            return
        self._volumes[key] = _Resident(volume)

    def remove_volume(self, key: str) -> None:
        for lkey in [k for k in self._label_maps if k == key or k.startswith(labels_key(key, ""))]:
            del self._label_maps[lkey]
            lab = self._labels.pop(lkey, None)
            if lab is not None:
                lab.release()
        self.averages.drop_volume(key)
        if self._view is not None and self._view.key == key:
            self._view = self._view_average = None
            self._release_idle_target()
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
        release_fields(res, "gpu", "gradient", "pending")

    def _resident(self, key: str) -> _Resident:
        res = self._volumes.get(key)
        if res is None:
            raise KeyError(f"no volume {key!r} was added to this renderer")
        self._volumes.move_to_end(key)
        self.budget.pin({("volume", key)})
        if res.gpu is None:
            # at the level the budget allows; a large volume at a coarse first level, the stored one behind it
            res.gpu, res.pending = open_levels(self.ctx, res.volume, self.memory_budget)
            res.levels = int(res.pending is not None)
            self._stats.uploads += 1
            if self._persist is not None:
                self._persist.name_volume(res.gpu, key)
        return res

    def _advance_level(self, key: str, res: _Resident, budget_ms: float | None) -> None:
        """A budget's worth of the stored level's upload (None: all of it); once complete, it
        replaces the first level, whose states, gradient and averaged passes go with it."""
        if not res.pending.step(budget_ms):
            return
        upload, res.pending = res.pending, None
        self._unload(res)
        res.gpu = upload.finish()
        self.averages.drop_volume(key)
        if self._view is not None and self._view.key == key:
            self._view_average = None
            self._release_idle_target()
        if self._persist is not None:
            self._persist.name_volume(res.gpu, key)

    def _labelled_tf(self, key: str, vgpu: VolumeGPU, request: RenderRequest) -> LabelledTF:
        """The request's TF and its segmentation as one classification (gpu/labels.py), on the grid
        of the volume's level on the GPU."""
        sid = request.labels.segmentation
        lkey = labels_key(key, sid)
        volume = self._label_maps.get(lkey)
        if volume is None:
            raise KeyError(f"segmentation {sid!r} of volume {key!r} was not added to this renderer")
        lab = self._labels.get(lkey)
        if lab is None or lab.shape != tuple(vgpu.shape):
            if lab is not None:
                lab.release()
            lab = self._labels[lkey] = LabelGPU(self.ctx, volume.data, vgpu.shape, vgpu.spacing,
                                                label_colours(volume.header))
        return LabelledTF(request.tf, lab, request.labels, sid)

    # --- memory budget --------------------------------------------------
    @property
    def memory_budget(self) -> int:
        return self.budget.limit

    def _resident_parts(self):
        """(item, bytes, release) of the volumes' textures (value, gradient, TF tables); an item
        names a part as _frame_items does."""
        for key, res in self._volumes.items():
            vgpu = res.gpu
            if vgpu is None:
                continue
            yield ("volume", key), res.nbytes, lambda r=res: self._evict_volume(r)
            if res.gradient is not None:
                yield ("gradient", key), texture_bytes(res.gradient), lambda r=res: self._drop_gradient(r)
            for tf_key in vgpu.tf_keys():
                yield ("tf", key, tf_key), vgpu.tf_nbytes(tf_key), lambda r=res, k=tf_key: r.gpu and r.gpu.drop_tf(k)

    def _evict_volume(self, res: _Resident) -> None:
        if res.gpu is not None:
            self._unload(res)
            self._stats.volume_evictions += 1

    @staticmethod
    def _drop_gradient(res: _Resident) -> None:
        release_fields(res, "gradient")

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
                self.ctx, self.programs, self.budget, keys,
                lao_directions_per_step=c.lao_directions_per_step,
                scatter_directions_per_step=c.scatter_directions_per_step)
            self._baked = CombinedIllumination(self.programs, c.prelit_max_bytes, self.budget)  # each adds its pool
            self._illumination.persistence = self._baked.persistence = self._persist
        return self._illumination

    def illumination_state(self, key: str, request: RenderRequest):
        needs = MODES[request.mode].illumination
        if not needs:
            return None
        vgpu = self.gpu(key)
        return self.illumination.state(vgpu, request.tf, request.illumination, request.light.direction, needs,
                                       request.illumination_box)

    # --- frames ---------------------------------------------------------
    def render(self, key: str, request: RenderRequest, policy: RefinePolicy = NO_POLICY, composite: str = "dvr",
               preintegrate: bool = True) -> Frame:
        """One frame; a failure of the GPU is raised as a voxlight.renderer.GpuFault (an
        out-of-memory after releasing every cache, a lost context for the caller to replace
        this renderer); one that does not fit in the memory budget as OverBudget, before it is made."""
        try:
            return self._render(key, request, policy, composite, preintegrate)
        except OverBudget as exc:
            refused = exc.with_traceback(None)  # its frames held what the frame had half built
        except moderngl.Error as exc:
            fault = self._fault(exc)
            if fault is None:
                raise
            raise fault from exc
        self.budget.release_dropped()  # what it had half built, now that nothing holds it
        raise refused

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
        self._release_idle_target()

    def _render(self, key: str, request: RenderRequest, policy: RefinePolicy, composite: str,
                preintegrate: bool) -> Frame:
        timings: dict[str, float] = {}
        self.budget.begin()  # nothing pinned until this frame touches it
        opened = key in self._volumes and self._volumes[key].gpu is None
        res = self._resident(key)
        if res.pending is not None and not request.interactive and not (opened and not request.converge):
            # a still frame takes the stored level's upload a step further (not the one that opens the
            # volume: it is cast from the first level at once)
            t = time.perf_counter()
            self._advance_level(key, res, None if request.converge else policy.step_ms)
            timings["level"] = (time.perf_counter() - t) * 1e3
        if request.labels.active:
            request = replace(request, tf=self._labelled_tf(key, res.gpu, request))
        self.budget.pin({("tf", key, request.tf.key)})  # its tables, made by the state's passes or the cast
        t = time.perf_counter()
        limit = policy.limit_ms

        def in_time() -> bool:  # a step (or averaged pass) may start until the request's refinement limit
            return limit is None or (time.perf_counter() - t) * 1e3 < limit

        state = self.illumination_state(key, request)
        lit_before = state is None or state.refinement.converged
        steps_left = max(0, request.refine_steps)  # what the illumination leaves to the averaged passes
        if state is not None:
            if request.converge:
                while not state.refinement.converged and in_time():
                    state.refine()
            elif not (policy.defer and state.refinement.step > 0):
                while steps_left > 0 and not state.refinement.converged and in_time():
                    state.refine(policy.step_ms)
                    steps_left -= 1
            self.ctx.finish()
        timings["illumination"] = (time.perf_counter() - t) * 1e3

        asked = request
        shading, measure_ms = self._normalised_shading(key, request, state)
        if measure_ms is not None:
            timings["exposure"] = measure_ms  # the LAO gain or the matched exposure was measured for this frame
        if shading is not request.shading:
            request = replace(request, shading=shading)
        if state is not None:
            self._recent = state
            self._recent_look = (request.mode, request.shading)
        if not request.interactive:
            self._view, self._view_average = _View(key, asked, composite, preintegrate, state), None

        # The frame whose refinement completed the light (a light change refined to the end) shows
        # it at once: its pre-lit volume is baked by idle time or the next frame, not before this one
        # (a drag frame bakes in the frame, as before: the next drag frame reads the same bake).
        bake_later = (not lit_before and not request.converge and not request.interactive
                      and state.refinement.converged
                      and self.bake_illumination and self._baked.prelit_pending(state, request.mode, request.shading))
        if request.interactive or bake_later or not (state is None or state.refinement.converged):
            averaged = 0  # one pass: a drag frame, the light still refining or just lit
            t = time.perf_counter()
            target = self._cast(res, key, request, state, composite, preintegrate,
                                self.bake_illumination and not bake_later)
            timings["raycast"] = (time.perf_counter() - t) * 1e3
            t = time.perf_counter()
            rgba = read_rgba(target).copy()
            timings["readback"] = (time.perf_counter() - t) * 1e3
        else:
            rgba, averaged = self._average(res, key, request, state, composite, preintegrate, steps_left,
                                           policy.defer, in_time, timings)
        self._stats.frames += 1
        self._last_frame_end = time.perf_counter()
        self._recent_items = self._frame_items(key, request, state, _reads_gradient(request))
        self.budget.use(self._recent_items)
        self.budget.enforce(self._recent_items)
        view = self.raycaster.rays(res.gpu, request)  # the ray caster's
        return Frame(rgba=rgba, refinement=self._refinement(res, state, averaged), timings_ms=timings,
                     view={k: v.tolist() if hasattr(v, "tolist") else v for k, v in view.items()})

    def _refinement(self, res: _Resident, state, averaged: int) -> RefinementState:
        """The stored level's upload (one unit, for a volume that opened with a first level), the
        illumination's work, then the view's averaged passes (voxlight.request.RefinementState)."""
        light = state.refinement if state is not None else NO_ILLUMINATION
        frames = self.averages.frames
        level = res.levels if res.pending is None else 0
        return RefinementState(level + light.step + averaged, res.levels + light.total + frames, averaged, frames)

    def _view_key(self, key: str, request: RenderRequest, composite: str, preintegrate: bool, state) -> tuple:
        return view_key(key, request, (composite, preintegrate, self.bake_illumination,
                                       state.cache_keys() if state is not None else ()))

    def _average(self, res: _Resident, key: str, request: RenderRequest, state, composite: str,
                 preintegrate: bool, steps_left: int, deferred: bool, in_time,
                 timings: dict) -> tuple[np.ndarray, int]:
        """The still view's mean after this request's passes: every one left for `converge`, else
        one if a refinement step is left over from the illumination (none while refinement is
        deferred; idle time casts the rest, so a frame costs at most the one pass it always did),
        and always one when the view has none yet.  (rgba, the passes in it)."""
        view = self._view_average = self.averages.view(
            self._view_key(key, request, composite, preintegrate, state), request.height, request.width)
        left = self.averages.frames - view.count
        passes = left if request.converge else 0 if deferred else min(left, steps_left, 1)
        cast_ms = read_ms = 0.0
        cast = 0
        for _ in range(max(passes, 1 if view.count == 0 else 0)):
            if view.count > 0 and not in_time():
                break
            t = time.perf_counter()
            target = self._cast(res, key, pass_request(request, view.count), state, composite, preintegrate,
                                self.bake_illumination)
            t1 = time.perf_counter()
            self.averages.add(view, read_rgba(target))
            cast_ms, read_ms, cast = cast_ms + (t1 - t) * 1e3, read_ms + (time.perf_counter() - t1) * 1e3, cast + 1
        if cast:  # the idle slices of this view start from what its rows cost here
            self._idle_row_ms = cast_ms / (cast * request.height)
        t = time.perf_counter()
        rgba = view.mean().copy()
        timings["raycast"] = cast_ms
        timings["readback"] = read_ms + (time.perf_counter() - t) * 1e3  # with the sum and the mean
        return rgba, view.count

    def _cast(self, res: _Resident, key: str, request: RenderRequest, state, composite: str,
              preintegrate: bool, bake: bool, target=None, rows=None) -> moderngl.Texture:
        gradient = None
        self.budget.pin(self._frame_items(key, request, state, _reads_gradient(request, composite)))
        if _reads_gradient(request, composite):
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
                                    composite=composite, preintegrate=preintegrate, baked=baked, prelit=prelit,
                                    target=target, rows=rows)
        self.ctx.memory_barrier()
        self.ctx.finish()
        return target

    # --- exposure of the ambient (LAO) light ------------------------------
    def _normalised_shading(self, key: str, request: RenderRequest, state) -> tuple[Shading, float | None]:
        """The request's shading with its terms' gains (_term_gains: the LAO gain) and the exposure
        matched to diffuse's (_matched_exposure); returns (shading, ms spent measuring or None)."""
        shading, lao_ms = self._term_gains(key, request, state)
        if shading is not request.shading:
            request = replace(request, shading=shading)
        shading, exposure_ms = self._matched_exposure(key, request, state)
        spent = [ms for ms in (lao_ms, exposure_ms) if ms is not None]
        return shading, (sum(spent) if spent else None)

    def _term_gains(self, key: str, request: RenderRequest, state) -> tuple[Shading, float | None]:
        """The request's shading with the gain of each of its state's terms that has one (a
        `gain_field`: the LAO's `lao_gain`), which keeps the picture as bright as `diffuse`.

        LAO is ambient light attenuated by the material around a point: in semi-transparent
        tissue (an MR head's skin, soft tissue in CT) every point the ray sees is occluded in
        most directions, so LAO times the diffuse light is much darker than the diffuse picture
        (MR head: about half), however well a flat surface would be lit.  The gain is measured
        per LAO state, as the ratio of the mean luminance of small probe frames of `diffuse`
        and of the mode with the raw LAO (AMBIENT_PROBE_VIEWS around the volume; the mode's
        `gain_probe` where it names another: gain_probes()), so the depth cues stay and the
        overall brightness is the diffuse picture's; Shading.lao_gain multiplies it.  Before the
        LAO has a first direction the gain is 1; it is measured again once the LAO has
        converged.  Returns (shading, ms spent measuring or None)."""
        shading, measure_ms = request.shading, None
        if state is None:
            return shading, None
        for term in state.terms():
            if term.gain_field is None or not term.started:
                continue
            if term.gains is None or (term.converged and not term.gains_converged):
                # from the first directions, then again from the converged term
                t = time.perf_counter()
                term.set_gains(self._measure_gains(key, request, term))
                measure_ms = (measure_ms or 0.0) + (time.perf_counter() - t) * 1e3
            gain = term.gains[MODES[request.mode].gain_probe or request.mode]
            shading = replace(shading, **{term.gain_field: getattr(shading, term.gain_field) * gain})
        return shading, measure_ms

    def _matched_exposure(self, key: str, request: RenderRequest, state) -> tuple[Shading, float | None]:
        """The request's shading (LAO gain applied) with its exposure matched to `diffuse` for a
        mode with `exposure_from_diffuse` (global, scattering).  Such a mode lights a lit opaque
        surface with the full light, without diffuse's cosine: CT-AAA's near-white bone turned
        white.  The gain is the ratio of the mean luminance of probe frames of `diffuse` and of
        the mode seen from the light's side (at PROBE_EXPOSURE, so that saturation does not hide
        the difference), at most 1 (a mode darker than diffuse stays as dark as its shadows make
        it); measured per state once its shadow exists and again once it has converged.
        Returns (shading, ms spent measuring or None)."""
        if state is None or not MODES[request.mode].exposure_from_diffuse:
            return request.shading, None
        ident = (key, request.mode, request.tf.key, state.cache_keys())
        known = self._exposure_gains.get(ident)
        converged = state.refinement.converged
        measure_ms = None
        stored_as = ("exposure", request.mode, request.tf.key)
        if known is None and converged and self._persist is not None:  # measured by an earlier process?
            stored = self._persist.load_gain(state, stored_as)
            if stored is not None:
                known = self._exposure_gains[ident] = (stored, True)
        if known is None or (converged and not known[1]):
            t = time.perf_counter()
            # seen from the light's side, where the two differ: diffuse lights both sides of a surface
            az, el = request.light.azimuth, max(-60.0, min(60.0, request.light.elevation))
            lum = self._probe_luminance(key, request, state, ("diffuse", request.mode),
                                        ((az, el), (az - 45.0, el), (az + 45.0, el)),
                                        replace(request.shading, exposure=PROBE_EXPOSURE))
            gain = 1.0 if lum[request.mode] <= 0.0 else min(1.0, max(lum["diffuse"] / lum[request.mode],
                                                                      1.0 / MAX_AMBIENT_GAIN))
            known = (gain, converged)
            self._exposure_gains[ident] = known
            if converged and self._persist is not None:
                self._persist.save_gain(state, stored_as, gain)
            self._exposure_gains.move_to_end(ident)
            while len(self._exposure_gains) > EXPOSURE_GAINS_KEPT:
                self._exposure_gains.popitem(last=False)
            measure_ms = (time.perf_counter() - t) * 1e3
        return replace(request.shading, exposure=request.shading.exposure * known[0]), measure_ms

    def _measure_gains(self, key: str, request: RenderRequest, term) -> dict[str, float]:
        """{probe mode: gain} of a term with a gain (_term_gains), for every mode gain_probes() lists,
        from probes of a state of the term alone with the gain at 1."""
        probes = gain_probes(term.name)
        own = self.illumination.state(self._resident(key).gpu, request.tf, request.illumination,
                                      request.light.direction,
                                      frozenset({term.name}), request.illumination_box)
        lum = self._probe_luminance(key, request, own, ("diffuse", *probes), AMBIENT_PROBE_VIEWS,
                                    replace(request.shading, **{term.gain_field: 1.0}))
        if lum["diffuse"] <= 0.0:
            return dict.fromkeys(probes, 1.0)  # nothing visible: nothing to match
        return {m: float(np.clip(lum["diffuse"] / max(lum[m], 1e-9), 1.0 / MAX_AMBIENT_GAIN, MAX_AMBIENT_GAIN))
                for m in probes}

    def _probe_luminance(self, key: str, request: RenderRequest, state, modes, views, shading) -> dict[str, float]:
        """{mode: summed luminance} of small probe frames of `request`'s volume and TF from `views`
        ((azimuth, elevation) pairs) with `shading`, `diffuse` without illumination, the other
        modes with `state`'s: what the LAO gain and the matched exposure compare; a large volume's
        at a coarser step (levels.probe_sampling: 7.9 s of probes on a 512x512x1100 CT)."""
        res = self._resident(key)
        lum = dict.fromkeys(modes, 0.0)
        samples = max(MIN_SAMPLES_PER_VOXEL, request.samples_per_voxel * probe_sampling(res.gpu.shape))
        for azimuth, elevation in views:
            for mode in modes:
                probe = replace(request, mode=mode, width=AMBIENT_PROBE_SIZE, height=AMBIENT_PROBE_SIZE,
                                camera=Camera(azimuth=azimuth, elevation=elevation), shading=shading, seed=1,
                                background=(0.0, 0.0, 0.0, 1.0), refine_steps=0, converge=False,
                                samples_per_voxel=samples)
                target = self._cast(res, key, probe, None if mode == "diffuse" else state, "dvr", True, False)
                lum[mode] += float((read_rgba(target)[..., :3].astype(np.float64) @ LUMA).sum())
        return lum

    def refine_idle(self, budget_ms: float) -> bool:
        """Idle work, about `budget_ms` of it: refine the most recently used illumination state;
        once it has converged, bake its pre-lit volume for the camera frames to come; then cast
        the latest still view's averaged passes, a slice of rows at a time.  False when nothing
        is left.  Before all that, the stored level of a large volume is uploaded behind its first."""
        self.budget.begin(self._recent_items)  # the latest frame's parts stay; the slice pins what it touches
        for key, res in reversed(self._volumes.items()):  # the most recently used first
            if res.pending is not None:
                self._advance_level(key, res, budget_ms)
                return True
        state, refused = self._recent, False
        if state is not None:
            try:
                if self._refine_idle(state, budget_ms):
                    return True
            except StateEvicted:  # the memory budget released it for later frames' states
                self._recent = None
            except OverBudget:  # its next step does not fit (the next frame that asks for it says so)
                self._recent, refused = None, True
        if refused:
            self.budget.release_dropped()  # what the step had half built
        if not self._averaging_pending():
            return False
        quiet = time.perf_counter() - self._last_frame_end
        if quiet < AVERAGING_QUIET_S:
            # The averaged passes serve one view: while frames keep coming (other viewers, a
            # drag) they would delay them and be superseded.  Wait for a quiet spell, a short
            # sleep at a time, so that a frame arriving meanwhile waits no longer than that.
            time.sleep(min(AVERAGING_WAIT_S, AVERAGING_QUIET_S - quiet))
            return True
        try:
            return self._average_idle(budget_ms)
        except (StateEvicted, OverBudget):
            self._view = None
            return False

    def _refine_idle(self, state, budget_ms: float) -> bool:
        """A slice of the state's refinement or of its pre-lit bake; False when neither is left."""
        if state.refinement.converged:
            if self._persist is not None and self._persist.save(state):
                return True  # its parts go to the store first (a restarted replica's first frames)
            if not self._prelit_pending():
                return False
            # Bake the pre-lit volume for the camera frames to come, a slice at a time.
            more = self._baked.bake_prelit_slice(state, *self._recent_look, budget_ms)
            self.budget.enforce(self._recent_items)
            return more or not self._prelit_pending()  # finished now: the averaged passes come next
        deadline = time.perf_counter() + budget_ms / 1e3
        while not state.refinement.converged and time.perf_counter() < deadline:
            state.refine(budget_ms)
        self.ctx.finish()
        self.budget.enforce(self._recent_items)
        return True

    def _average_idle(self, budget_ms: float) -> bool:
        """Rows of the latest still view's next averaged pass, bands of them until `budget_ms` is
        spent (so a frame that arrives waits about a slice, never a whole pass); the pass joins
        the average once its last row is cast.  False when the view has all its passes."""
        v = self._view
        if v is None or not self._averaging_pending():
            return False
        deadline = time.perf_counter() + budget_ms / 1e3
        res = self._resident(v.key)
        shading, _ = self._normalised_shading(v.key, v.request, v.state)
        request = replace(v.request, shading=shading)
        view = self._view_average = self.averages.view(
            self._view_key(v.key, request, v.composite, v.preintegrate, v.state), request.height, request.width)
        if self.averages.done(view):
            return False
        w, h = request.width, request.height
        if self._idle_target is None or self._idle_target.size != (w, h):
            self._release_idle_target()
            self._idle_target = self.ctx.texture((w, h), 4, dtype="f1")
        same = self._idle_pass is not None and self._idle_pass[:2] == (view, view.count)
        row = self._idle_pass[2] if same else 0
        one = pass_request(request, view.count)
        group = self.raycaster.local_size[1]
        while row < h:
            # as many rows as the budget allows at the last slices' cost (a work group's rows at least)
            left_ms = max(0.0, (deadline - time.perf_counter()) * 1e3)
            n = min(self.raycaster.band_rows, max(group, int(left_ms / self._idle_row_ms) // group * group))
            t = time.perf_counter()
            self._cast(res, v.key, one, v.state, v.composite, v.preintegrate, self.bake_illumination,
                       target=self._idle_target, rows=(row, row + n))
            row += n
            per_row = (time.perf_counter() - t) * 1e3 / n
            self._idle_row_ms += IDLE_COST_SMOOTHING * (per_row - self._idle_row_ms)
            if time.perf_counter() >= deadline:
                break
        self._idle_pass = (view, view.count, row)
        if row >= h:
            self.averages.add(view, read_rgba(self._idle_target))
            self._idle_pass = None
            if self.averages.done(view):
                self._release_idle_target()  # nothing left to cast into it
        items = self._frame_items(v.key, request, v.state, _reads_gradient(request))
        self.budget.use(items)
        self.budget.enforce(self._recent_items | items)
        return not self.averages.done(view)

    def _averaging_pending(self) -> bool:
        """Whether the latest still view waits for averaged passes: its illumination has converged
        and its pre-lit bake is done, and it has fewer passes than the target (or none yet)."""
        v = self._view
        if v is None or v.key not in self._volumes:
            return False
        if v.state is not None and (not v.state.refinement.converged or
                                    (v.state is self._recent and self._prelit_pending())):
            return False
        return not self.averages.done(self._view_average)

    def idle_pending(self) -> bool:
        """Whether refine_idle has work: the latest state is refining or waits for its bake, or the
        latest still view for averaged passes, or a stored level its upload."""
        if any(res.pending is not None for res in self._volumes.values()):
            return True
        state = self._recent
        if state is not None and (not state.refinement.converged or self._prelit_pending() or
                                  (self._persist is not None and self._persist.pending(state))):
            return True
        return self._averaging_pending()

    def _prelit_pending(self) -> bool:
        state = self._recent
        return (self.bake_illumination and state is not None and self._recent_look is not None
                and self._baked.prelit_pending(state, *self._recent_look))

    def _release_idle_target(self) -> None:
        if self._idle_target is not None:
            self._idle_target.release()
            self._idle_target = None
        self._idle_pass = None

    # --- bookkeeping ----------------------------------------------------
    def gpu_bytes(self) -> int:
        """Every GPU allocation (gpu/memory.py MemoryBudget.used)."""
        return self.budget.used

    def _target_bytes(self) -> int:
        n = self.raycaster.nbytes
        if self._idle_target is not None:
            n += self._idle_target.width * self._idle_target.height * 4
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
            "evictions": dict(self.budget.evictions),
            "illumination_voxels": self.illumination_voxels,
            "cache": cache,
            "illumination_store": self._persist.stats() if self._persist is not None else None,
            "averaged": self.averages.stats(),  # the CPU-side sums of averaged frames (bytes included)
            "gl": describe(self.ctx),
        }

    def close(self) -> None:
        if self._persist is not None:
            self._persist.store.flush(timeout=10.0)  # the parts handed to the writer reach the disk
        if self._baked is not None:
            self._baked.release()
        for res in self._volumes.values():
            self._unload(res)
        self._volumes.clear()
        release_values(self._labels)
        self.raycaster.release()
        self._release_idle_target()
        self.programs.release()
        if self._own_ctx:
            self.ctx.release()
