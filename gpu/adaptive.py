"""Image-space adaptive sampling of a frame: fewer rays where the picture is smooth.

The ray caster (`shaders/raycast.comp` with PIXEL_LIST) first casts every other pixel in x
and y (a quarter of the rays).  Each cell between four such coarse pixels whose colours
(RGBA, 8-bit) differ by at most `tolerance` levels in every channel is filled by bilinear
interpolation (its edge midpoints from the two ends, its centre from the four corners); a
pixel is cast after all when any cell it touches disagrees, and so are the pixels of the last
row / column that lack a coarse neighbour.  So every interpolated pixel lies within the range
of coarse pixels around it that agree within `tolerance`, and every cast pixel is exactly
the full frame's (the same ray, the same per-pixel jitter).  What it cannot see is a feature
thinner than two pixels that falls between coarse pixels which agree.

Pure numpy here (the decision and the interpolation need a quarter of a frame read back,
about 3 ms for 512^2 on llvmpipe); the casting is `RaycastPass`.  Pixels are (x, y) with y
up, as the ray caster's `px`; lists are packed x | y << 16, each in the order the ray caster's
8x8 work groups take pixels (each 8 consecutive ones a 4x2 block: one llvmpipe SIMD vector),
so the rays of a vector stay close together.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

TILE = 8  # the ray caster's work-group edge (RaycastPass's default 8x8)


def pack(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return (x.astype(np.uint32) | (y.astype(np.uint32) << 16)).astype(np.uint32)


@lru_cache(maxsize=8)
def tile_order(w: int, h: int) -> np.ndarray:
    """The pixels of a w x h grid (linear index y * w + x) in the ray caster's work-group
    order: 8x8 tiles row by row, each tile as 8 vectors of a 4x2 block (raycast.comp's `in_tile`)."""
    li = np.arange(TILE * TILE)
    lane, vec = li & 7, li >> 3
    in_x = (lane & 3) + 4 * (vec & 1)
    in_y = (lane >> 2) + 2 * (vec >> 1)
    ty, tx = np.meshgrid(np.arange(-(-h // TILE)), np.arange(-(-w // TILE)), indexing="ij")
    x = (tx.reshape(-1, 1) * TILE + in_x).ravel()
    y = (ty.reshape(-1, 1) * TILE + in_y).ravel()
    keep = (x < w) & (y < h)
    order = (y[keep] * w + x[keep]).astype(np.intp)
    order.flags.writeable = False
    return order


def coarse_shape(w: int, h: int) -> tuple[int, int]:
    """(rows, columns) of the coarse grid: the pixels with even x and y."""
    return -(-h // 2), -(-w // 2)


@lru_cache(maxsize=8)
def coarse_pixels(w: int, h: int) -> np.ndarray:
    """The packed coarse pixels (2i, 2j) in work-group order of the coarse grid."""
    ch, cw = coarse_shape(w, h)
    order = tile_order(cw, ch)
    out = pack(2 * (order % cw), 2 * (order // cw))
    out.flags.writeable = False
    return out


def unpack_colours(colours: np.ndarray) -> np.ndarray:
    """packUnorm4x8 words -> (n, 4) uint8 RGBA."""
    return np.ascontiguousarray(colours, dtype="<u4").view(np.uint8).reshape(-1, 4)


def coarse_image(w: int, h: int, colours: np.ndarray) -> np.ndarray:
    """The coarse pass's colours (in coarse_pixels order) as a (rows, columns, 4) grid, y up."""
    ch, cw = coarse_shape(w, h)
    out = np.empty((ch * cw, 4), np.uint8)
    out[tile_order(cw, ch)] = unpack_colours(colours)
    return out.reshape(ch, cw, 4)


def upsample(w: int, h: int, coarse: np.ndarray, tolerance: int) -> tuple[np.ndarray, np.ndarray]:
    """(image (h, w, 4) uint8 with y up: the coarse pixels and the interpolated ones, the pixels
    still to cast packed in work-group order).  `tolerance`: 8-bit levels (see the module)."""
    ch, cw = coarse_shape(w, h)
    a, b, cc, d = coarse[:-1, :-1], coarse[:-1, 1:], coarse[1:, :-1], coarse[1:, 1:]
    spread = np.maximum(np.maximum(a, b), np.maximum(cc, d)) - np.minimum(np.minimum(a, b), np.minimum(cc, d))
    bad = spread.max(axis=2) > tolerance
    c = coarse.astype(np.uint16)
    a, b, cc, d = c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]  # cell (i, j): between coarse rows i, i+1 and columns j, j+1
    border = np.zeros((ch + 1, cw + 1), bool)  # cell (i, j) at [i + 1, j + 1]; no cell outside
    border[1:ch, 1:cw] = bad

    cast = np.ones((h, w), bool)  # pixels without both coarse neighbours stay cast
    cast[0::2, 0::2] = False
    cast[0::2, 1::2][:, :cw - 1] = border[:-1, 1:cw] | border[1:, 1:cw]  # (2i, 2j+1): cells (i-1, j), (i, j)
    cast[1::2, 0::2][:ch - 1] = border[1:ch, :-1] | border[1:ch, 1:]  # (2i+1, 2j): cells (i, j-1), (i, j)
    cast[1::2, 1::2][:ch - 1, :cw - 1] = bad

    image = np.zeros((h, w, 4), np.uint8)
    image[0::2, 0::2] = coarse
    image[0::2, 1::2][:, :cw - 1] = (c[:, :-1] + c[:, 1:] + 1) >> 1
    image[1::2, 0::2][:ch - 1] = (c[:-1] + c[1:] + 1) >> 1
    image[1::2, 1::2][:ch - 1, :cw - 1] = (a + b + cc + d + 2) >> 2

    order = tile_order(w, h)
    todo = order[cast.ravel()[order]]
    return image, pack(todo % w, todo // w)


def fill(image: np.ndarray, pixels: np.ndarray, colours: np.ndarray) -> None:
    """Write the cast pixels' colours into `image` (y up)."""
    image[pixels >> 16, pixels & 0xFFFF] = unpack_colours(colours)
