"""Deterministic direction sets on the unit sphere: rotated regular tetrahedra, four
directions a step, for LAO (direction_set), and a progressive spherical Fibonacci set, one a
step, for first-order scattering (fibonacci_set); the Henyey-Greenstein phase function.
No randomness at run time (a seeded pool of rotations): refinement step N is reproducible."""

from __future__ import annotations

import functools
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


# A fixed, irrational-looking tilt so that no direction is axis aligned.
_FIB_POLE = np.array([0.2113248654, 0.3660254038, 0.9063077870])


def fibonacci_set(n: int, pole: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) unit vectors in progressive (bit-reversed) order: a spherical Fibonacci set
    whose z bands are visited in bit-reversed order, each prefix stratified in z.  The
    scattering pass refines one direction a step, where its prefixes of 1, 2, 3 are better
    spread than a tetrahedron's part; `pole`: the set's axis (the first direction is the one
    nearest to it), the light, so the first step samples the forward-scattering peak.
    """
    dirs = progressive_sphere(n)
    rot = _frame(_FIB_POLE if pole is None else pole)
    return dirs @ rot.T


_TETRAHEDRON = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], np.float64) / math.sqrt(3.0)
_TETRA_POOL, _TETRA_SEED = 4096, 20240611


@functools.lru_cache(maxsize=16)
def _tetrahedra(groups: int) -> np.ndarray:
    """(4 groups, 3) directions: `groups` rotated regular tetrahedra, each rotation the one of a
    seeded pool of random rotations whose nearest vertex is farthest from the directions chosen
    before (farthest-point order)."""
    q = np.random.default_rng(_TETRA_SEED).standard_normal((_TETRA_POOL, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    rot = np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                    2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                    2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1).reshape(-1, 3, 3)
    cands = np.einsum("vc,prc->pvr", _TETRAHEDRON, rot)  # (pool, 4, 3)
    chosen = [cands[0]]
    nearest = np.full(_TETRA_POOL, -1.0)
    for _ in range(groups - 1):
        nearest = np.maximum(nearest, np.einsum("pvc,mc->pvm", cands, chosen[-1]).max(axis=(1, 2)))
        chosen.append(cands[int(np.argmin(nearest))])
    return np.concatenate(chosen)


def direction_set(n: int, pole: np.ndarray | None = None) -> np.ndarray:
    """(n, 3) LAO directions in refinement order: groups of 4 forming regular tetrahedra, each
    rotated to fill the gaps the earlier ones leave; `pole`: the whole set turned so that its
    first direction is the pole.  Every group has zero mean and an isotropic
    second moment, so each refinement step's running average is unbiased to second order: the
    picture neither brightens nor darkens as directions come in, and the error falls step by
    step.  (The spherical Fibonacci set in bit-reversed order used before leaned towards its pole
    at every step: the first LAO step was 10 % too bright on the MR head, and a half-space's
    LAO after 4 / 32 directions was off by 0.078 / 0.021 against 0.016 / 0.0045 here.)"""
    if n < 1:
        raise ValueError("need at least one direction")
    dirs = _tetrahedra(-(-n // 4))[:n].copy()
    if pole is None:
        return dirs
    # the rotation taking dirs[0] to the pole (about their common normal)
    a, b = dirs[0], np.asarray(pole, np.float64) / np.linalg.norm(pole)
    v, c = np.cross(a, b), float(a @ b)
    if np.linalg.norm(v) < 1e-12:
        return dirs if c > 0 else -dirs
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    rot = np.eye(3) + k + k @ k * (1.0 / (1.0 + c))
    return dirs @ rot.T


def henyey_greenstein(cos_theta: np.ndarray, g: float) -> np.ndarray:
    """Henyey-Greenstein phase function (normalised over the sphere, 1/sr)."""
    g = float(g)
    return (1.0 - g * g) / (4.0 * math.pi * np.power(1.0 + g * g - 2.0 * g * np.asarray(cos_theta), 1.5))
