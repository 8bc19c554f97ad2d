"""The illumination terms, one class each: what a term keeps on the GPU, how a refinement step
advances it, and how the ray caster reads it.

Each class declares
- its key: `uses` (the parts it is built on) and `plan_key(values, keys)`, a `CacheKey` of the
  fields that change what it computes (a key class of its own, so it never equals another
  part's key); a class registers its plan in voxlight/cache_keys.py (`PART_PLANS`: the core
  keys states without GL, and without a line for any one part) when it is defined, in the
  order of this file (a part after the parts it uses);

- `build()`: its GPU parts, made unbuilt from the state's plan (`textures()` names the ones
  frames read: what a converged term is, e.g. to store it and install it back);
- `step(state, budget, timings)`: one refinement step within a `StepBudget`;
- `refinement()`: (work done, work in all), one unit a direction (the shadow: one in all);
- `defines()` and `bind()`: its variant `#define` and its textures and uniforms for the
  programs that read it (the ray caster, the bakes);
- `lookup`: the GLSL function that reads it, in its own shaders/include/terms/<name>.glsl
  (illumination.glsl includes every file there), compiled under its `#define`
  (tests/test_terms.py checks both are there);
- `intensities`: the frame's `Shading` fields it brings into mode_light() (the bakes' keys);
- `gain_field`: a `Shading` field the renderer scales by a gain it measures per term (LAO's
  `lao_gain`; gpu.renderer.Renderer._term_gains).

`TERMS` lists the classes in the order a step refines them: the order they are defined in (a term
after the ones it reads: scattering reads the shadow), those that fill what is left of the
step's budget (`fills_budget`: LAO) last.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import moderngl
import numpy as np

from ...cache_keys import (LIGHT_DECIMALS, CacheKey, PartPlan, PlanValues, capped_shadow_dims, medium_key,
                           register_part, shadow_grid_dims)
from ...modes import check_terms
from ..memory import texture_bytes
from ..shaderlib import set_uniform
from . import passes
from .layout import Layout, atlas_layout, dense_layout
from .sphere import direction_set, fibonacci_set, henyey_greenstein

QUICK_SHADOW_EDGE = 64  # the coarse grid that stands in while a finer one is swept


class StateEvicted(RuntimeError):
    """The sub-state was evicted (or its volume dropped); ask the cache again."""


class StepBudget:
    """The time of one refinement step: `ms` in all (None: no limit, fixed batches), `left()` what
    remains of it now."""

    def __init__(self, ms: float | None):
        self.ms = ms
        self._start = time.perf_counter()

    def left(self) -> float | None:
        return None if self.ms is None else self.ms - (time.perf_counter() - self._start) * 1e3


PARTS: dict[str, type["Part"]] = {}
"""Every part class by its name (as in voxlight/cache_keys.py PART_PLANS), in the order defined."""


class Part:
    """A cached GPU part of an illumination state (an LRU entry of the cache with exact byte
    accounting: the GL objects it owns).  A class that names itself (`name`) is a part: it is
    registered, with its key plan, when it is defined."""

    name: ClassVar[str] = "part"
    uses: ClassVar[tuple[str, ...]] = ()  # the parts its key and build() take (planned with it)
    term: ClassVar[bool] = False  # an illumination term a mode can name
    counted: ClassVar[bool] = True  # in the cache's hits, misses and evictions

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "name" in cls.__dict__:
            register_part(PartPlan(cls.name, cls.uses, cls.plan_key, term=cls.term))
            PARTS[cls.name] = cls

    @staticmethod
    def plan_key(values: PlanValues, keys: dict) -> CacheKey:
        """Its key from the state's values and the keys of the parts it uses (by name)."""
        raise NotImplementedError

    def __init__(self, key, deps=()):
        self.key = key
        self.deps = tuple(deps)
        self.released = False
        self._objects: list = []

    @property
    def kind(self) -> str:
        return self.name

    @classmethod
    def build(cls, key, deps: dict, cache, plan, params, vgpu, tf) -> "Part":
        """The part for `key`, unbuilt; `deps` are the state's parts made before it (by name)."""
        raise NotImplementedError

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
                n += texture_bytes(obj)
        return n

    def check(self):
        if self.released:
            raise StateEvicted(f"illumination {self.kind} state was evicted; call IlluminationCache.state() again")

    def release(self):
        for obj in self._objects:
            obj.release()
        self._objects.clear()
        self.released = True

    def defines(self) -> dict:
        return {}

    def bind(self, program, unit: int, state) -> int:
        """Bind its textures from `unit` on and set its uniforms; the next free unit."""
        return unit


@dataclass(frozen=True)
class LayoutKey(CacheKey):
    lod_budget_voxels: int | None


class LayoutPart(Part):
    """The block atlas (index texture and target lists) LAO and scattering are stored on."""

    name = "layout"
    counted = False

    @staticmethod
    def plan_key(v, keys) -> LayoutKey:
        return LayoutKey(v.volume_key, v.tf, v.config.lod_budget_voxels)

    def __init__(self, key, layout: Layout):
        super().__init__(key)
        self.layout = self.own(layout)

    def defines(self) -> dict:
        return {"HAS_ILLUM_ATLAS": 1}  # illumination.glsl's atlas lookup, for every term stored on it

    @classmethod
    def build(cls, key, deps, cache, plan, params, vgpu, tf):
        lod = vgpu.blocks.levels_of_detail(tf, cache.lod_budget_voxels, spacing=vgpu.spacing)
        return cls(key, atlas_layout(cache.ctx, vgpu.blocks.block, lod, vgpu.shape, spacing=vgpu.spacing))

    def bind(self, program, unit, state):
        lay = self.layout
        lay.index.use(unit)
        set_uniform(program, "u_illum_index", unit)
        set_uniform(program, "u_illum_voxels", tuple(float(v) for v in lay.grid))
        set_uniform(program, "u_illum_block", float(lay.block))
        set_uniform(program, "u_illum_atlas_size", tuple(float(v) for v in lay.dims))
        return unit + 1


class Term(Part):
    """An illumination term a mode can name (voxlight/modes.py `terms`)."""

    term = True
    define: ClassVar[str]  # its variant #define (HAS_<NAME>)
    lookup: ClassVar[str]  # its function in shaders/include/terms/<name>.glsl
    intensities: ClassVar[tuple[str, ...]] = ()
    gain_field: ClassVar[str | None] = None
    fills_budget: ClassVar[bool] = False  # refined after the others, with what is left of the step's budget
    steps: int = 0

    @property
    def converged(self) -> bool:
        raise NotImplementedError

    @property
    def started(self) -> bool:
        """Whether some of it has been computed (a progressive term: at least one direction)."""
        return self.refinement()[0] > 0

    @property
    def fresh(self) -> bool:
        """Nothing of it has been computed yet."""
        return self.steps == 0 and not self.converged

    def refinement(self) -> tuple[int, int]:
        raise NotImplementedError

    def step(self, state, budget: StepBudget, timings: dict) -> None:
        raise NotImplementedError

    def textures(self) -> dict:
        """Its textures that frames read, by name (what a converged term holds)."""
        return {"light": self.tex}

    def mark_converged(self) -> None:
        """Its textures were written (installed) whole: it is converged."""
        raise NotImplementedError

    def info(self) -> dict:
        """Progress and timings for IlluminationState.components()."""
        s, t = self.refinement()
        return {"step": s, "total": t, "bytes": self.nbytes}

    def defines(self) -> dict:
        return {self.define: 1}


class _Progressive(Term):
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

    def mark_converged(self) -> None:
        self.done = self.total_dirs

    def info(self) -> dict:
        return {**super().info(), "directions": self.done, "of": self.total_dirs,
                "ms_per_direction": self.ms_per_dir}


def _surface_shift(e: Part, cache, vgpu, tf, layout: Layout, plan):
    """The layout's cells' moves to their surface points (passes.surface_shift), owned by e."""
    shift = passes.surface_shift(cache.programs, vgpu, tf, layout, plan.surface_offset_mm, plan.classify_filter_mm,
                                 plan.medium_box)
    return e.own(shift) if shift is not None else None


class _Shift:
    """A term's surface shift, made by its first step: a term installed whole from the store
    (gpu/illumination/persist.py) never steps, and needs neither it nor the extinction it is
    made from (a second of a restarted replica's first frame of the CT head on llvmpipe)."""

    def __init__(self, e: Part, cache, vgpu, tf, plan):
        self._make = lambda: _surface_shift(e, cache, vgpu, tf, e.layout, plan)
        self._made = False
        self._shift = None

    def get(self):
        if not self._made:
            self._shift, self._made, self._make = self._make(), True, None
        return self._shift


@dataclass(frozen=True)
class LAOKey(CacheKey):
    directions: int
    radius_mm: float
    emission: bool
    emission_strength: float  # 0 without emission: it changes nothing then
    contribution: str
    emission_threshold: float  # 0 without emission
    step_mm: float
    offset_mm: float
    surface_offset_mm: float = 0.0
    classify_filter_mm: float = 0.0


@dataclass(frozen=True)
class CroppedLAOKey(LAOKey):
    """An LAOKey of a state whose medium is the crop box (IlluminationParams.crop_light): the
    box's (near, far) corners, 0..1 per axis.  Its own class, so a state without the option keeps
    the key it had before (its repr names stored states, gpu/illumination/persist.py)."""

    medium_box: tuple = ()


class LAO(_Progressive):
    """Local ambient occlusion (passes.lao, lao.comp) on the block atlas: R16F, RGBA16F with
    emission."""

    name = "lao"
    uses = ("layout",)
    define = "HAS_LAO"
    lookup = "ambient_at"
    intensities = ("lao_gain",)
    gain_field = "lao_gain"
    fills_budget = True
    # {probe mode: gain} that keep the picture as bright as diffuse, measured by the Renderer
    gains: dict[str, float] | None = None
    gains_converged = False  # measured on the converged LAO

    @staticmethod
    def plan_key(v, keys) -> LAOKey:
        p, c = v.params, v.config
        emission = bool(p.emission)
        return medium_key(LAOKey, CroppedLAOKey, v, v.volume_key, v.tf, int(p.lao_directions), v.radius_mm, emission,
                          float(p.emission_strength) if emission else 0.0, c.lao_contribution,
                          float(c.emission_threshold) if emission else 0.0, v.step_mm, v.offset_mm,
                          v.surface_offset_mm, v.classify_filter_mm)

    @classmethod
    def build(cls, key, deps, cache, plan, params, vgpu, tf):
        e = cls(key, (deps["layout"].key,), params.lao_directions, cache.lao_directions_per_step)
        e.layout = deps["layout"].layout
        comps, dtype, fmt = passes.lao_format(params.emission)
        e.fmt = fmt
        e.tex = e.own(e.layout.texture(cache.ctx, comps, dtype))
        e.dirs = passes.direction_table(direction_set(params.lao_directions))
        e.params = dict(radius_mm=plan.radius_mm, step_mm=plan.step_mm, offset_mm=plan.offset_mm,
                        uniform_contribution=key.contribution == "uniform",
                        emission=bool(params.emission), emission_strength=float(params.emission_strength),
                        emission_threshold=float(cache.config.emission_threshold),
                        filter_mm=plan.classify_filter_mm, surface_offset_mm=plan.surface_offset_mm,
                        medium_box=plan.medium_box)
        e.shift = _Shift(e, cache, vgpu, tf, plan)
        passes.fill(cache.programs, e.layout, e.tex, 1.0, fmt)
        return e

    def step(self, state, budget, timings):
        """A batch of directions sized to what is left of the budget at the measured cost of a
        direction (at least one), or per_step of them without a budget."""
        ctx = state.cache.ctx
        budget_left = budget.left()
        spent = 0.0
        ran = 0
        while not self.converged:
            left = self.total_dirs - self.done
            if budget_left is None:
                n = min(self.per_step, left)
            elif self.ms_per_dir is None:
                n = 1
            else:
                n = min(left, int((budget_left - spent) // max(self.ms_per_dir, 1e-6)))
                if ran == 0:
                    n = max(n, 1)
            if n <= 0:
                break
            t0 = time.perf_counter()
            passes.lao(state.cache.programs, state.vgpu, state.tf, self.layout, self.tex, self.dirs, self.done, n,
                       surface_shift=self.shift.get(), **self.params)
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            self.ms_per_dir = ms / n if self.ms_per_dir is None else 0.5 * (self.ms_per_dir + ms / n)
            self.done += n
            ran += n
            spent += ms
            if budget_left is None:
                break
        if budget_left is not None and ran:
            self.per_step = max(1, ran)  # the estimate of the remaining steps follows the budget
        self.steps += 1
        self.history.append((self.steps, self.done, spent))
        timings["lao"] = spent

    def set_gains(self, gains: dict[str, float]) -> None:
        self.gains = dict(gains)
        self.gains_converged = self.converged

    def defines(self) -> dict:
        return {self.define: 1, **({"LAO_RGB": 1} if self.params["emission"] else {})}

    def bind(self, program, unit, state):
        self.tex.use(unit)
        set_uniform(program, "u_lao_atlas", unit)
        return unit + 1


@dataclass(frozen=True)
class ShadowKey(CacheKey):
    dims: tuple[int, int, int]
    method: str
    segment_mm: float
    light: tuple[float, float, float] = field(metadata={"decimals": LIGHT_DECIMALS})
    step_mm: float
    surface_offset_mm: float = 0.0
    classify_filter_mm: float = 0.0


@dataclass(frozen=True)
class CroppedShadowKey(ShadowKey):
    """A ShadowKey whose medium is the crop box (as CroppedLAOKey)."""

    medium_box: tuple = ()


class Shadow(Term):
    """The shadow volume of one light direction (`grid`, `tex`).  Swept in one step without a
    time budget; with one, the first step sweeps a coarse `quick` grid (a few ms) that stands
    in while later steps sweep the full grid a budget's worth of slices at a time, then resample
    it at the surface points a budget's worth of cells a step."""

    name = "shadow"
    define = "HAS_SHADOW"
    lookup = "shadow_at"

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

    @staticmethod
    def plan_key(v, keys) -> ShadowKey:
        dims = capped_shadow_dims(v.volume.shape, v.volume.extent_mm, v.params.shadow_size, v.config.shadow_max_cells)
        return medium_key(ShadowKey, CroppedShadowKey, v, v.volume_key, v.tf, dims, v.config.shadow_method,
                          v.segment_mm, tuple(float(c) for c in v.light), v.step_mm, v.surface_offset_mm,
                          v.classify_filter_mm)

    @classmethod
    def build(cls, key, deps, cache, plan, params, vgpu, tf):
        e = cls(key)
        e.grid = e.own(dense_layout(cache.ctx, key.dims))
        e.tex = e.own(e.grid.texture(cache.ctx, 1, "f2"))
        e.light, e.segment_mm, e.step_mm, e.dims = plan.light.copy(), plan.segment_mm, plan.step_mm, key.dims
        e.filter_mm, e.surface_offset_mm = plan.classify_filter_mm, plan.surface_offset_mm
        e.medium_box = plan.medium_box
        return e

    @property
    def converged(self) -> bool:
        return self.built

    def refinement(self) -> tuple[int, int]:
        # one unit: the whole shadow volume (a sweep with a time budget may take several steps)
        return int(self.built), 1

    def lookup_texture(self) -> tuple[moderngl.Texture3D, tuple[int, int, int]] | None:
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

    def info(self) -> dict:
        return {**super().info(), **self.build_ms}

    def mark_converged(self) -> None:
        self.drop_progress()
        self.built = True

    @staticmethod
    def quick_dims(vgpu, dims) -> tuple[int, int, int] | None:
        """The coarse grid swept first while `dims` is swept over several steps (None when
        `dims` is hardly larger)."""
        quick = shadow_grid_dims(vgpu.shape, vgpu.extent_mm, QUICK_SHADOW_EDGE)
        return quick if np.prod(dims) > 4 * np.prod(quick) else None

    @staticmethod
    def bias_mm(vgpu, dims, bias_cells: float) -> float:
        """How far the shadow lookup moves towards the light on a grid of `dims`: `bias_cells`
        of its cells less the volume's own voxel.  A grid coarser than the volume darkens a
        surface with the cell it shares with the material behind it (shadow acne); one at the
        volume's resolution needs no bias."""
        cell = float(np.linalg.norm(np.asarray(vgpu.extent_mm, np.float64) / np.asarray(dims, np.float64)))
        voxel = float(np.linalg.norm(vgpu.spacing))
        return bias_cells * max(0.0, cell - voxel) / math.sqrt(3.0)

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

    # ------------------------------------------------------------ refinement
    def step(self, state, budget, timings):
        budget_ms = budget.ms
        cache = state.cache
        ctx, progs, vgpu, tf = cache.ctx, cache.programs, state.vgpu, state.tf
        t0 = time.perf_counter()
        self.steps += 1
        if cache.shadow_method == "piecewise":
            self._build_piecewise(state, timings)
            return
        if self.sweep is None:
            quick_dims = self.quick_dims(vgpu, self.dims)
            if budget_ms is None or quick_dims is None:  # the whole grid now
                passes.shadow_sweep(progs, vgpu, tf, self.grid, self.tex, self.light, self.step_mm, self.filter_mm,
                                    self.medium_box)
                self.tex = self._surface_shadow(state, self.grid, self.tex)
                ctx.finish()
                self.built = True
                self.build_ms = {"shadow_sweep": (time.perf_counter() - t0) * 1e3}
                timings.update(self.build_ms)
                return
            # A coarse grid first (a few ms): frames right after a light change stay quick.
            grid = self.own(dense_layout(ctx, quick_dims))
            tex = self.own(grid.texture(ctx, 1, "f2"))
            passes.shadow_sweep(progs, vgpu, tf, grid, tex, self.light, self.step_mm, self.filter_mm, self.medium_box)
            tex = self._surface_shadow(state, grid, tex)
            ctx.finish()
            self.quick = (grid, tex)
            self.sweep = passes.ShadowSweep(progs, vgpu, tf, self.grid, self.tex, self.light, self.step_mm,
                                            self.filter_mm, self.medium_box)
            ms = (time.perf_counter() - t0) * 1e3
            # the full grid's slices cost about what its cells cost at the quick grid's rate
            self.ms_per_slice = ms * self.sweep.items / float(np.prod(quick_dims))
            self.build_ms = {"shadow_quick": ms}
            timings["shadow_quick"] = ms
            return
        if not self.sweep.done:
            n = max(1, int(budget_ms // self.ms_per_slice)) if budget_ms is not None else None
            self.sweep.run(n)
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            self.ms_per_slice = ms / max(1, n if n is not None else self.sweep.total)
            self.build_ms["shadow_sweep"] = self.build_ms.get("shadow_sweep", 0.0) + ms
            timings["shadow_sweep"] = ms
            if self.sweep.done:
                self.sweep.release()  # (the object stays: it says the sweep is done)
            if budget_ms is not None:
                return
        self._surface_step(state, timings, budget_ms)

    def _surface_step(self, state, timings, budget_ms: float | None) -> None:
        """After a sweep over several steps: the full grid resampled at the surface points
        (passes.shadow_surface) a budget's worth of cells a step, the quick grid standing in
        until the last; then the shadow is built."""
        ctx = state.cache.ctx
        total = int(np.prod(self.dims))
        if self.surface_offset_mm > 0.0:
            if self.surface is None:
                self.surface = [self.own(self.grid.texture(ctx, 1, "f2")), 0]
                # its cells cost about twice a swept cell (measured on the CT head, llvmpipe)
                self.ms_per_cell = 2.0 * self.ms_per_slice / max(1, self.sweep.items)
            out, first = self.surface
            n = total if budget_ms is None else max(1 << 14, int(budget_ms / max(self.ms_per_cell, 1e-9)))
            end = min(total, first + n)
            t0 = time.perf_counter()
            passes.shadow_surface(state.cache.programs, state.vgpu, state.tf, self.grid, self.tex,
                                  self.surface_offset_mm, self.filter_mm, out=out, span=(first, end),
                                  medium_box=self.medium_box)
            ctx.finish()
            ms = (time.perf_counter() - t0) * 1e3
            self.ms_per_cell = ms / (end - first)
            self.build_ms["shadow_surface"] = self.build_ms.get("shadow_surface", 0.0) + ms
            timings["shadow_surface"] = ms
            self.surface[1] = end
            if end < total:
                return
            self.replace_own(self.tex, out)
            self.tex = out
            self.surface = None
        self.built = True
        self.drop_progress()

    def _surface_shadow(self, state, grid: Layout, tex):
        """`tex` (owned) resampled at each cell's surface point (passes.shadow_surface); the new
        texture takes the old one's place among the owned objects."""
        out = passes.shadow_surface(state.cache.programs, state.vgpu, state.tf, grid, tex, self.surface_offset_mm,
                                    self.filter_mm, medium_box=self.medium_box)
        if out is not tex:
            self.replace_own(tex, out)
        return out

    def _build_piecewise(self, state, timings) -> None:
        ctx, progs, vgpu, tf = state.cache.ctx, state.cache.programs, state.vgpu, state.tf
        seg_tex = self.grid.texture(ctx, 1, "f4")
        try:
            t0 = time.perf_counter()
            passes.shadow_segments(progs, vgpu, tf, self.grid, seg_tex, self.light, self.segment_mm,
                                   self.step_mm, self.filter_mm, self.medium_box)
            ctx.finish()
            t1 = time.perf_counter()
            passes.shadow_composite(progs, vgpu, self.grid, seg_tex, self.tex, self.light, self.segment_mm)
            ctx.finish()
            t2 = time.perf_counter()
        finally:
            seg_tex.release()
        self.tex = self._surface_shadow(state, self.grid, self.tex)
        self.built = True
        self.build_ms = {"shadow_local": (t1 - t0) * 1e3, "shadow_global": (t2 - t1) * 1e3}
        timings.update(self.build_ms)

    # ------------------------------------------------------------ frames
    def bind(self, program, unit, state):
        if self.lookup_texture() is None:  # a frame asked for no refinement (steps=0) before the first step:
            passes.fill(state.cache.programs, self.grid, self.tex, 1.0)  # the light unshadowed, as the LAO is 1
            self.unshadowed = True
        tex, dims = self.lookup_texture()
        tex.use(unit)
        set_uniform(program, "u_shadow_volume", unit)
        offset_mm = self.light * state.cache.shadow_bias_mm(state.vgpu, dims)
        set_uniform(program, "u_shadow_offset_tex", tuple(float(v) for v in offset_mm / state.vgpu.extent_mm))
        return unit + 1


@dataclass(frozen=True)
class ScatterKey(CacheKey):
    directions: int
    anisotropy: float
    radius_mm: float
    step_mm: float
    shadow: ShadowKey
    surface_offset_mm: float = 0.0


@dataclass(frozen=True)
class CroppedScatterKey(ScatterKey):
    """A ScatterKey whose medium is the crop box (as CroppedLAOKey)."""

    medium_box: tuple = ()


class Scatter(_Progressive):
    """First-order in-scattering (passes.scatter, scatter.comp) on the block atlas, R16F: a
    phase-weighted running average over directions about the light; reads the shadow."""

    name = "scatter"
    uses = ("layout", "shadow")
    define = "HAS_SCATTER"
    lookup = "scatter_at"
    intensities = ("scattering",)

    @staticmethod
    def plan_key(v, keys) -> ScatterKey:
        p = v.params
        return medium_key(ScatterKey, CroppedScatterKey, v, v.volume_key, v.tf, int(p.scatter_directions),
                          float(p.anisotropy), v.radius_mm, v.step_mm, keys["shadow"], v.surface_offset_mm)

    @classmethod
    def build(cls, key, deps, cache, plan, params, vgpu, tf):
        layout, shadow = deps["layout"], deps["shadow"]
        e = cls(key, (layout.key, shadow.key), params.scatter_directions, cache.scatter_directions_per_step)
        e.layout = layout.layout
        e.shadow = shadow
        dirs = fibonacci_set(params.scatter_directions, pole=shadow.light)
        w = henyey_greenstein(dirs @ shadow.light, params.anisotropy)
        w = w / w.mean()  # scale-free; only ratios matter
        e.weights = w
        e.cum = np.concatenate([[0.0], np.cumsum(w)])
        e.tex = e.own(e.layout.texture(cache.ctx, 1, "f2"))
        e.dirs = passes.direction_table(dirs, w)
        e.radius_mm, e.step_mm = plan.radius_mm, plan.step_mm
        e.filter_mm, e.surface_offset_mm = plan.classify_filter_mm, plan.surface_offset_mm
        e.medium_box = plan.medium_box
        e.shift = _Shift(e, cache, vgpu, tf, plan)
        passes.fill(cache.programs, e.layout, e.tex, 0.0)
        return e

    def step(self, state, budget, timings):
        """One batch of directions (per_step).  In-scattering reads the shadow at its sphere's
        points: a direction folded in while the quick grid stood in would keep the quick grid's
        coarse shadow in the converged light, so it waits for the full shadow."""
        if not self.shadow.built:
            return
        t0 = time.perf_counter()
        n = min(self.per_step, self.total_dirs - self.done)
        passes.scatter(state.cache.programs, state.vgpu, state.tf, self.layout, self.tex,
                       self.shadow.lookup_texture()[0], self.dirs, self.done, n, self.cum[self.done],
                       self.cum[self.done + n], self.radius_mm, self.step_mm, filter_mm=self.filter_mm,
                       surface_offset_mm=self.surface_offset_mm, surface_shift=self.shift.get(),
                       medium_box=self.medium_box)
        state.cache.ctx.finish()
        ms = (time.perf_counter() - t0) * 1e3
        self.done += n
        self.steps += 1
        self.ms_per_dir = ms / n
        self.history.append((self.steps, self.done, ms))
        timings["scatter"] = ms

    def bind(self, program, unit, state):
        self.tex.use(unit)
        set_uniform(program, "u_scatter_atlas", unit)
        return unit + 1


TERMS: tuple[type[Term], ...] = tuple(sorted((c for c in PARTS.values() if c.term), key=lambda c: c.fills_budget))
"""The terms in the order a refinement step advances them (Shadow, Scatter, LAO)."""
check_terms(frozenset(t.name for t in TERMS))  # every mode's terms are registered

# The frame intensities (Shading fields) that shading.glsl's mode_light() reads: the light's own
# and each term's.  A baked texture holds them, so they are part of its key
# (gpu/illumination/combine.py; tests/test_modes.py checks the shader).
BAKED_INTENSITIES = ("ambient", "light_intensity", *dict.fromkeys(i for t in TERMS for i in t.intensities))
