"""numpy reference of the ray caster for axis-aligned orthographic views.

The view is the anterior one (azimuth 0, elevation 0): rays run along +y
(anterior -> posterior), image columns are x, image rows are z from the top.
With an image of nx by nz pixels and the zoom chosen so the view fits the
volume's x-z face, every pixel centre is a voxel centre in x and z, and the
samples along y are at the same positions as the GPU's: y_k at
(k + 0.5) * step from the face, trilinear = linear along y.
"""

from __future__ import annotations

import numpy as np

from voxlight.camera import Camera


def fitting_camera(volume) -> Camera:
    extent = np.asarray(volume.extent_mm)
    radius = 0.5 * np.linalg.norm(extent)
    return Camera(projection="orthographic", zoom=radius / (extent[2] / 2), fit="volume")


def normalised(volume) -> np.ndarray:
    vmin, vmax = volume.value_range
    t = (volume.data.astype(np.float64) - vmin) / (vmax - vmin)
    return np.rint(t * 65535) / 65535  # the R16 texture's quantisation


def samples_along_y(volume, samples_per_voxel: float = 1.0) -> tuple[np.ndarray, float]:
    """Normalised values at the ray samples: array [k, z, x] and the step in mm."""
    t = normalised(volume)
    ny = volume.data.shape[1]
    sy = volume.spacing[1]
    step = min(volume.spacing) / samples_per_voxel
    extent_y = ny * sy
    n = int(np.ceil(extent_y / step - 0.5 - 1e-9))
    pos = (np.arange(n) + 0.5) * step / extent_y * ny - 0.5  # voxel index space
    pos = np.clip(pos, 0, ny - 1)
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, ny - 1)
    w = (pos - i0)[:, None, None]
    vals = t[:, i0, :].transpose(1, 0, 2) * (1 - w) + t[:, i1, :].transpose(1, 0, 2) * w
    return vals, step


def emission_absorption(volume, tf, background=(0, 0, 0, 1), samples_per_voxel: float = 1.0) -> np.ndarray:
    """Front-to-back emission-absorption with point-sampled classification.

    Returns (nz, nx, 4) float in 0..1 with row 0 = top (highest z)."""
    vals, step = samples_along_y(volume, samples_per_voxel)
    vmin, vmax = volume.value_range
    table = tf.lookup_table(vmin, vmax, 1024).astype(np.float64)
    grid = np.linspace(0, 1, 1024)
    rgb = np.stack([np.interp(vals, grid, table[:, c]) for c in range(3)], axis=-1)
    sigma = np.interp(vals, grid, table[:, 3])
    alpha = 1 - np.exp(-sigma * step)
    if tf.gradient_opacity is not None:  # the extinction times the factor: opacity 1 - (1 - a)^g
        alpha = 1 - (1 - alpha) ** gradient_factors_along_y(volume, tf, samples_per_voxel)
    acc = np.zeros(vals.shape[1:] + (4,))
    for k in range(vals.shape[0]):
        live = acc[..., 3] < 0.995  # early ray termination, as on the GPU
        a = alpha[k] * live
        acc[..., :3] += ((1 - acc[..., 3]) * a)[..., None] * rgb[k]
        acc[..., 3] += (1 - acc[..., 3]) * a
    bg = np.asarray(background, float)
    out = np.empty_like(acc)
    out[..., :3] = acc[..., :3] + (1 - acc[..., 3:4]) * bg[:3] * bg[3]
    out[..., 3] = acc[..., 3] + (1 - acc[..., 3]) * bg[3]
    return out[::-1]


def gradient_factors_along_y(volume, tf, samples_per_voxel: float = 1.0) -> np.ndarray:
    """The gradient opacity's factor [k, z, x] of each ray segment, as the GPU reads it at the
    segment's midpoint: central differences of the normalised value per mm at the voxels
    (clamped at the faces, gradient.comp), the magnitude stored as |grad| * GRADIENT_SCALE in
    a half float (clamped to 1), linear along y, then the factor's table (gpu/gradient_opacity.py)."""
    from voxlight.gpu.gradient_opacity import GRADIENT_SCALE, TABLE_SIZE

    t = normalised(volume)  # (z, y, x)
    grad = []
    for axis, spacing in ((2, volume.spacing[0]), (1, volume.spacing[1]), (0, volume.spacing[2])):
        n = t.shape[axis]
        idx = np.arange(n)
        up, down = np.take(t, np.minimum(idx + 1, n - 1), axis=axis), np.take(t, np.maximum(idx - 1, 0), axis=axis)
        grad.append((up - down) / (2 * spacing))
    stored = np.clip(np.sqrt(sum(g * g for g in grad)) * GRADIENT_SCALE, 0, 1).astype(np.float16).astype(np.float64)
    ny, sy = t.shape[1], volume.spacing[1]
    step = min(volume.spacing) / samples_per_voxel
    n = int(np.ceil(ny * sy / step - 0.5 - 1e-9))
    pos = np.clip(np.arange(n) * step / (ny * sy) * ny - 0.5, 0, ny - 1)  # sample k's midpoint: k * step
    i0 = np.floor(pos).astype(int)
    i1 = np.minimum(i0 + 1, ny - 1)
    w = (pos - i0)[:, None, None]
    along = stored[:, i0, :].transpose(1, 0, 2) * (1 - w) + stored[:, i1, :].transpose(1, 0, 2) * w
    vmin, vmax = volume.value_range
    table = tf.gradient_opacity_table((vmax - vmin) / GRADIENT_SCALE, TABLE_SIZE).astype(np.float64)
    return np.interp(along, np.linspace(0, 1, TABLE_SIZE), table)


def mip(volume, samples_per_voxel: float = 1.0) -> np.ndarray:
    vals, _ = samples_along_y(volume, samples_per_voxel)
    return vals.max(axis=0)[::-1]


def average(volume, samples_per_voxel: float = 1.0) -> np.ndarray:
    vals, _ = samples_along_y(volume, samples_per_voxel)
    return vals.mean(axis=0)[::-1]
