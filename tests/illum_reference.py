"""Numpy references for the illumination passes (the same sums as the
shaders, see gpu/illumination/passes.py).

The GPU pipeline is emulated exactly where it matters: the value texture is
R16-quantised, sampled trilinearly with clamp-to-edge at voxel centres
(i + 0.5) / n; the TF table is the one uploaded (`tf.lookup_table`, entry i
at t = i/(n-1), as volume.glsl's tf_lookup reads it) interpolated linearly;
sigma is 0 outside the volume box: the LAO pass marches only the samples of a
ray (from a point inside) up to its exit distance (illum_pass.glsl
samples_inside, `samples_inside` here), optical_depth (scattering, shadows)
tests each sample (sigma_clip, `Field.sigma`).
"""

from __future__ import annotations

import math

import numpy as np

from voxlight.gpu.illumination.sphere import direction_set, fibonacci_set, henyey_greenstein
from voxlight.gpu.illumination.passes import default_filter_mm
from voxlight.gpu.shaderlib import COMMON_DEFINES
from voxlight.gpu.volume_gpu import TF_TABLE_SIZE

CUMULATIVE_SIZE = COMMON_DEFINES["CUMULATIVE_SIZE"]
from voxlight.transfer import TransferFunction


def tf_sigma(points) -> TransferFunction:
    """A voxlight TransferFunction from points (value, r, g, b, sigma [1/mm])."""
    pts = np.asarray(points, np.float64).copy()
    pts[:, 4] = -np.expm1(-pts[:, 4])  # alpha per mm
    return TransferFunction(pts)


# ---------------------------------------------------------------- sampling
class Field:
    """What the GPU samples: quantised normalised values, the TF table, the box."""

    def __init__(self, vgpu, tf, filter_mm: float | None = None):
        data = vgpu.volume.data.astype(np.float32)
        norm = (data - vgpu.vmin) * (65535.0 / (vgpu.vmax - vgpu.vmin))
        self.t = (np.clip(np.rint(norm), 0, 65535) / 65535.0).astype(np.float64)
        self.table = np.asarray(tf.lookup_table(vgpu.vmin, vgpu.vmax, TF_TABLE_SIZE), np.float64)
        self.extent = np.asarray(vgpu.extent_mm, np.float64)
        self.step = float(np.min(vgpu.spacing))
        # The passes sample the TF's extinction pre-classified per voxel, anti-aliased across the
        # local gradient and stored as half floats (gpu/illumination/passes.sigma_volume).
        filter_mm = default_filter_mm(vgpu) if filter_mm is None else float(filter_mm)
        self.sigma_voxels = self.classified(tf, vgpu, filter_mm).astype(np.float16).astype(np.float64)

    def classified(self, tf, vgpu, filter_mm: float) -> np.ndarray:
        """shaders/classify.comp: the mean of sigma over [t - d, t + d], d = |grad t| filter_mm / 2."""
        t = self.t
        pad = np.pad(t, 1, mode="edge")
        sx, sy, sz = (float(v) for v in vgpu.spacing)
        gx = (pad[1:-1, 1:-1, 2:] - pad[1:-1, 1:-1, :-2]) / (2 * sx)
        gy = (pad[1:-1, 2:, 1:-1] - pad[1:-1, :-2, 1:-1]) / (2 * sy)
        gz = (pad[2:, 1:-1, 1:-1] - pad[:-2, 1:-1, 1:-1]) / (2 * sz)
        d = 0.5 * np.sqrt(gx * gx + gy * gy + gz * gz) * filter_mm
        lo, hi = np.clip(t - d, 0.0, 1.0), np.clip(t + d, 0.0, 1.0)
        n = CUMULATIVE_SIZE
        table = np.asarray(tf.cumulative_extinction_table(vgpu.vmin, vgpu.vmax, n), np.float64)

        def cumulative(v):
            return np.interp(v * (n - 1), np.arange(n), table)  # table_coord: entry i at t = i / (n - 1)

        wide = hi - lo > 1.0 / (16.0 * n)
        mean = (cumulative(hi) - cumulative(lo)) / np.where(wide, hi - lo, 1.0)
        return np.maximum(np.where(wide, mean, self.tf(t)[..., 3]), 0.0)

    def value(self, p: np.ndarray) -> np.ndarray:
        return trilinear(self.t, p)

    def tf(self, t: np.ndarray) -> np.ndarray:
        n = len(self.table)
        u = np.asarray(t) * (n - 1)  # volume.glsl table_coord: entry i at t = i / (n - 1)
        i0 = np.floor(u)
        f = (u - i0)[..., None]
        a = self.table[np.clip(i0.astype(int), 0, n - 1)]
        b = self.table[np.clip(i0.astype(int) + 1, 0, n - 1)]
        return a * (1 - f) + b * f

    def sigma(self, p: np.ndarray) -> np.ndarray:
        """Extinction as the passes sample it: trilinear in the pre-classified volume."""
        return np.where(inside(p), trilinear(self.sigma_voxels, p), 0.0)


def inside(p: np.ndarray) -> np.ndarray:
    return np.all((p >= 0.0) & (p <= 1.0), axis=-1)


def trilinear(vol: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Sample vol[z, y, x] at p_tex (..., 3) = (x, y, z), clamp to edge."""
    nz, ny, nx = vol.shape
    n = np.array([nx, ny, nz], np.float64)
    u = np.asarray(p, np.float64) * n - 0.5
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    out = 0.0
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                ix = np.clip(i0[..., 0] + dx, 0, nx - 1)
                iy = np.clip(i0[..., 1] + dy, 0, ny - 1)
                iz = np.clip(i0[..., 2] + dz, 0, nz - 1)
                w = ((f[..., 0] if dx else 1 - f[..., 0]) * (f[..., 1] if dy else 1 - f[..., 1])
                     * (f[..., 2] if dz else 1 - f[..., 2]))
                out = out + w * vol[iz, iy, ix]
    return out


def grid_points(dims) -> np.ndarray:
    """p_tex of a dense grid's cell centres, shape (d, h, w, 3)."""
    nx, ny, nz = dims
    z, y, x = np.meshgrid((np.arange(nz) + 0.5) / nz, (np.arange(ny) + 0.5) / ny,
                          (np.arange(nx) + 0.5) / nx, indexing="ij")
    return np.stack([x, y, z], axis=-1)


SURFACE_SEARCH_STEPS = 24  # shaders/include/surface.glsl


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def surface_point(field: Field, p: np.ndarray, offset_mm: float) -> np.ndarray:
    """shaders/include/surface.glsl surface_point: the outward normal n of the extinction
    (central differences over +-offset_mm) and the largest extinction seen (top); where the
    extinction falls through top / 2 along n within +-2 offset_mm (the crossing nearest p,
    linear between SURFACE_SEARCH_STEPS + 1 samples), the point offset_mm out from it, mixed
    (by how much of top falls across +-offset_mm about the crossing, smoothstep 0.6..0.9, times
    how opaque the offset's depth beneath it is, its optical depth smoothstep 1..3) with p moved
    offset_mm |difference| / top along n, which is all a point with no crossing gets."""
    if offset_mm <= 0:
        return p
    g = np.zeros(p.shape, np.float64)
    top = field.sigma(p)
    for d in (offset_mm,):  # (one scale: shaders/include/surface.glsl)
        h = d / field.extent
        for axis in range(3):
            e = np.zeros(3)
            e[axis] = h[axis]
            a, b = field.sigma(p + e), field.sigma(p - e)
            g[..., axis] += a - b
            top = np.maximum(top, np.maximum(a, b))
    length = np.linalg.norm(g, axis=-1)
    moves = (length > 1e-6 * top) & (top > 0)
    safe_top = np.where(top > 0, top, 1.0)
    weight = np.where(moves, np.minimum(length / safe_top, 1.0), 0.0)
    n = -g / np.where(length > 0, length, 1.0)[..., None]
    soft = p + n * (weight * offset_mm)[..., None] / field.extent
    # the crossing
    reach = 2.0 * offset_mm
    dt = 2.0 * reach / SURFACE_SEARCH_STEPS
    level = 0.5 * top
    prev = field.sigma(p - n * reach / field.extent)
    t = np.full(top.shape, 2.0 * reach)
    for k in range(1, SURFACE_SEARCH_STEPS + 1):
        s = field.sigma(p + n * (-reach + k * dt) / field.extent)
        tk = -reach + dt * (k - (level - s) / np.maximum(prev - s, 1e-9))
        t = np.where((prev >= level) & (s < level) & (np.abs(tk) < np.abs(t)), tk, t)
        prev = s
    found = t <= reach
    c = p + n * t[..., None] / field.extent
    out_by = n * offset_mm / field.extent
    drop = (field.sigma(c - out_by) - field.sigma(c + out_by)) / safe_top
    tau = sum(field.sigma(c - out_by * ((i + 0.5) / 4.0)) for i in range(4)) * offset_mm / 4.0
    a = (_smoothstep(0.6, 0.9, drop) * _smoothstep(1.0, 3.0, tau))[..., None]
    projected = soft * (1.0 - a) + (c + out_by) * a
    return np.where((moves & found)[..., None], projected, np.where(moves[..., None], soft, p))


def samples(length: float, step: float) -> int:
    return max(1, int(math.ceil(length / step - 1e-9)))


def exit_distance(field: Field, p: np.ndarray, dir_mm: np.ndarray) -> np.ndarray:
    d = np.asarray(dir_mm, np.float64) / field.extent
    s = np.full(p.shape[:-1], 1e30)
    for i in range(3):
        if d[i] > 1e-12:
            s = np.minimum(s, (1.0 - p[..., i]) / d[i])
        elif d[i] < -1e-12:
            s = np.minimum(s, -p[..., i] / d[i])
    return np.maximum(s, 0.0)


def samples_inside(field: Field, p: np.ndarray, dir_mm, t0, dt, n) -> np.ndarray:
    """How many of the samples at t0 + (k + 1/2) dt, k < n, from p along dir_mm lie inside the box
    (the exit distance test of illum_pass.glsl samples_inside; p inside the box)."""
    x = (exit_distance(field, p, dir_mm) - t0) / dt
    return np.clip(np.floor(x - 0.5).astype(np.int64) + 1, 0, n)


def optical_depth(field: Field, p: np.ndarray, dir_mm, length, n) -> np.ndarray:
    """Midpoint rule with n equal steps over length (arrays broadcast with p[..., 0]); a per-sample
    inside test (illum_pass.glsl sigma_clip)."""
    length = np.broadcast_to(np.asarray(length, np.float64), p.shape[:-1])
    n = np.broadcast_to(np.asarray(n, np.int64), p.shape[:-1])
    dt = length / n
    d = np.asarray(dir_mm, np.float64) / field.extent
    tau = np.zeros(p.shape[:-1])
    for k in range(int(n.max())):
        q = p + ((k + 0.5) * dt)[..., None] * d
        tau += np.where(k < n, field.sigma(q), 0.0) * dt
    return tau


# ---------------------------------------------------------------- passes
def lao(field: Field, p: np.ndarray, directions: int, radius: float, step: float | None = None, *,
        count: int | None = None, uniform_contribution: bool = False, emission: bool = False,
        strength: float = 1.0, threshold: float = 0.75, offset: float = 0.0) -> np.ndarray:
    """LAO rgb at points p (..., 3) averaged over the first `count` of `directions`."""
    step = step or field.step
    dirs = direction_set(directions)[: (count or directions)]
    n = samples(radius - offset, step)
    dt = (radius - offset) / n
    total = np.zeros(p.shape[:-1] + (3,))
    for w in dirs:
        d = w * dt / field.extent
        tau = np.zeros(p.shape[:-1])
        light = np.zeros(p.shape[:-1])
        emit = np.zeros(p.shape[:-1] + (3,))
        m = samples_inside(field, p, w, offset, dt, n)  # sigma = 0 beyond the box exit
        for k in range(n):
            q = p + w * offset / field.extent + (k + 0.5) * d
            if emission:  # emission needs colour and value: post-classified, as on the GPU
                t = field.value(q)
                c = field.tf(t)
                s = np.where(k < m, c[..., 3], 0.0)
            else:
                s = np.where(k < m, trilinear(field.sigma_voxels, q), 0.0)
            if emission:
                we = np.clip((t - threshold) * 20.0, 0, 1)
                emit += (np.exp(-tau) * (1 - np.exp(-s * dt)) * we)[..., None] * c[..., :3]
            tau = tau + s * dt
            light += np.exp(-tau)
        a = light / n if uniform_contribution else np.exp(-tau)
        total += a[..., None] + (strength * emit if emission else 0.0)
    return total / len(dirs)


def segments(field: Field, p: np.ndarray, light: np.ndarray, seg_mm: float, step: float) -> np.ndarray:
    length = np.minimum(seg_mm, exit_distance(field, p, light))
    n = np.maximum(1, np.ceil(length / step - 1e-9).astype(np.int64))
    return optical_depth(field, p, light, length, n)


def shadow_brute(field: Field, p: np.ndarray, light: np.ndarray, step: float) -> np.ndarray:
    length = exit_distance(field, p, light)
    n = np.maximum(1, np.ceil(length / step - 1e-9).astype(np.int64))
    return np.exp(-optical_depth(field, p, light, length, n))


def shadow_composite(field: Field, p: np.ndarray, seg_grid: np.ndarray, light: np.ndarray,
                     seg_mm: float) -> np.ndarray:
    """Pass 2 given the segment grid seg_grid[z, y, x] covering the box."""
    n = np.ceil(exit_distance(field, p, light) / seg_mm).astype(np.int64)
    d = np.asarray(light) * seg_mm / field.extent
    tau = np.zeros(p.shape[:-1])
    for j in range(int(n.max(initial=0))):
        tau += np.where(j < n, trilinear(seg_grid, p + j * d), 0.0)
    return np.exp(-tau)


def bilinear(img: np.ndarray, uv: np.ndarray, border: float | None = None) -> np.ndarray:
    """Sample img[b, a] at uv (..., 2) = (a, b), texel centres at (i + 0.5) / n: clamp to edge, or
    with `border` the value of every texel outside the image."""
    if border is not None:
        img = np.pad(img, 1, constant_values=border)
        uv = (np.asarray(uv, np.float64) * (np.array(img.shape[::-1]) - 2) + 1) / np.array(img.shape[::-1])
    nb, na = img.shape
    u = np.asarray(uv, np.float64) * np.array([na, nb], np.float64) - 0.5
    i0 = np.floor(u).astype(np.int64)
    f = u - i0
    out = 0.0
    for db in (0, 1):
        for da in (0, 1):
            ia = np.clip(i0[..., 0] + da, 0, na - 1)
            ib = np.clip(i0[..., 1] + db, 0, nb - 1)
            w = (f[..., 0] if da else 1 - f[..., 0]) * (f[..., 1] if db else 1 - f[..., 1])
            out = out + w * img[ib, ia]
    return out


def shadow_sweep(field: Field, dims, light: np.ndarray, step: float) -> np.ndarray:
    """The slice sweep of shaders/shadow_sweep.comp: slices across `axis` from the light's side,
    T(x) = T~(x + L l) exp(-optical depth of [x, x + L l]), T~ bilinear in the slice before with
    1 outside it and at its faces (1 before the first slice), L the path from one slice to the next."""
    from voxlight.gpu.illumination.passes import sweep_axis

    light = np.asarray(light, np.float64)
    axis, length = sweep_axis(dims, field.extent, light)
    n = samples(length, step)
    pts = grid_points(dims)  # (z, y, x, 3)
    np_axis = 2 - axis  # array axis of the sweep
    out = np.zeros(pts.shape[:-1])
    order = range(dims[axis] - 1, -1, -1) if light[axis] > 0 else range(dims[axis])
    a, b = [k for k in range(3) if k != axis]
    prev = None
    for s in order:
        x = np.take(pts, s, axis=np_axis)  # (.., .., 3) with the remaining array axes (b, a)
        q = x + light * length / field.extent
        n_ab = np.array([dims[a], dims[b]], np.float64)
        c = q[..., [a, b]] * n_ab  # stretched between a face and the first cell centres: 1 at the face
        c = np.where(c < 0.5, 2 * c - 0.5, c)
        c = np.where(c > n_ab - 0.5, 2 * c - n_ab + 0.5, c)
        t_prev = np.ones(x.shape[:-1]) if prev is None else bilinear(prev, c / n_ab, border=1.0)
        t = t_prev * np.exp(-optical_depth(field, x, light, length, n))
        idx = [slice(None)] * 3
        idx[np_axis] = s
        out[tuple(idx)] = t
        prev = t
    return out


def scatter(field: Field, p: np.ndarray, shadow_grid: np.ndarray, light: np.ndarray, directions: int,
            g: float, radius: float, step: float | None = None, count: int | None = None) -> np.ndarray:
    step = step or field.step
    dirs = fibonacci_set(directions, pole=light)[: (count or directions)]
    weights = henyey_greenstein(dirs @ np.asarray(light), g)
    n = samples(radius, step)
    acc = np.zeros(p.shape[:-1])
    for w, wt in zip(dirs, weights):
        t_loc = np.exp(-optical_depth(field, p, w, radius, n))
        t_sh = trilinear(shadow_grid, p + w * radius / field.extent)
        acc += wt * t_loc * t_sh
    return acc / weights.sum()


# ---------------------------------------------------------------- block atlas
def _box_cells(e) -> np.ndarray:
    """Cell indices l (x, y, z) of a box of edges e = (ex, ey, ez), shape (ez, ey, ex, 3) indexed [z, y, x]."""
    ex, ey, ez = (int(v) for v in e)
    z, y, x = np.meshgrid(np.arange(ez), np.arange(ey), np.arange(ex), indexing="ij")
    return np.stack([x, y, z], axis=-1)


def block_offsets(layout) -> tuple[np.ndarray, np.ndarray]:
    """(stride (bz, by, bx, 3) xyz, 0 in empty blocks; atlas offset (bz, by, bx, 3) xyz) per block,
    from the layout's targets (a block's origin is its apron cell's centre k B - s / 2)."""
    bz, by, bx = layout.lod.shape
    stride = np.zeros((bz, by, bx, 3), np.int64)
    offset = np.zeros((bz, by, bx, 3), np.int64)
    for g in layout.groups:
        s = np.asarray(g.stride, np.float64)
        k = np.rint((g.origin + 0.5 * s) / layout.block).astype(np.int64)
        stride[k[:, 2], k[:, 1], k[:, 0]] = g.stride
        offset[k[:, 2], k[:, 1], k[:, 0]] = g.offset[:, :3]
    return stride, offset


def atlas_interior_points(layout):
    """Per target group: p_tex (count, nz, ny, nx, 3) of its interior cells 1..n, as the passes
    evaluate them (positions clamped onto the grid's voxel centres)."""
    grid = np.asarray(layout.grid, np.float64)
    out = []
    for g in layout.groups:
        l = _box_cells(g.interior) + g.apron
        org = g.origin[:, None, None, None, :].astype(np.float64)
        s = np.asarray(g.stride, np.float64)
        out.append(np.clip(org + l * s, 0.5, grid - 0.5) / grid)
    return out


def atlas_from_interior(layout, values, components: int = 1) -> np.ndarray:
    """An atlas array (d, h, w[, c]) with `values` (per group, (count, nz, ny, nx[, c])) at the
    blocks' interior cells and zero in the aprons (fill_aprons fills those)."""
    w, h, d = layout.dims
    atlas = np.zeros((d, h, w) + ((components,) if components > 1 else ()))
    for g, v in zip(layout.groups, values):
        nx, ny, nz = g.interior
        for i in range(g.count):
            o = g.offset[i, :3] + g.apron
            atlas[o[2]:o[2] + nz, o[1]:o[1] + ny, o[0]:o[0] + nx] = v[i]
    return atlas


def fill_aprons(atlas: np.ndarray, layout, interpolate: bool = True) -> np.ndarray:
    """shaders/illum_apron.comp: every apron cell l of a block k (box edges e = n + 2) is filled
    from the block k + dn (dn = +1 / -1 / 0 per axis where l is n + 1 / 0 / inside), which holds
    the apron cell's position: stored at the same strides, its interior cell l - dn n is copied;
    at other strides, it is read there trilinearly from its interior cells (the continuous cell
    index clamped to 1..n of that block); empty or outside the grid, the own cell clamp(l, 1, n).
    interpolate=False: the other strides' cells left as the own cell's copy (the rule before)."""
    out = atlas.copy()
    stride, offset = block_offsets(layout)
    nblocks = np.array(stride.shape[:3][::-1])  # (bx, by, bz)
    for g in layout.groups:
        if not g.apron:
            continue
        e = np.asarray(g.cells, np.int64)
        n = e - 2
        l = _box_cells(e).reshape(-1, 3)
        l = l[np.any((l == 0) | (l == e - 1), axis=1)]
        dn = (l == e - 1).astype(np.int64) - (l == 0)
        s = np.asarray(g.stride, np.int64)
        for i in range(g.count):
            k = np.rint((g.origin[i] + 0.5 * s) / layout.block).astype(np.int64)
            own = g.offset[i, :3].astype(np.int64)
            src = own + np.clip(l, 1, n)
            kb = k + dn
            inb = np.all((kb >= 0) & (kb < nblocks), axis=1)
            kc = np.clip(kb, 0, nblocks - 1)
            nb_stride = stride[kc[:, 2], kc[:, 1], kc[:, 0]]
            same = inb & np.all(nb_stride == s, axis=1)
            other = inb & ~same & np.any(nb_stride > 0, axis=1)
            src[same] = offset[kc[same, 2], kc[same, 1], kc[same, 0]] + l[same] - dn[same] * n
            dst = own + l
            out[dst[:, 2], dst[:, 1], dst[:, 0]] = atlas[src[:, 2], src[:, 1], src[:, 0]]
            if interpolate and other.any():
                so = nb_stride[other].astype(np.float64)
                no = layout.block / so
                pos = g.origin[i].astype(np.float64) + l[other] * s
                c = np.clip((pos - kb[other] * layout.block) / so + 0.5, 1.0, no)
                c0 = np.minimum(np.floor(c), no - 1).astype(np.int64)
                f = c - c0
                base = offset[kc[other, 2], kc[other, 1], kc[other, 0]] + c0
                value = 0.0
                for d in np.ndindex(2, 2, 2):
                    d = np.array(d[::-1])  # x, y, z
                    w = np.prod(np.where(d == 1, f, 1.0 - f), axis=1)
                    q = base + d
                    cell = atlas[q[:, 2], q[:, 1], q[:, 0]].astype(np.float64)
                    value = value + (w if cell.ndim == 1 else w[:, None]) * cell
                do = dst[other]
                out[do[:, 2], do[:, 1], do[:, 0]] = value
    return out


def atlas_lookup(atlas: np.ndarray, layout, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """illumination.glsl's illum_atlas_coord + a trilinear atlas fetch at p_tex (m, 3):
    (values, stored) with stored False in empty blocks (value 0 there)."""
    stride, offset = block_offsets(layout)
    grid = np.asarray(layout.grid, np.float64)
    v = np.clip(p, 0.0, 1.0) * grid
    nb = np.array(stride.shape[:3][::-1])
    b = np.clip(np.floor(v / layout.block).astype(np.int64), 0, nb - 1)
    s = stride[b[:, 2], b[:, 1], b[:, 0]]
    stored = s[:, 0] > 0
    cell = offset[b[:, 2], b[:, 1], b[:, 0]] + (v - b * layout.block) / np.maximum(s, 1) + 1.0
    a_tex = cell / np.asarray(layout.dims, np.float64)
    vals = trilinear(atlas, a_tex) if atlas.ndim == 3 else np.stack(
        [trilinear(atlas[..., c], a_tex) for c in range(atlas.shape[-1])], axis=-1)
    return np.where(stored if vals.ndim == 1 else stored[:, None], vals, 0.0), stored


def atlas_masks(layout) -> tuple[np.ndarray, np.ndarray]:
    """bool (d, h, w) masks of the atlas: (interior cells, apron cells) of every block."""
    w, h, d = layout.dims
    inner = np.zeros((d, h, w), bool)
    box = np.zeros((d, h, w), bool)
    for g in layout.groups:
        (ex, ey, ez), a = g.cells, g.apron
        for o in g.offset[:, :3]:
            box[o[2]:o[2] + ez, o[1]:o[1] + ey, o[0]:o[0] + ex] = True
            inner[o[2] + a:o[2] + ez - a, o[1] + a:o[1] + ey - a, o[0] + a:o[0] + ex - a] = True
    return inner, box & ~inner
