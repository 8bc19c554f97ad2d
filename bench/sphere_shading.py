"""Rings and seams on the smooth opaque sphere (voxlight.phantoms.sphere), measured against what
is known to be right: on a sphere every illumination term is a smooth function of the surface
normal, and each pixel's normal is known (its ray meets the sphere analytically).  So a frame's
luminance minus the smooth function of the normal that fits it best (a polynomial of degree 4
in the normal's components, plus the Blinn-Phong highlight) is artifact, and

- *rings* are its mean in bins of the normal's angle to the nearest grid axis (rings are
  concentric about the points where the surface is tangent to a grid plane: iso-lines of that
  angle), RMS over the bins: grain averages out in a bin, rings do not;
- a *seam* along a plane z = c (the face between two layers of blocks stored at different levels
  of detail) is a step of it across the plane, against the steps across the planes beside it.

Used by tests/test_rings_and_seams.py and bench/rings_seams.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from voxlight.phantoms import luminance

ISO_HU = 155.0  # CT-AAA's opacity ramp (144..166 HU) is centred here


def iso_radius(radius_mm: float, edge_mm: float = 3.0) -> float:
    """Where the iso-surface at ISO_HU lies in the phantom's partial-volume ramp (-1000..1000 HU
    linearly across edge_mm about radius_mm)."""
    return radius_mm - edge_mm * ISO_HU / 2000.0


def light_direction(req) -> np.ndarray:
    """The unit vector towards the request's light."""
    from voxlight.camera import direction_from_angles

    if hasattr(req, "light"):
        return np.asarray(req.light.direction, np.float64)
    return np.asarray(direction_from_angles(req.light_azimuth, req.light_elevation), np.float64)


def surface_normals(vol, req, radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(normal (h, w, 3), hit (h, w)): where each pixel's ray meets the iso-surface's sphere (the
    volume centred on the sphere, fit "volume" framing)."""
    w, h = req.width, req.height
    cam = req.camera.rays(np.asarray(vol.extent_mm, np.float64), w, h)
    nx = (np.arange(w) + 0.5) / w * 2.0 - 1.0
    ny = (np.arange(h) + 0.5) / h * 2.0 - 1.0
    d = (cam["forward"][None, None] + cam["right"][None, None] * (nx[None, :, None] * cam["half_w"])
         + cam["up"][None, None] * (-ny[:, None, None] * cam["half_h"]))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    eye = np.asarray(cam["eye"], np.float64)
    b = d @ eye
    disc = b * b - (eye @ eye - iso_radius(radius_mm) ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    p = eye + t[..., None] * d
    return p / np.linalg.norm(p, axis=-1, keepdims=True), hit


class Shading:
    """A frame of the sphere against the smooth function of the normal that fits it best."""

    def __init__(self, rgba: np.ndarray, vol, req, radius_mm: float, shininess: float):
        self.rgba = np.asarray(rgba)
        self.radius = iso_radius(radius_mm)
        self.normal, self.hit = surface_normals(vol, req, radius_mm)
        self.lum = luminance(self.rgba)
        light = light_direction(req)
        eye = -np.asarray(req.camera.basis()[2])
        half = (light + eye) / np.linalg.norm(light + eye)
        n = self.normal
        # the lit face, away from the silhouette and the terminator, not clipped
        self.mask = (self.hit & (n @ eye > 0.45) & (n @ light > 0.25)
                     & (self.rgba[..., :3].max(axis=-1) < 254) & (self.rgba[..., 3] > 250))
        x, y, z = (n[..., i][self.mask] for i in range(3))
        terms = [x ** i * y ** j * z ** k for i in range(5) for j in range(5 - i) for k in range(5 - i - j)]
        # the highlight, too sharp for the polynomial, times a linear light (lao_diffuse scales it
        # by the LAO light)
        spec = np.maximum(n[self.mask] @ half, 0.0) ** float(shininess)
        terms += [spec, spec * x, spec * y, spec * z]
        basis = np.stack(terms, axis=-1)
        coef, *_ = np.linalg.lstsq(basis, self.lum[self.mask], rcond=None)
        self.residual = np.zeros_like(self.lum)
        self.residual[self.mask] = self.lum[self.mask] - basis @ coef

    def rings(self, first_deg: float = 3.0, last_deg: float = 35.0, bin_deg: float = 0.5) -> float:
        """RMS over the bins of the residual's mean by the normal's angle to the nearest grid axis."""
        angle = np.degrees(np.arccos(np.clip(np.abs(self.normal).max(axis=-1), 0.0, 1.0)))
        sel = self.mask & (angle >= first_deg) & (angle < last_deg)
        bins = ((angle[sel] - first_deg) / bin_deg).astype(int)
        count = np.bincount(bins)
        profile = np.bincount(bins, self.residual[sel]) / np.maximum(count, 1)
        return float(np.sqrt((profile[count >= 10] ** 2).mean()))

    def steps(self, planes_mm, band_mm: float = 1.0, half_width_mm: float = 12.0) -> np.ndarray:
        """The residual's step across each plane z = c: its mean over the band_mm above minus the
        band_mm below, within half_width_mm of the sagittal midline."""
        p = self.normal * self.radius
        near = self.mask & (np.abs(p[..., 0]) < half_width_mm)
        z = p[..., 2]

        def band(lo, hi):
            sel = near & (z >= lo) & (z < hi)
            if sel.sum() < 8:
                raise ValueError(f"too few lit pixels between z = {lo} and {hi} mm ({sel.sum()})")
            return float(self.residual[sel].mean())

        return np.array([band(c, c + band_mm) - band(c - band_mm, c) for c in planes_mm])

    def residual_image(self, gain: float = 10.0, zoom: int = 4) -> np.ndarray:
        """The residual as grey levels (128 + gain x residual), each pixel zoom x zoom."""
        res = np.clip(128 + gain * self.residual, 0, 255).astype(np.uint8)
        return np.kron(res, np.ones((zoom, zoom), np.uint8))

    def save(self, folder: Path, name: str) -> str:
        from voxlight.encode import write_image

        folder.mkdir(parents=True, exist_ok=True)
        write_image(str(folder / f"{name}-frame.png"), np.ascontiguousarray(self.rgba))
        write_image(str(folder / f"{name}-residual.png"), np.dstack([self.residual_image()] * 3))
        return f"see {folder}/{name}-residual.png (x10, zoomed 4x) and -frame.png"
