"""The renderer's GPU memory budget: one object that counts every GPU allocation, keeps the order
in which frames used them, and releases the least recently used until the total is within the
limit (`RendererConfig.memory_budget_bytes`, VOXLIGHT_GPU_MEMORY_BUDGET).

Allocations live in pools (`Pool`): each says how many bytes it holds and lists what of it can be
released, as (item, bytes, release) with `item` the name a frame marks as used (`use()`).  The
renderer registers its volumes (value textures, gradients, each TF's tables), its frame targets
(counted, never released here), and, once made, the illumination cache's parts and the baked
light.  `enforce(keep)` runs after each frame and idle slice and never releases what the latest
frame used, so the total exceeds the limit only while one frame alone needs more.

It is the only eviction: no pool keeps a share of its own, so the least recently used go first
whatever their kind -- a volume nobody looks at makes room for another volume's illumination,
an old illumination state for a pre-lit volume.  The illumination cache and the bakes add their
own pools (gpu/illumination/cache.py, combine.py); what a cache drops that can never be asked for
again (a bake of a state's earlier step) it drops at once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterable


@dataclass(frozen=True)
class Pool:
    """GPU allocations of one kind: `nbytes()` what they hold, `parts()` the releasable ones as
    (item, bytes, release) in the order ties in last use are released (a pool's parts after those
    of the pools added after it: add a pool after the pools its parts are made from)."""

    nbytes: Callable[[], int]
    parts: Callable[[], Iterable[tuple]] = tuple


class MemoryBudget:
    def __init__(self, limit_bytes: int):
        self.limit = int(limit_bytes)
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

    def _present(self) -> set:
        return {part[0] for pool in self._pools for part in pool.parts()}

    def use(self, items: set[tuple]) -> None:
        """Mark `items` as used now (one tick of the clock for all of them)."""
        self._clock += 1
        for item in items:
            self._uses[item] = self._clock

    def enforce(self, keep: set[tuple]) -> None:
        """Release the least recently used parts, never those in `keep`, until within the limit."""
        if self.used <= self.limit:
            return
        # among parts last used together, those of the pools added later first: what is made from a
        # volume (its illumination, bakes) goes before the volume it is made from
        parts = [(-i, part) for i, pool in enumerate(self._pools) for part in pool.parts()]
        parts.sort(key=lambda p: (self._uses.get(p[1][0], 0), p[0]))
        for item, _, release in (part for _, part in parts):
            if self.used <= self.limit:
                break
            if item in keep or item not in self._present():  # (released with an earlier one: a volume's gradient)
                continue
            release()
            self._uses.pop(item, None)
            self.evictions[item[0]] = self.evictions.get(item[0], 0) + 1
