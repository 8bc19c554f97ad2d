"""The renderer's GPU memory budget: one object that counts every GPU allocation, keeps the order
in which frames used them, and releases the least recently used until the total is within the
limit (`RendererConfig.memory_budget_bytes`, VOXLIGHT_GPU_MEMORY_BUDGET).

Allocations live in pools (`Pool`): each says how many bytes it holds and lists what of it can be
released, as (item, bytes, release) with `item` the name a frame marks as used (`use()`).  The
renderer registers its volumes (value textures, gradients, each TF's tables), its frame targets
(counted, never released here), and, once made, the illumination cache's parts and the baked
light.  `enforce(keep)` runs after each frame and idle slice and never releases what the latest
frame used, so the total exceeds the limit only while one frame alone needs more.

Within the limit two pools also keep their own bounds, which this object sets:
`illumination_bytes` (half the limit) for the illumination cache's LRU of parts, where the
parts of the state a request asks for are pinned (gpu/illumination/cache.py), and
`prelit_bytes` for the pre-lit volumes (gpu/illumination/combine.py, which also keeps only
its latest baked atlases, KEEP).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable

ILLUMINATION_SHARE_DIVISOR = 2  # the illumination cache keeps its parts within limit // 2


@dataclass(frozen=True)
class Pool:
    """GPU allocations of one kind: `nbytes()` what they hold, `parts()` the releasable ones as
    (item, bytes, release) in the order ties in last use are released."""

    nbytes: Callable[[], int]
    parts: Callable[[], Iterable[tuple]] = tuple


class MemoryBudget:
    def __init__(self, limit_bytes: int, prelit_bytes: int):
        self.limit = int(limit_bytes)
        self.illumination_bytes = self.limit // ILLUMINATION_SHARE_DIVISOR
        self.prelit_bytes = int(prelit_bytes)
        self.evictions: dict[str, int] = {}  # item kind -> how many the budget released
        self._pools: list[Pool] = []
        self._uses: dict[tuple, int] = {}  # what a frame used -> when (a counter): the eviction order
        self._clock = 0

    def add(self, pool: Pool) -> Pool:
        self._pools.append(pool)
        return pool

    @property
    def used(self) -> int:
        """Bytes of every GPU allocation in the pools."""
        return sum(pool.nbytes() for pool in self._pools)

    def use(self, items: set[tuple]) -> None:
        """Mark `items` as used now (one tick of the clock for all of them)."""
        self._clock += 1
        for item in items:
            self._uses[item] = self._clock

    def enforce(self, keep: set[tuple]) -> None:
        """Release the least recently used parts, never those in `keep`, until within the limit."""
        if self.used <= self.limit:
            return
        parts = [part for pool in self._pools for part in pool.parts()]
        for item, _, release in sorted(parts, key=lambda p: self._uses.get(p[0], 0)):
            if self.used <= self.limit:
                break
            if item in keep:
                continue
            release()
            self._uses.pop(item, None)
            self.evictions[item[0]] = self.evictions.get(item[0], 0) + 1
