"""Progressive refinement of the image: a still view's frame is the mean of jittered passes.

One ray-casting pass jitters each ray's first sample by a hash of the seed
(shaders/raycast.comp), so its grain is part of that picture.  While nothing
that changes the picture changes and the view's illumination has converged (or
its mode has none), each further pass of the view is cast with a new seed and a
sub-pixel offset within the pixel and added to the view's sum; the frame the
client gets is the sum's mean (supersampling and jitter averaging at once).
Pass k's seed and offset follow from the request's seed and k alone
(`pass_request`), so the mean of passes 0..n-1 is reproducible, and pass 0 is
the request itself (a frame before the average starts is the single pass it
always was).

The sum is exact: the passes are 8-bit, so a uint16 sum holds
`MAX_AVERAGED_FRAMES` of them, at half the bytes of float32.  Plain numpy, no GL.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from ..config import MAX_AVERAGED_FRAMES
from ..request import RenderRequest

# R2, the low-discrepancy sequence of the plastic number (M. Roberts 2018): its first
# points cover the pixel evenly for every count.
_PLASTIC = 1.32471795724474602596
R2_STEP = (1.0 / _PLASTIC, 1.0 / _PLASTIC ** 2)
SEED_STEP = 0x9E3779B9  # the shader hashes the seed (PCG), so any odd step decorrelates the passes

# Fields that say how far to refine, not what the picture is: a view's average
# is shared by requests that differ only in them.
REFINEMENT_ONLY = {"refine_steps": 0, "converge": False, "interactive": False, "pixel_offset": (0.0, 0.0)}


def pass_seed(seed: int, index: int) -> int:
    """The jitter seed of a view's pass `index` (0: the request's own)."""
    return (int(seed) + index * SEED_STEP) & 0x7FFFFFFF


def pass_offset(index: int) -> tuple[float, float]:
    """Pass `index`'s sub-pixel offset in pixels, within the pixel: passes 0 and 1 at its centre,
    then pairs of opposite R2 points, so the mean offset of an even number of passes is the
    centre.  (Plain R2 from pass 0 left the mean of two passes 0.13 px off: on the CT head that
    sub-pixel shift of every edge made their FLIP against the limit worse than one pass's.)"""
    if index < 2:
        return (0.0, 0.0)
    k, sign = index // 2, 1.0 if index % 2 == 0 else -1.0
    return tuple(sign * float((0.5 + k * a) % 1.0 - 0.5) for a in R2_STEP)  # type: ignore[return-value]


def pass_request(request: RenderRequest, index: int) -> RenderRequest:
    """The request of a view's pass `index`: its own seed and sub-pixel offset."""
    return replace(request, seed=pass_seed(request.seed, index), pixel_offset=pass_offset(index))


def view_key(volume_key: str, request: RenderRequest, extra: tuple = ()) -> tuple:
    """What a view's average depends on: the volume, the request but for its refinement-only
    fields (the transfer function by its key; the base seed stays: another seed is another
    reproducible series of passes) and `extra` (what the renderer adds: the composite, the
    illumination state's cache keys)."""
    return (volume_key, request.tf.key, replace(request, tf=None, **REFINEMENT_ONLY), extra)


class Averaged:
    """The exact sum of one view's passes and their count.  `frames`: the passes of the converged
    view (the last one is always shown)."""

    def __init__(self, height: int, width: int, frames: int) -> None:
        self.sum = np.zeros((height, width, 4), np.uint16)
        self.count = 0
        self.frames = frames
        self._mean: np.ndarray | None = None
        self._unpaired: np.ndarray | None = None  # the latest pass while its opposite offset is to come

    def add(self, rgba: np.ndarray) -> None:
        if self.count >= MAX_AVERAGED_FRAMES:
            raise ValueError(f"an average holds at most {MAX_AVERAGED_FRAMES} passes")
        np.add(self.sum, rgba, out=self.sum, casting="unsafe")
        self.count += 1
        self._mean = None
        self._unpaired = rgba.copy() if self.count >= 3 and self.count % 2 else None

    @property
    def shown(self) -> int:
        """The passes the mean shows: all but one whose opposite offset has not been cast (an odd
        count from 3 on, before the last: their mean would sit off the pixel centre, and on the
        CT head at 256^2 its FLIP rose at every odd step)."""
        return self.count - 1 if self._unpaired is not None and self.count < self.frames else self.count

    def mean(self) -> np.ndarray:
        """The (height, width, 4) uint8 mean of the shown passes, rounded to nearest."""
        if self._mean is None:
            n = self.shown
            total = self.sum - self._unpaired if n < self.count else self.sum
            self._mean = ((total + n // 2) // max(n, 1)).astype(np.uint8)
        return self._mean

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.sum, self._mean, self._unpaired) if a is not None)


@dataclass
class _Counts:
    started: int = 0
    passes: int = 0
    evicted: int = 0


class Accumulator:
    """The averages of the most recent still views (a few viewers take turns, so each keeps its
    own): at most `max_views`, and the older ones only while they all fit in `max_bytes`."""

    def __init__(self, frames: int, max_views: int = 4, max_bytes: int = 64 << 20) -> None:
        """`frames`: the passes of a converged view (RendererConfig.averaged_frames, checked there)."""
        self.frames = int(frames)
        self.max_views, self.max_bytes = max_views, max_bytes
        self._views: OrderedDict[tuple, Averaged] = OrderedDict()
        self.counts = _Counts()

    def get(self, key: tuple) -> Averaged | None:
        view = self._views.get(key)
        if view is not None:
            self._views.move_to_end(key)
        return view

    def view(self, key: tuple, height: int, width: int) -> Averaged:
        """The view's average, started (empty) if there is none."""
        view = self.get(key)
        if view is None:
            view = self._views[key] = Averaged(height, width, self.frames)
            self.counts.started += 1
            while len(self._views) > 1 and (len(self._views) > self.max_views or self.nbytes > self.max_bytes):
                self._views.popitem(last=False)
                self.counts.evicted += 1
        return view

    def add(self, view: Averaged, rgba: np.ndarray) -> None:
        view.add(rgba)
        self.counts.passes += 1

    def done(self, view: Averaged | None) -> bool:
        return view is not None and view.count >= self.frames

    def drop_volume(self, volume_key: str) -> None:
        for key in [k for k in self._views if k[0] == volume_key]:
            del self._views[key]

    def clear(self) -> None:
        self._views.clear()

    @property
    def nbytes(self) -> int:
        return sum(v.nbytes for v in self._views.values())

    def stats(self) -> dict:
        return {"frames": self.frames, "views": len(self._views), "bytes": self.nbytes,
                "started": self.counts.started, "passes": self.counts.passes, "evicted": self.counts.evicted}
