"""Illumination cache: view-independent illumination states per volume x TF
x parameters x light, refined a step at a time, LRU-evicted under a GPU
memory budget.

Sub-states (each an LRU entry with exact GPU byte accounting), keyed by the
typed keys of voxlight/cache_keys.py (`plan_state`, one rounding rule):

- layout  (LayoutKey: volume, TF, LOD budget): block atlas index + target lists;
- lao     (LAOKey: volume, TF, LAO parameters): LAO atlas + direction buffer;
- shadow  (ShadowKey: volume, TF, shadow grid, segment length, light direction
  rounded to 1e-4 ~ 0.006 deg): dense shadow volume;
- scatter (ScatterKey: volume, TF, scattering parameters, shadow key): scattering atlas.

So a camera change reuses everything, a light change builds a new shadow
and scattering state (LAO kept) and returning to an earlier light is a hit,
and a TF change starts that TF's states afresh.  Entries a state depends on
are always more recently used than the state, so eviction takes dependants
first; evicting an entry takes its dependants with it.  Entries used by the
current request are pinned and never evicted while it is built (the cache
may then stay over budget until the next request).
"""

from __future__ import annotations

import math
import time
import weakref
from collections import OrderedDict
from dataclasses import replace

import moderngl
import numpy as np

from ...cache_keys import (CacheKey, IlluminationConfig, LAOKey, ScatterKey, ShadowKey, StatePlan, plan_state,
                           shadow_grid_dims)
from ...request import IlluminationParams, RefinementState
from ..shaderlib import ProgramCache, set_uniform
from . import passes
from .layout import Layout, atlas_layout, dense_layout
from .sphere import direction_set, fibonacci_set, henyey_greenstein

QUICK_SHADOW_EDGE = 64  # the coarse grid that stands in while a finer one is swept


class StateEvicted(RuntimeError):
    """The sub-state was evicted (or its volume dropped); ask the cache again."""


def _tex_bytes(tex) -> int:
    per = {"f1": 1, "u1": 1, "i1": 1, "f2": 2, "u2": 2, "i2": 2, "nu2": 2, "f4": 4, "u4": 4, "i4": 4}[tex.dtype]
    return int(np.prod(tex.size)) * tex.components * per


class _Entry:
    kind = "entry"

    def __init__(self, key, deps=()):
        self.key = key
        self.deps = tuple(deps)
        self.released = False
        self._objects: list = []

    def own(self, obj):
        self._objects.append(obj)
        return obj

    def replace_own(self, old, new) -> None:
        """`new` takes owned `old`'s place (or keeps its own, if already owned); `old` is released."""
        if new in self._objects:
            self._objects.remove(old)
        else:
            self._objects[self._objects.index(old)] = new
        old.release()

    @property
    def nbytes(self) -> int:
        n = 0
        for obj in self._objects:
            if isinstance(obj, Layout):
                n += obj.nbytes
            elif isinstance(obj, moderngl.Buffer):
                n += obj.size
            else:
                n += _tex_bytes(obj)
        return n

    def check(self):
        if self.released:
            raise StateEvicted(f"illumination {self.kind} state was evicted; call IlluminationCache.state() again")

    def release(self):
        for obj in self._objects:
            obj.release()
        self._objects.clear()
        self.released = True


class _LayoutEntry(_Entry):
    kind = "layout"

    def __init__(self, key, layout: Layout):
        super().__init__(key)
        self.layout = self.own(layout)


class _Progressive(_Entry):
    """A field refined by batches of directions."""

    def __init__(self, key, deps, total_dirs: int, per_step: int):
        super().__init__(key, deps)
        self.total_dirs = int(total_dirs)
        self.per_step = max(1, int(per_step))
        self.done = 0
        self.steps = 0
        self.ms_per_dir: float | None = None
        self.history: list[tuple[int, int, float]] = []  # (step, directions done, ms)

    @property
    def converged(self) -> bool:
        return self.done >= self.total_dirs

    def refinement(self) -> tuple[int, int]:
        """(work done, work in all): one unit a direction, so the total is fixed by the
        parameters whatever size the steps take (they follow the time budget)."""
        return self.done, self.total_dirs


class _LAOEntry(_Progressive):
    kind = "lao"
    # (lao_diffuse / ambient gain, lao gain) that keep the picture as bright as diffuse,
    # measured once by the Renderer (Renderer._normalised_shading)
    ambient_scales: tuple[float, float] | None = None
    ambient_scales_converged = False  # measured on the converged LAO


class _ScatterEntry(_Progressive):
    kind = "scatter"


class _ShadowEntry(_Entry):
    """The shadow volume of one light direction (`grid`, `tex`).  Swept in one step without a
    time budget; with one, the first step sweeps a coarse `quick` grid (a few ms) that stands
    in while later steps sweep the full grid a budget's worth of slices at a time."""

    kind = "shadow"

    def __init__(self, key, deps=()):
        super().__init__(key, deps)
        self.built = False  # `tex` is complete
        self.unshadowed = False  # `tex` is 1 everywhere: what a frame before the first step reads
        self.steps = 0
        self.quick: tuple[Layout, moderngl.Texture3D] | None = None
        self.sweep: passes.ShadowSweep | None = None
        self.ms_per_slice: float | None = None
        self.surface: list | None = None  # [texture, next cell] of the resampling in progress
        self.ms_per_cell: float | None = None
        self.build_ms: dict[str, float] = {}

    def refinement(self) -> tuple[int, int]:
        # one unit: the whole shadow volume (a sweep with a time budget may take several steps)
        return int(self.built), 1

    def lookup(self) -> tuple[moderngl.Texture3D, tuple[int, int, int]] | None:
        """The shadow texture the frame reads now and its grid: the full one once complete,
        else the quick one; before the first step the full one if it was filled with 1
        (`unshadowed`), else None."""
        if self.built:
            return self.tex, self.dims
        if self.quick is not None:
            return self.quick[1], self.quick[0].dims
        if self.unshadowed:
            return self.tex, self.dims
        return None

    @property
    def nbytes(self) -> int:
        return super().nbytes + (self.sweep.nbytes if self.sweep is not None else 0)

    def drop_progress(self) -> None:
        """Free what only the sweep in progress needs (the quick grid, the slice textures)."""
        if self.sweep is not None:
            self.sweep.release()
            self.sweep = None
        if self.quick is not None:
            for obj in self.quick:
                self._objects.remove(obj)
                obj.release()
            self.quick = None

    def release(self):
        if self.sweep is not None:
            self.sweep.release()
            self.sweep = None
        self.quick = None
        super().release()


class IlluminationCache:
    """Per-context cache of illumination states (one render thread owns it)."""

    def __init__(self, ctx: moderngl.Context, programs: ProgramCache, budget_bytes: int,
                 config: IlluminationConfig | None = None, *, lao_directions_per_step: int = 4,
                 scatter_directions_per_step: int = 1, shadow_bias_cells: float = 1.0, **config_overrides):
        """`config`: the settings that enter the keys; `config_overrides` replace fields of it
        (lod_budget_voxels=..., lao_contribution=...)."""
        self.ctx = ctx
        self.programs = programs
        self.budget_bytes = int(budget_bytes)
        self.config = replace(config or IlluminationConfig(), **config_overrides)
        self.lao_directions_per_step = lao_directions_per_step
        self.scatter_directions_per_step = scatter_directions_per_step
        self.shadow_bias_cells = float(shadow_bias_cells)
        self._entries: OrderedDict[CacheKey, _Entry] = OrderedDict()
        self._volumes: dict[int, weakref.ref] = {}  # id -> the VolumeGPU it stands for
        self._hits = self._misses = self._evictions = 0

    @property
    def lod_budget_voxels(self) -> int | None:
        return self.config.lod_budget_voxels

    @property
    def lao_offset_voxels(self) -> float:
        return self.config.lao_offset_voxels

    @property
    def shadow_method(self) -> str:
        return self.config.shadow_method

    def quick_shadow_dims(self, vgpu, dims) -> tuple[int, int, int] | None:
        """The coarse grid swept first while `dims` is swept over several steps (None when
        `dims` is hardly larger)."""
        quick = shadow_grid_dims(vgpu.shape, vgpu.extent_mm, QUICK_SHADOW_EDGE)
        return quick if np.prod(dims) > 4 * np.prod(quick) else None

    def shadow_bias_mm(self, vgpu, dims) -> float:
        """How far the shadow lookup moves towards the light on a grid of `dims`: shadow_bias_cells
        of its cells less the volume's own voxel.  A grid coarser than the volume darkens a
        surface with the cell it shares with the material behind it (shadow acne); one at the
        volume's resolution needs no bias."""
        cell = float(np.linalg.norm(np.asarray(vgpu.extent_mm, np.float64) / np.asarray(dims, np.float64)))
        voxel = float(np.linalg.norm(vgpu.spacing))
        return self.shadow_bias_cells * max(0.0, cell - voxel) / math.sqrt(3.0)

    # ------------------------------------------------------------ lookup
    def state(self, vgpu, tf, params: IlluminationParams, light_dir: np.ndarray,
              needs: frozenset[str]) -> "IlluminationState":
        vid = id(vgpu)
        plan = plan_state(vid, vgpu, tf.key, params, light_dir, needs, self.config)
        known = self._volumes.get(vid)
        if known is not None and known() is not vgpu:  # a new volume reusing a dead one's id
            self.drop_volume(vid)
        self._volumes[vid] = weakref.ref(vgpu)
        pinned: set = set()
        layout_e = lao_e = shadow_e = scatter_e = None
        if plan.layout is not None:
            layout_e = self._get(plan.layout, lambda k: _LayoutEntry(k, self._build_layout(vgpu, tf)), pinned,
                                 count=False)
        if plan.lao is not None:
            lao_e = self._get(plan.lao, lambda k: self._new_lao(k, layout_e, params, plan, vgpu, tf), pinned)
        if plan.shadow is not None:
            shadow_e = self._get(plan.shadow, lambda k: self._new_shadow(k, plan), pinned)
        if plan.scatter is not None:
            scatter_e = self._get(plan.scatter,
                                  lambda k: self._new_scatter(k, layout_e, shadow_e, params, plan, vgpu, tf), pinned)
        # dependencies more recent than dependants
        for e in (lao_e, scatter_e, shadow_e, layout_e):
            if e is not None:
                self._entries.move_to_end(e.key)
        self._evict(pinned)
        return IlluminationState(self, vgpu, tf, frozenset(needs), layout_e, lao_e, shadow_e, scatter_e)

    def _get(self, key, factory, pinned, count=True):
        entry = self._entries.get(key)
        if entry is None:
            if count:
                self._misses += 1
            entry = factory(key)
            self._entries[key] = entry
        elif count:
            self._hits += 1
        pinned.add(key)
        pinned.update(entry.deps)
        return entry

    # ------------------------------------------------------------ builders
    def _build_layout(self, vgpu, tf) -> Layout:
        lod = vgpu.blocks.levels_of_detail(tf, self.lod_budget_voxels, spacing=vgpu.spacing)
        return atlas_layout(self.ctx, vgpu.blocks.block, lod, vgpu.shape, spacing=vgpu.spacing)

    def _surface_shift(self, e: _Entry, vgpu, tf, plan: StatePlan):
        """The layout's cells' moves to their surface points (passes.surface_shift), owned by e."""
        shift = passes.surface_shift(self.programs, vgpu, tf, e.layout, plan.surface_offset_mm,
                                     plan.classify_filter_mm)
        return e.own(shift) if shift is not None else None

    def _new_lao(self, key: LAOKey, layout_e, params, plan: StatePlan, vgpu, tf):
        e = _LAOEntry(key, (layout_e.key,), params.lao_directions, self.lao_directions_per_step)
        e.layout = layout_e.layout
        comps, dtype, fmt = passes.lao_format(params.emission)
        e.fmt = fmt
        e.tex = e.own(e.layout.texture(self.ctx, comps, dtype))
        e.dirs = passes.direction_table(direction_set(params.lao_directions))
        e.params = dict(radius_mm=plan.radius_mm, step_mm=plan.step_mm, offset_mm=plan.offset_mm,
                        uniform_contribution=key.contribution == "uniform",
                        emission=bool(params.emission), emission_strength=float(params.emission_strength),
                        emission_threshold=float(self.config.emission_threshold),
                        filter_mm=plan.classify_filter_mm, surface_offset_mm=plan.surface_offset_mm,
                        surface_shift=self._surface_shift(e, vgpu, tf, plan))
        passes.fill(self.programs, e.layout, e.tex, 1.0, fmt)
        return e

    def _new_shadow(self, key: ShadowKey, plan: StatePlan):
        e = _ShadowEntry(key)
        e.grid = e.own(dense_layout(self.ctx, key.dims))
        e.tex = e.own(e.grid.texture(self.ctx, 1, "f2"))
        e.light, e.segment_mm, e.step_mm, e.dims = plan.light.copy(), plan.segment_mm, plan.step_mm, key.dims
        e.filter_mm, e.surface_offset_mm = plan.classify_filter_mm, plan.surface_offset_mm
        return e

    def _new_scatter(self, key: ScatterKey, layout_e, shadow_e, params, plan: StatePlan, vgpu, tf):
        e = _ScatterEntry(key, (layout_e.key, shadow_e.key), params.scatter_directions,
                          self.scatter_directions_per_step)
        e.layout = layout_e.layout
        e.shadow = shadow_e
        dirs = fibonacci_set(params.scatter_directions, pole=shadow_e.light)
        w = henyey_greenstein(dirs @ shadow_e.light, params.anisotropy)
        w = w / w.mean()  # scale-free; only ratios matter
        e.weights = w
        e.cum = np.concatenate([[0.0], np.cumsum(w)])
        e.tex = e.own(e.layout.texture(self.ctx, 1, "f2"))
        e.dirs = passes.direction_table(dirs, w)
        e.radius_mm, e.step_mm = plan.radius_mm, plan.step_mm
        e.filter_mm, e.surface_offset_mm = plan.classify_filter_mm, plan.surface_offset_mm
        e.surface_shift = self._surface_shift(e, vgpu, tf, plan)
        passes.fill(self.programs, e.layout, e.tex, 0.0)
        return e

    # ------------------------------------------------------------ eviction
    def _evict(self, pinned: set) -> None:
        while self.nbytes > self.budget_bytes:
            victim = next((k for k in self._entries if k not in pinned), None)
            if victim is None:
                return
            self._drop(victim)

    def _drop(self, key, count=True) -> None:
        entry = self._entries.pop(key, None)
        if entry is None:
            return
        for k in [k for k, e in self._entries.items() if key in e.deps]:
            self._drop(k, count)
        entry.release()
        if count and entry.kind != "layout":
            self._evictions += 1

    def drop_volume(self, vgpu) -> None:
        """Release every state of a volume (a VolumeGPU, or its id)."""
        vid = vgpu if isinstance(vgpu, int) else id(vgpu)
        self._volumes.pop(vid, None)
        for key in [k for k in self._entries if k.volume == vid]:
            self._drop(key, count=False)

    def entries(self) -> list[tuple[CacheKey, int]]:
        """(key, GPU bytes) of every cached part, least recently used first."""
        return [(k, e.nbytes) for k, e in self._entries.items()]

    def evict(self, key: CacheKey) -> None:
        """Drop one part (and what depends on it) for the renderer's memory budget."""
        self._drop(key)

    def clear(self) -> None:
        for key in list(self._entries):
            self._drop(key, count=False)

    release = clear

    @property
    def nbytes(self) -> int:
        return sum(e.nbytes for e in self._entries.values())

    def stats(self) -> dict:
        kinds: dict[str, int] = {}
        for e in self._entries.values():
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        return {"hits": self._hits, "misses": self._misses, "evictions": self._evictions,
                "bytes": self.nbytes, "budget_bytes": self.budget_bytes, "entries": kinds}

    def touch(self, state: "IlluminationState") -> None:
        for e in (state._lao, state._scatter, state._shadow, state._layout):
            if e is not None and e.key in self._entries:
                self._entries.move_to_end(e.key)


class IlluminationState:
    """The illumination one request needs; refine() advances every component one step."""

    def __init__(self, cache: IlluminationCache, vgpu, tf, needs, layout_e, lao_e, shadow_e, scatter_e):
        self.cache = cache
        self.vgpu = vgpu
        self.tf = tf
        self.needs = needs
        self._layout, self._lao, self._shadow, self._scatter = layout_e, lao_e, shadow_e, scatter_e
        self.last_timings_ms: dict[str, float] = {}

    def _parts(self):
        return [e for e in (self._shadow, self._scatter, self._lao) if e is not None]

    # ------------------------------------------------------------ progress
    @property
    def refinement(self) -> RefinementState:
        step = total = 0
        for e in self._parts():
            s, t = e.refinement()
            step, total = step + s, total + t
        return RefinementState(step, total)

    @property
    def converged(self) -> bool:
        return self.refinement.converged

    def refine(self, budget_ms: float | None = None) -> RefinementState:
        """One refinement step of every unconverged component: the shadow volume (once), one batch
        of scattering directions, and a batch of LAO directions sized to what is left of
        `budget_ms` (timed with ctx.finish(); None: the cache's fixed directions per step)."""
        for e in self._parts():
            e.check()
        ctx = self.cache.ctx
        t_start = time.perf_counter()
        timings: dict[str, float] = {}
        sh = self._shadow
        if sh is not None and not sh.built:
            self._shadow_step(timings, budget_ms)
        sc = self._scatter
        # In-scattering reads the shadow at its sphere's points: a direction folded in while the
        # quick grid stood in would keep the quick grid's coarse shadow in the converged light.
        if sc is not None and not sc.converged and sc.shadow.built:
            t0 = time.perf_counter()
            n = min(sc.per_step, sc.total_dirs - sc.done)
            passes.scatter(self.cache.programs, self.vgpu, self.tf, sc.layout, sc.tex, sc.shadow.lookup()[0], sc.dirs,
                           sc.done, n, sc.cum[sc.done], sc.cum[sc.done + n], sc.radius_mm, sc.step_mm,
                           filter_mm=sc.filter_mm, surface_offset_mm=sc.surface_offset_mm,
                           surface_shift=sc.surface_shift)
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            sc.done += n
            sc.steps += 1
            sc.ms_per_dir = ms / n
            sc.history.append((sc.steps, sc.done, ms))
            timings["scatter"] = ms
        lao = self._lao
        if lao is not None and not lao.converged:
            left = None if budget_ms is None else budget_ms - (time.perf_counter() - t_start) * 1e3
            timings["lao"] = self._lao_step(lao, left)
        self.cache.touch(self)
        self.last_timings_ms = timings
        return self.refinement

    def _shadow_step(self, timings, budget_ms: float | None) -> None:
        sh = self._shadow
        ctx, progs, cache = self.cache.ctx, self.cache.programs, self.cache
        t0 = time.perf_counter()
        sh.steps += 1
        if cache.shadow_method == "piecewise":
            self._build_piecewise(timings)
            return
        if sh.sweep is None:
            quick_dims = cache.quick_shadow_dims(self.vgpu, sh.dims)
            if budget_ms is None or quick_dims is None:  # the whole grid now
                passes.shadow_sweep(progs, self.vgpu, self.tf, sh.grid, sh.tex, sh.light, sh.step_mm, sh.filter_mm)
                sh.tex = self._surface_shadow(sh, sh.grid, sh.tex)
                ctx.finish()
                sh.built = True
                sh.build_ms = {"shadow_sweep": (time.perf_counter() - t0) * 1e3}
                timings.update(sh.build_ms)
                return
            # A coarse grid first (a few ms): frames right after a light change stay quick.
            grid = sh.own(dense_layout(ctx, quick_dims))
            tex = sh.own(grid.texture(ctx, 1, "f2"))
            passes.shadow_sweep(progs, self.vgpu, self.tf, grid, tex, sh.light, sh.step_mm, sh.filter_mm)
            tex = self._surface_shadow(sh, grid, tex)
            ctx.finish()
            sh.quick = (grid, tex)
            sh.sweep = passes.ShadowSweep(progs, self.vgpu, self.tf, sh.grid, sh.tex, sh.light, sh.step_mm,
                                          sh.filter_mm)
            ms = (time.perf_counter() - t0) * 1e3
            # the full grid's slices cost about what its cells cost at the quick grid's rate
            sh.ms_per_slice = ms * sh.sweep.items / float(np.prod(quick_dims))
            sh.build_ms = {"shadow_quick": ms}
            timings["shadow_quick"] = ms
            return
        if not sh.sweep.done:
            n = max(1, int(budget_ms // sh.ms_per_slice)) if budget_ms is not None else None
            sh.sweep.run(n)
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            sh.ms_per_slice = ms / max(1, n if n is not None else sh.sweep.total)
            sh.build_ms["shadow_sweep"] = sh.build_ms.get("shadow_sweep", 0.0) + ms
            timings["shadow_sweep"] = ms
            if sh.sweep.done:
                sh.sweep.release()  # (the object stays: it says the sweep is done)
            if budget_ms is not None:
                return
        self._surface_step(timings, budget_ms)

    def _surface_step(self, timings, budget_ms: float | None) -> None:
        """After a sweep over several steps: the full grid resampled at the surface points
        (passes.shadow_surface) a budget's worth of cells a step, the quick grid standing in
        until the last; then the shadow is built."""
        sh = self._shadow
        ctx = self.cache.ctx
        total = int(np.prod(sh.dims))
        if sh.surface_offset_mm > 0.0:
            if sh.surface is None:
                sh.surface = [sh.own(sh.grid.texture(ctx, 1, "f2")), 0]
                # its cells cost about twice a swept cell (measured on the CT head, llvmpipe)
                sh.ms_per_cell = 2.0 * sh.ms_per_slice / max(1, sh.sweep.items)
            out, first = sh.surface
            n = total if budget_ms is None else max(1 << 14, int(budget_ms / max(sh.ms_per_cell, 1e-9)))
            end = min(total, first + n)
            t0 = time.perf_counter()
            passes.shadow_surface(self.cache.programs, self.vgpu, self.tf, sh.grid, sh.tex, sh.surface_offset_mm,
                                  sh.filter_mm, out=out, span=(first, end))
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            sh.ms_per_cell = ms / (end - first)
            sh.build_ms["shadow_surface"] = sh.build_ms.get("shadow_surface", 0.0) + ms
            timings["shadow_surface"] = ms
            sh.surface[1] = end
            if end < total:
                return
            sh.replace_own(sh.tex, out)
            sh.tex = out
            sh.surface = None
        sh.built = True
        sh.drop_progress()

    def _surface_shadow(self, sh: _ShadowEntry, grid: Layout, tex):
        """`tex` (owned by sh) resampled at each cell's surface point (passes.shadow_surface);
        the new texture takes the old one's place among sh's objects."""
        out = passes.shadow_surface(self.cache.programs, self.vgpu, self.tf, grid, tex, sh.surface_offset_mm,
                                    sh.filter_mm)
        if out is not tex:
            sh.replace_own(tex, out)
        return out

    def _build_piecewise(self, timings) -> None:
        sh = self._shadow
        ctx, progs = self.cache.ctx, self.cache.programs
        seg_tex = sh.grid.texture(ctx, 1, "f4")
        try:
            t0 = time.perf_counter()
            passes.shadow_segments(progs, self.vgpu, self.tf, sh.grid, seg_tex, sh.light, sh.segment_mm,
                                   sh.step_mm, sh.filter_mm)
            ctx.finish()
            t1 = time.perf_counter()
            passes.shadow_composite(progs, self.vgpu, sh.grid, seg_tex, sh.tex, sh.light, sh.segment_mm)
            ctx.finish()
            t2 = time.perf_counter()
        finally:
            seg_tex.release()
        sh.tex = self._surface_shadow(sh, sh.grid, sh.tex)
        sh.built = True
        sh.build_ms = {"shadow_local": (t1 - t0) * 1e3, "shadow_global": (t2 - t1) * 1e3}
        timings.update(sh.build_ms)

    def _lao_step(self, e: _LAOEntry, budget_left: float | None) -> float:
        ctx = self.cache.ctx
        spent = 0.0
        ran = 0
        while not e.converged:
            left = e.total_dirs - e.done
            if budget_left is None:
                n = min(e.per_step, left)
            elif e.ms_per_dir is None:
                n = 1
            else:
                n = min(left, int((budget_left - spent) // max(e.ms_per_dir, 1e-6)))
                if ran == 0:
                    n = max(n, 1)
            if n <= 0:
                break
            t0 = time.perf_counter()
            passes.lao(self.cache.programs, self.vgpu, self.tf, e.layout, e.tex, e.dirs, e.done, n, **e.params)
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            e.ms_per_dir = ms / n if e.ms_per_dir is None else 0.5 * (e.ms_per_dir + ms / n)
            e.done += n
            ran += n
            spent += ms
            if budget_left is None:
                break
        if budget_left is not None and ran:
            e.per_step = max(1, ran)  # the estimate of the remaining steps follows the budget
        e.steps += 1
        e.history.append((e.steps, e.done, spent))
        return spent

    def converge(self) -> RefinementState:
        while not self.converged:
            self.refine()
        return self.refinement

    # ------------------------------------------------------------ ray caster interface
    def cache_keys(self) -> tuple:
        """The keys of the cached parts this state combines (identifies its textures)."""
        return tuple(e.key for e in (self._layout, self._lao, self._shadow, self._scatter) if e is not None)

    def defines(self) -> dict:
        d = {}
        if self._lao is not None:
            d["HAS_LAO"] = 1
            if self._lao.params["emission"]:
                d["LAO_RGB"] = 1
        if self._shadow is not None:
            d["HAS_SHADOW"] = 1
        if self._scatter is not None:
            d["HAS_SCATTER"] = 1
        return d

    def bind(self, program, first_unit: int) -> int:
        """Bind the textures to units first_unit.. and set illumination.glsl's uniforms; next free unit."""
        set_u = set_uniform
        unit = first_unit
        for e in self._parts():
            e.check()
        if self._layout is not None:
            lay = self._layout.layout
            lay.index.use(unit)
            set_u(program, "u_illum_index", unit)
            unit += 1
            set_u(program, "u_illum_voxels", tuple(float(v) for v in lay.grid))
            set_u(program, "u_illum_block", float(lay.block))
            set_u(program, "u_illum_atlas_size", tuple(float(v) for v in lay.dims))
        if self._lao is not None:
            self._lao.tex.use(unit)
            set_u(program, "u_lao_atlas", unit)
            unit += 1
        if self._shadow is not None:
            sh = self._shadow
            if sh.lookup() is None:  # a frame asked for no refinement (steps=0) before the first step:
                passes.fill(self.cache.programs, sh.grid, sh.tex, 1.0)  # the light unshadowed, as the LAO is 1
                sh.unshadowed = True
            tex, dims = sh.lookup()
            tex.use(unit)
            set_u(program, "u_shadow_volume", unit)
            offset_mm = sh.light * self.cache.shadow_bias_mm(self.vgpu, dims)
            set_u(program, "u_shadow_offset_tex", tuple(float(v) for v in offset_mm / self.vgpu.extent_mm))
            unit += 1
        if self._scatter is not None:
            self._scatter.tex.use(unit)
            set_u(program, "u_scatter_atlas", unit)
            unit += 1
        return unit

    @property
    def surface_offset_mm(self) -> float:
        """How far outside its surface a point's light is evaluated (IlluminationConfig
        surface_offset_voxels; the reference renders' exact shadows follow it)."""
        part = self._shadow or self._scatter or self._lao
        return float(part.key.surface_offset_mm) if part is not None else 0.0

    @property
    def has_lao(self) -> bool:
        return self._lao is not None

    @property
    def lao_started(self) -> bool:
        """Whether the LAO holds at least one direction (before that it is 1 everywhere)."""
        return self._lao is not None and self._lao.done > 0

    @property
    def lao_converged(self) -> bool:
        return self._lao is not None and self._lao.converged

    @property
    def ambient_scales(self) -> tuple[float, float] | None:
        return self._lao.ambient_scales if self._lao is not None else None

    @ambient_scales.setter
    def ambient_scales(self, value: tuple[float, float]) -> None:
        self._lao.ambient_scales = value
        self._lao.ambient_scales_converged = self._lao.converged

    @property
    def ambient_scales_converged(self) -> bool:
        """Whether the LAO gain was measured on the converged LAO."""
        return self._lao is not None and self._lao.ambient_scales_converged

    # ------------------------------------------------------------ introspection (tests, benchmarks)
    @property
    def layout(self) -> Layout | None:
        return self._layout.layout if self._layout else None

    @property
    def lao_texture(self):
        return self._lao.tex if self._lao else None

    @property
    def shadow_texture(self):
        """The shadow texture frames read now (the quick grid's while the full one is swept)."""
        return self._shadow.lookup()[0] if self._shadow and self._shadow.lookup() else None

    @property
    def scatter_texture(self):
        return self._scatter.tex if self._scatter else None

    def components(self) -> dict:
        """Per-component progress and timings."""
        out = {}
        for name, e in (("lao", self._lao), ("shadow", self._shadow), ("scatter", self._scatter)):
            if e is None:
                continue
            s, t = e.refinement()
            info = {"step": s, "total": t, "bytes": e.nbytes}
            if isinstance(e, _Progressive):
                info.update(directions=e.done, of=e.total_dirs, ms_per_direction=e.ms_per_dir)
            else:
                info.update(e.build_ms)
            out[name] = info
        return out
