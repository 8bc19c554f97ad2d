"""Deterministic low-discrepancy direction sets on the unit sphere.

A spherical Fibonacci-style set of n points: z takes each of n equal-area
bands once, visited in *bit-reversed* band order, and the j-th point's
azimuth advances by the golden angle in visiting order (j * 2.39996 rad).
Every prefix is then itself stratified in z with well-spread azimuths (a
Hammersley construction with a golden-ratio second coordinate), so the
running average after the first few directions of an incremental
refinement is already a usable estimate, and after all n it is a full
equal-area quadrature.  No randomness: step N is reproducible.
"""

from __future__ import annotations

import math

import numpy as np

GOLDEN_ANGLE = math.pi * (3.0 - math.sqrt(5.0))


def _bit_reversed_order(n: int) -> np.ndarray:
    bits = max(1, (n - 1).bit_length())
    idx = np.arange(1 << bits, dtype=np.int64)
    rev = np.zeros_like(idx)
    for b in range(bits):
        rev |= ((idx >> b) & 1) << (bits - 1 - b)
    return rev[rev < n]


def progressive_sphere(n: int) -> np.ndarray:
    """(n, 3) unit vectors in progressive order, about the +z axis."""
    if n < 1:
        raise ValueError("need at least one direction")
    band = _bit_reversed_order(n).astype(np.float64)
    z = 1.0 - (2.0 * band + 1.0) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.arange(n, dtype=np.float64) * GOLDEN_ANGLE
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _frame(pole: np.ndarray) -> np.ndarray:
    """Rotation matrix whose third column is `pole`."""
    w = np.asarray(pole, np.float64)
    w = w / np.linalg.norm(w)
    a = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, w)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    return np.stack([u, v, w], axis=1)


# A fixed, irrational-looking tilt so that no LAO direction is axis aligned.
_LAO_POLE = np.array([0.2113248654, 0.3660254038, 0.9063077870])


def direction_set(n: int, pole: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) unit vectors in progressive (bit-reversed) order.

    `pole`: the set's axis (the first direction is the one nearest to it);
    the scattering pass puts it on the light direction so that the first
    step already samples the forward-scattering peak.
    """
    dirs = progressive_sphere(n)
    rot = _frame(_LAO_POLE if pole is None else pole)
    return dirs @ rot.T


def henyey_greenstein(cos_theta: np.ndarray, g: float) -> np.ndarray:
    """Henyey-Greenstein phase function (normalised over the sphere, 1/sr)."""
    g = float(g)
    return (1.0 - g * g) / (4.0 * math.pi * np.power(1.0 + g * g - 2.0 * g * np.asarray(cos_theta), 1.5))
