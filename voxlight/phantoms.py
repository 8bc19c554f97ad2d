"""Analytic phantoms whose right picture is known, for the quality benchmark and the tests.

Each is a CT-like volume (int16 HU: air -1000, the object +1000) with a partial-volume edge:
the value runs linearly from the object's to the air's across `edge_mm` around the surface,
centred on it, as a scanner's point spread blurs it.  So the opaque presets' iso-surfaces
(CT-AAA's ramp at 144..166 HU, CT-Bones' at 150..280 HU) are smooth surfaces at any
resolution and any light on them is smooth too:

* `sphere`: a ball about the volume centre (isotropic or anisotropic voxels); on its lit
  side every illumination term is a smooth function of the normal, so grain or rings in
  a picture of it are artifacts;
* `wall`: a flat slab across the volume, its face towards anterior (-y), with a small
  block standing in front of it (the occluder); lit from the front its face is
  unshadowed except for the occluder's cast shadow;
* `shell`: a thin spherical shell (a skull-like layer 2 mm thick).

Geometry in mm about the volume centre, LPS like every volume here (data[z, y, x]).
"""

from __future__ import annotations

import numpy as np

from .volume import Volume

OBJECT_HU = 1000.0
AIR_HU = -1000.0


def _grid(shape: tuple[int, int, int], spacing: tuple[float, float, float]):
    """Voxel-centre coordinates (z, y, x) in mm about the volume centre, broadcastable."""
    nz, ny, nx = shape
    sx, sy, sz = spacing
    z = ((np.arange(nz, dtype=np.float32) - (nz - 1) / 2) * sz)[:, None, None]
    y = ((np.arange(ny, dtype=np.float32) - (ny - 1) / 2) * sy)[None, :, None]
    x = ((np.arange(nx, dtype=np.float32) - (nx - 1) / 2) * sx)[None, None, :]
    return z, y, x


def _painted(signed_distance: np.ndarray, edge_mm: float) -> np.ndarray:
    """HU from a signed distance (negative inside): a linear partial-volume ramp of edge_mm."""
    inside = np.clip(0.5 - signed_distance / float(edge_mm), 0.0, 1.0)
    return (AIR_HU + (OBJECT_HU - AIR_HU) * inside).astype(np.int16)


def _volume(hu: np.ndarray, spacing, name: str) -> Volume:
    return Volume(data=hu, spacing=tuple(float(s) for s in spacing), modality="CT", name=name)


def _shape(field_mm: float, spacing) -> tuple[int, int, int]:
    sx, sy, sz = spacing
    return tuple(int(round(field_mm / s)) for s in (sz, sy, sx))  # type: ignore[return-value]


def sphere(radius_mm: float = 60.0, spacing=(1.0, 1.0, 1.0), edge_mm: float = 3.0,
           field_mm: float = 160.0) -> Volume:
    """A ball of radius_mm about the centre of a field_mm cube."""
    z, y, x = _grid(_shape(field_mm, spacing), spacing)
    r = np.sqrt(x * x + y * y + z * z)
    return _volume(_painted(r - radius_mm, edge_mm), spacing, "sphere")


def shell(radius_mm: float = 60.0, thickness_mm: float = 2.0, spacing=(1.0, 1.0, 1.0), edge_mm: float = 1.5,
          field_mm: float = 160.0) -> Volume:
    """A spherical shell: outer radius radius_mm, thickness_mm thick."""
    z, y, x = _grid(_shape(field_mm, spacing), spacing)
    r = np.sqrt(x * x + y * y + z * z)
    sd = np.abs(r - (radius_mm - thickness_mm / 2)) - thickness_mm / 2
    return _volume(_painted(sd, edge_mm), spacing, "shell")


# The wall's layout (mm about the centre): its face at y = WALL_FACE_Y looking anterior
# (towards -y); the occluder a box in front of it.
WALL_FACE_Y = 10.0
WALL_THICKNESS = 30.0
OCCLUDER_HALF = (12.0, 6.0, 12.0)  # half sizes x, y, z
OCCLUDER_CENTRE = (0.0, WALL_FACE_Y - 30.0, 0.0)


def wall(spacing=(1.0, 1.0, 1.0), edge_mm: float = 3.0, field_mm: float = 160.0) -> Volume:
    """A flat slab filling the volume's x and z, its face towards -y, and a box in front of it."""
    z, y, x = _grid(_shape(field_mm, spacing), spacing)
    slab = np.maximum(WALL_FACE_Y - y, y - (WALL_FACE_Y + WALL_THICKNESS))
    slab = np.broadcast_to(slab, np.broadcast_shapes(z.shape, y.shape, x.shape))
    cx, cy, cz = OCCLUDER_CENTRE
    hx, hy, hz = OCCLUDER_HALF
    q = np.maximum(np.maximum(np.abs(x - cx) - hx, np.abs(y - cy) - hy), np.abs(z - cz) - hz)
    return _volume(_painted(np.minimum(slab, q), edge_mm), spacing, "wall")


PHANTOMS = {"sphere": sphere, "shell": shell, "wall": wall}


# ---------------------------------------------------------------- what is right in a picture of them
LUMA = np.array([0.2126, 0.7152, 0.0722])  # Rec. 709
HIGH_PASS_SIGMA_PX = 3.0


def luminance(rgba: np.ndarray) -> np.ndarray:
    """Grey levels 0..255 of an RGB(A) uint8 picture."""
    return np.asarray(rgba, np.float64)[..., :3] @ LUMA


def high_pass(lum: np.ndarray) -> np.ndarray:
    """|lum - its Gaussian blur of HIGH_PASS_SIGMA_PX|: what on a smooth surface is grain or rings."""
    from scipy.ndimage import gaussian_filter

    return np.abs(lum - gaussian_filter(lum, HIGH_PASS_SIGMA_PX))


def lit_face(rgba: np.ndarray, erode_px: int = 6) -> np.ndarray:
    """The pixels of a sphere's lit face in a picture of it (diffuse's: bright where lit):
    opaque, at least half as bright as the brightest, eroded away from the silhouette and the
    terminator (where the picture is not smooth)."""
    from scipy.ndimage import binary_erosion

    lum = luminance(rgba)
    opaque = np.asarray(rgba)[..., 3] >= 250
    lit = opaque & (lum >= 0.5 * lum[opaque].max())
    return binary_erosion(lit, iterations=erode_px)
