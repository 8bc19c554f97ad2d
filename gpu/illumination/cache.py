"""Illumination cache: view-independent illumination states per volume x TF
x parameters x light, refined a step at a time, LRU-evicted under a GPU
memory budget.

A state combines parts (gpu/illumination/terms.py: the block layout and the
terms LAO, Shadow, Scatter), each an LRU entry with exact GPU byte accounting,
keyed by the typed keys of voxlight/cache_keys.py (`plan_state`, one rounding
rule):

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

import weakref
from collections import OrderedDict
from dataclasses import replace

import moderngl
import numpy as np

from ...cache_keys import CacheKey, IlluminationConfig, plan_state
from ...request import IlluminationParams, RefinementState
from ..shaderlib import ProgramCache
from .layout import Layout
from .terms import PARTS, QUICK_SHADOW_EDGE, TERMS, Part, Shadow, StateEvicted, StepBudget, Term  # noqa: F401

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
        self._entries: OrderedDict[CacheKey, Part] = OrderedDict()
        self._volumes: dict[int, weakref.ref] = {}  # id -> the VolumeGPU it stands for
        self._hits = self._misses = self._evictions = 0
        self.persistence = None
        """Stored converged parts (gpu/illumination/persist.py StatePersistence), or None."""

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
        """terms.Shadow.quick_dims: the coarse grid swept first while `dims` is swept over
        several steps (None when `dims` is hardly larger)."""
        return Shadow.quick_dims(vgpu, dims)

    def shadow_bias_mm(self, vgpu, dims) -> float:
        """terms.Shadow.bias_mm with this cache's shadow_bias_cells."""
        return Shadow.bias_mm(vgpu, dims, self.shadow_bias_cells)

    # ------------------------------------------------------------ lookup
    def state(self, vgpu, tf, params: IlluminationParams, light_dir: np.ndarray,
              needs: frozenset[str], medium_box=None) -> "IlluminationState":
        """`medium_box`: the crop box the medium is cut to (RenderRequest.illumination_box)."""
        vid = id(vgpu)
        plan = plan_state(vid, vgpu, tf.key, params, light_dir, needs, self.config, medium_box)
        known = self._volumes.get(vid)
        if known is not None and known() is not vgpu:  # a new volume reusing a dead one's id
            self.drop_volume(vid)
        self._volumes[vid] = weakref.ref(vgpu)
        pinned: set = set()
        parts: dict[str, Part] = {}
        for name, key in plan.keys.items():  # a part after the parts it uses (PART_PLANS)
            cls = PARTS[name]
            parts[name] = self._get(key, lambda k: cls.build(k, parts, self, plan, params, vgpu, tf), pinned,
                                    count=cls.counted)
        terms = [parts[t.name] for t in TERMS if t.name in parts]
        if self.persistence is not None:  # a part computed nowhere yet may be stored: read before computing
            self.persistence.restore(vgpu, terms)
        # dependencies more recent than dependants: the terms, last refined first, then the layout
        for e in [*reversed(terms), parts.get("layout")]:
            if e is not None:
                self._entries.move_to_end(e.key)
        self._evict(pinned)
        return IlluminationState(self, vgpu, tf, frozenset(needs), parts)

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
        if count and entry.counted:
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
        for e in state.recency_order():
            if e.key in self._entries:
                self._entries.move_to_end(e.key)


class IlluminationState:
    """The illumination one request needs: its parts (`parts`, by name: the layout and its
    terms); refine() advances every unconverged term one step."""

    def __init__(self, cache: IlluminationCache, vgpu, tf, needs, parts: dict[str, Part]):
        self.cache = cache
        self.vgpu = vgpu
        self.tf = tf
        self.needs = needs
        self.parts = parts
        self.last_timings_ms: dict[str, float] = {}

    def __getattr__(self, name: str):
        # state._lao, state._shadow ...: a part by name (None if the state has none; tests, benchmarks)
        if name.startswith("_") and name[1:] in PARTS:
            return self.__dict__["parts"].get(name[1:])
        raise AttributeError(name)

    def terms(self) -> list[Term]:
        """Its terms in the order a step refines them (terms.TERMS)."""
        return [self.parts[t.name] for t in TERMS if t.name in self.parts]

    def term(self, name: str) -> Term | None:
        return self.parts.get(name)

    def recency_order(self) -> list[Part]:
        """Its parts, the ones others are built on last (the cache keeps those more recent)."""
        layout = self.parts.get("layout")
        return [*reversed(self.terms()), *([layout] if layout is not None else [])]

    # ------------------------------------------------------------ progress
    @property
    def refinement(self) -> RefinementState:
        step = total = 0
        for e in self.terms():
            s, t = e.refinement()
            step, total = step + s, total + t
        return RefinementState(step, total)

    @property
    def converged(self) -> bool:
        return self.refinement.converged

    def refine(self, budget_ms: float | None = None) -> RefinementState:
        """One refinement step of every unconverged term (terms.TERMS order): the shadow volume
        (once, or a budget's worth of its sweep), one batch of scattering directions, and a batch
        of LAO directions sized to what is left of `budget_ms` (timed with ctx.finish(); None:
        the cache's fixed directions per step)."""
        terms = self.terms()
        for e in terms:
            e.check()
        budget = StepBudget(budget_ms)
        timings: dict[str, float] = {}
        for e in terms:
            if not e.converged:
                e.step(self, budget, timings)
        self.cache.touch(self)
        self.last_timings_ms = timings
        return self.refinement

    def converge(self) -> RefinementState:
        while not self.converged:
            self.refine()
        return self.refinement

    # ------------------------------------------------------------ ray caster interface
    def cache_keys(self) -> tuple:
        """The keys of the cached parts this state combines (identifies its textures)."""
        return tuple(e.key for e in self.parts.values())

    def defines(self) -> dict:
        d = {}
        for e in self.parts.values():
            d.update(e.defines())
        return d

    def bind(self, program, first_unit: int) -> int:
        """Bind the textures to units first_unit.. and set illumination.glsl's uniforms; next free unit."""
        for e in self.terms():
            e.check()
        unit = first_unit
        for e in self.parts.values():
            unit = e.bind(program, unit, self)
        return unit

    @property
    def surface_offset_mm(self) -> float:
        """How far outside its surface a point's light is evaluated (IlluminationConfig
        surface_offset_voxels; the reference renders' exact shadows follow it)."""
        terms = self.terms()
        return float(terms[0].key.surface_offset_mm) if terms else 0.0

    # ------------------------------------------------------------ introspection (tests, benchmarks)
    @property
    def layout(self) -> Layout | None:
        part = self.parts.get("layout")
        return part.layout if part is not None else None

    @property
    def lao_texture(self):
        return self._lao.tex if self._lao else None

    @property
    def shadow_texture(self):
        """The shadow texture frames read now (the quick grid's while the full one is swept)."""
        sh = self._shadow
        return sh.lookup_texture()[0] if sh and sh.lookup_texture() else None

    @property
    def scatter_texture(self):
        return self._scatter.tex if self._scatter else None

    def components(self) -> dict:
        """Per-term progress and timings."""
        return {e.name: e.info() for e in self.parts.values() if isinstance(e, Term)}
