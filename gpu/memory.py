"""The renderer's GPU memory budget: one object that counts every GPU allocation, keeps the order
in which frames used them, and releases the least recently used until the total is within the
limit (`RendererConfig.memory_budget_bytes`, VOXLIGHT_GPU_MEMORY_BUDGET).

Allocations live in pools (`Pool`): each says how many bytes it holds and lists what of it can be
released, as (item, bytes, release) with `item` the name a frame marks as used (`use()`).  The
renderer registers its volumes (value textures, gradients, each TF's tables), its frame targets
(counted, never released here), and, once made, the illumination cache's parts and the baked
light.

Room is made before an allocation, not after it: the renderer's GL context is a
`BudgetedContext`, whose texture(), texture3d() and buffer() ask `make_room(bytes)` first, which
releases the least recently used parts that the frame under way has not touched (`pin()`, and
whatever it `use()`s; `begin()` starts a frame or idle slice with nothing pinned) until the
allocation fits.  What cannot fit even then is refused with `OverBudget` (a GpuOutOfMemory):
an optional allocation (a bake) is skipped and the frame cast without it, any other fails the
frame as a GPU out-of-memory does, and `release_dropped()` then releases what it had half built.  So the GPU holds at most the limit at every allocation, not
only after each frame.  `enforce(keep)` still runs after each frame and idle slice.

It is the only eviction: no pool keeps a share of its own, so the least recently used go first
whatever their kind -- a volume nobody looks at makes room for another volume's illumination,
an old illumination state for a pre-lit volume.  The illumination cache and the bakes add their
own pools (gpu/illumination/cache.py, combine.py); what a cache drops that can never be asked for
again (a bake of a state's earlier step) it drops at once.
"""

from __future__ import annotations

import gc
import math
import sys
import weakref
from dataclasses import dataclass
from typing import Callable, Iterable

from moderngl import InvalidObject

from ..renderer import GpuOutOfMemory


def dtype_bytes(dtype: str) -> int:
    """Bytes of one component of a moderngl dtype: f1, u1, nu2, f2, f4 ... end in their size."""
    return int(dtype[-1])


def texture_bytes(tex) -> int:
    """Bytes of a moderngl texture (2D or 3D)."""
    return math.prod(tex.size) * tex.components * dtype_bytes(tex.dtype)


class OverBudget(GpuOutOfMemory):
    """An allocation that does not fit within the budget even after every part the frame under way
    has not touched was released."""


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
        self._pinned: set[tuple] = set()  # what the frame under way touched: make_room never releases it
        self._live: list[tuple[weakref.ref, int]] = []  # GL objects made through context(), with their bytes
        self._made_now: list = []  # what the frame under way made (release_dropped), until the next begin()
        self.refused = 0  # allocations make_room could not fit
        self.dropped = 0  # GL objects a refused frame had made and dropped, released by release_dropped()

    def context(self, ctx) -> "BudgetedContext":
        """`ctx` (a moderngl context) with its allocations made room for by this budget."""
        return BudgetedContext(ctx, self)

    def add(self, pool: Pool) -> Pool:
        self._pools.append(pool)
        return pool

    @property
    def used(self) -> int:
        """Bytes of every GPU allocation in the pools."""
        return sum(pool.nbytes() for pool in self._pools)

    def _present(self) -> set:
        return {part[0] for pool in self._pools for part in pool.parts()}

    @property
    def resident(self) -> int:
        """Bytes of the GL objects made through context() and not yet released: what the GPU holds
        now, a part still being built (not yet in its pool) included."""
        live = [(ref, n) for ref, n in self._live if ref() is not None and not isinstance(ref().mglo, InvalidObject)]
        self._live = live
        return sum(n for _, n in live)

    def begin(self, keep: Iterable[tuple] = ()) -> None:
        """A frame or idle slice starts: only `keep` is pinned (what it will touch is pinned as it goes)."""
        self._pinned = set(keep)
        self._made_now = []

    def release_dropped(self) -> int:
        """After a refused frame (its traceback gone): release what it made that nothing holds any
        more -- the first textures of a part it was building.  moderngl frees a GL object only when
        it is released; dropped, it would stay on the GPU, out of every pool.  How many it released."""
        gc.collect()  # (a part half built and what it refers to may form cycles)
        made, self._made_now = self._made_now, []
        n = 0
        for i in range(len(made)):
            # the list's reference and getrefcount's argument only: nobody else holds it
            if sys.getrefcount(made[i]) == 2 and not isinstance(made[i].mglo, InvalidObject):
                made[i].release()
                n += 1
        self.dropped += n
        return n

    def pin(self, items: Iterable[tuple]) -> None:
        """The frame under way touches `items`: make_room does not release them."""
        self._pinned.update(items)

    def use(self, items: set[tuple]) -> None:
        """Mark `items` as used now (one tick of the clock for all of them); they are pinned."""
        self._clock += 1
        for item in items:
            self._uses[item] = self._clock
        self._pinned.update(items)

    def make_room(self, nbytes: int) -> None:
        """Before an allocation of `nbytes`: release the least recently used unpinned parts until it
        fits within the limit beside what the GPU holds; OverBudget when it cannot."""
        def fits() -> bool:
            return max(self.used, self.resident) + nbytes <= self.limit

        if fits():
            return
        self._release(self._pinned, fits)
        if not fits():
            self.refused += 1
            held = max(self.used, self.resident)
            raise OverBudget(f"an allocation of {nbytes / 2**20:.1f} MiB does not fit beside the "
                             f"{held / 2**20:.1f} MiB this frame holds within the GPU memory budget of "
                             f"{self.limit / 2**20:.1f} MiB (VOXLIGHT_GPU_MEMORY_BUDGET)")

    def enforce(self, keep: set[tuple]) -> None:
        """Release the least recently used parts, never those in `keep`, until within the limit."""
        self._release(keep, lambda: self.used <= self.limit)

    def _release(self, keep: set[tuple], fits: Callable[[], bool]) -> None:
        if fits():
            return
        # among parts last used together, those of the pools added later first: what is made from a
        # volume (its illumination, bakes) goes before the volume it is made from
        parts = [(-i, part) for i, pool in enumerate(self._pools) for part in pool.parts()]
        parts.sort(key=lambda p: (self._uses.get(p[1][0], 0), p[0]))
        for item, _, release in (part for _, part in parts):
            if fits():
                break
            if item in keep or item not in self._present():  # (released with an earlier one: a volume's gradient)
                continue
            release()
            self._uses.pop(item, None)
            self.evictions[item[0]] = self.evictions.get(item[0], 0) + 1

    def _made(self, obj, nbytes: int):
        self._live.append((weakref.ref(obj), int(nbytes)))
        self._made_now.append(obj)
        return obj


class BudgetedContext:
    """A moderngl context whose allocations (texture, texture3d, buffer) ask the budget to make room
    for their bytes first (MemoryBudget.make_room); everything else is the context's own."""

    def __init__(self, ctx, budget: MemoryBudget):
        self.inner = ctx.inner if isinstance(ctx, BudgetedContext) else ctx  # another renderer's: its own
        self.budget = budget

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def _alloc(self, nbytes: int, make, *args, **kwargs):
        self.budget.make_room(nbytes)
        return self.budget._made(make(*args, **kwargs), nbytes)

    def texture(self, size, components, *args, **kwargs):
        n = int(size[0]) * int(size[1]) * int(components) * dtype_bytes(kwargs.get("dtype", "f1"))
        return self._alloc(n, self.inner.texture, size, components, *args, **kwargs)

    def texture3d(self, size, components, *args, **kwargs):
        n = int(size[0]) * int(size[1]) * int(size[2]) * int(components) * dtype_bytes(kwargs.get("dtype", "f1"))
        return self._alloc(n, self.inner.texture3d, size, components, *args, **kwargs)

    def buffer(self, data=None, reserve=0, dynamic=False):
        n = len(memoryview(data).cast("B")) if data is not None else int(reserve)
        return self._alloc(n, self.inner.buffer, data, reserve, dynamic)
