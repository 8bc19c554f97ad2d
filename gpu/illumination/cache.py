"""Illumination cache: the parts that view-independent illumination states per volume x TF x
parameters x light are made of, counted and evicted by the renderer's one GPU memory budget
(gpu/memory.py MemoryBudget; the states themselves, and their refinement, are
gpu/illumination/state.py).

A state combines parts (gpu/illumination/terms.py: the block layout and the
terms LAO, Shadow, Scatter), each an LRU entry with exact GPU byte accounting,
keyed by the typed keys each part class declares (`plan_state` of voxlight/cache_keys.py, one
rounding rule):

- layout  (LayoutKey: volume, TF, LOD budget): block atlas index + target lists;
- lao     (LAOKey: volume, TF, LAO parameters): LAO atlas + direction buffer;
- shadow  (ShadowKey: volume, TF, shadow grid, segment length, light direction
  rounded to 1e-4 ~ 0.006 deg): dense shadow volume;
- scatter (ScatterKey: volume, TF, scattering parameters, shadow key): scattering atlas.

So a camera change reuses everything, a light change builds a new shadow
and scattering state (LAO kept) and returning to an earlier light is a hit,
and a TF change starts that TF's states afresh.  The budget releases the least recently used
parts of every kind (volumes, parts, bakes) alike; among parts used together, dependants first
(a part's dependencies are listed after it), and evicting a part takes its dependants with it.
The parts of the state a request asks for are never evicted while its frame is built: each is
pinned in the budget as it is found or built, before the next one makes room for itself.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict
from dataclasses import replace

import moderngl
import numpy as np

from ...cache_keys import CacheKey, IlluminationConfig, plan_state
from ...request import IlluminationParams
from ..memory import MemoryBudget, Pool
from ..shaderlib import ProgramCache
from .state import IlluminationState
from .terms import PARTS, TERMS, Part, Shadow


class IlluminationCache:
    """Per-context cache of the parts illumination states are made of (one render thread owns it);
    state() hands out the IlluminationState a request needs."""

    def __init__(self, ctx: moderngl.Context, programs: ProgramCache, budget: MemoryBudget | int,
                 config: IlluminationConfig | None = None, *, lao_directions_per_step: int = 4,
                 scatter_directions_per_step: int = 1, shadow_bias_cells: float = 1.0, **config_overrides):
        """`budget`: the renderer's MemoryBudget, which counts the parts among every GPU allocation
        and evicts them when its owner enforces it (after each frame); or bytes, a budget of the
        cache's own that state() enforces (the cache alone: tests, benchmarks).  `config`: the
        settings that enter the keys; `config_overrides` replace fields of it
        (lod_budget_voxels=..., lao_contribution=...)."""
        self.ctx = ctx
        self.programs = programs
        self._owns_budget = not isinstance(budget, MemoryBudget)
        self.budget = MemoryBudget(budget) if self._owns_budget else budget
        self.budget.add(Pool(lambda: self.nbytes, self._budget_parts))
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
              needs: frozenset[str], medium_box=None) -> IlluminationState:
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
        used = {("illum", k) for k in pinned}
        self.budget.use(used)
        if self._owns_budget:
            self.budget.enforce(used)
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
        self.budget.pin(("illum", k) for k in (key, *entry.deps))  # the next part's room is not made from it
        return entry

    # ------------------------------------------------------------ eviction
    @property
    def budget_bytes(self) -> int:
        return self.budget.limit

    def _budget_parts(self):
        """(("illum", key), bytes, release) of every part for the budget, least recently used first
        (the order ties in the budget's last use are released in)."""
        for key, e in list(self._entries.items()):
            yield ("illum", key), e.nbytes, lambda k=key: self.evict(k)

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

    def touch(self, state: IlluminationState) -> None:
        """The state's parts become the most recently used (after a refinement step)."""
        for e in state.recency_order():
            if e.key in self._entries:
                self._entries.move_to_end(e.key)
        self.budget.use({("illum", e.key) for e in state.recency_order()})
