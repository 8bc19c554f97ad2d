"""The embedded demo volume: a synthetic CT head, generated in code.

`voxlight serve` shows it when no volume is loaded, so a first run draws a
picture without any data files.  It is deterministic (seeded noise) and
fast (about a second for 128^3).

Every structure is a smooth solid given by an (approximate) signed distance
in mm, painted in order with a partial-volume edge: the fraction of a voxel
inside a surface falls from 1 to 0 over about a voxel, as a scanner's point
spread blurs it.  So iso-surfaces are smooth at any resolution (no voxel
terraces, no rings on the cranium) and CT-Bone shows a skull, not a lattice.

Geometry, in mm about the volume centre, LPS (x Left, y Posterior,
z Superior; data[z, y, x]); the field of view is 205 mm on every axis:

* air -1000 HU; the head's soft tissue (+5: skin, fat and muscle) over a cranium, a face and a neck;
* a skull of cortical tables (+1250) around a diploe (+850), 6 .. 8 mm thick,
  thicker at the back, with a skull base; brain +35 with two CSF ventricles (+8);
* the face is anterior (low y): a nose, a facial skeleton (+1150) with two orbits
  (fat -90, globes +12) and the nasal aperture, the maxilla and the mandible (+1250)
  with a row of teeth (+2000) in each, the mandible's rami up to the skull base;
* a cervical spine of vertebral bodies (+800) and discs (+90) in the neck;
* a small dense metallic fragment (+3000 HU, about 3 voxels across) in the left
  frontal brain, for the emission demo of LAO;
* mild, spatially correlated noise (about 3 HU), as in CT.
"""

from __future__ import annotations

import numpy as np

from .volume import Volume

DEMO_ID = "demo"

FIELD_OF_VIEW_MM = 204.8
_SEED = 20240611


class _Grid:
    """Voxel-centre coordinates (mm, float32) and the painting of smooth solids; `slab(z0, z1)`
    is the same for the slices between two heights (small structures cost only their slab)."""

    def __init__(self, size: int, hu: np.ndarray | None = None, z_index: slice = slice(None)):
        self.h = FIELD_OF_VIEW_MM / size
        c = (np.arange(size, dtype=np.float32) - (size - 1) / 2) * np.float32(self.h)
        self.size = size
        self.z, self.y, self.x = c[z_index, None, None], c[None, :, None], c[None, None, :]
        self.hu = np.full((size, size, size), -1000.0, dtype=np.float32) if hu is None else hu
        self.edge = np.float32(0.9 * self.h)  # partial-volume ramp: tanh over about two voxels, a CT's blur

    def slab(self, z0: float, z1: float) -> "_Grid":
        c = (np.arange(self.size) - (self.size - 1) / 2) * self.h
        k = np.flatnonzero((c >= z0) & (c <= z1))
        z_index = slice(int(k[0]), int(k[-1]) + 1) if len(k) else slice(0, 0)
        return _Grid(self.size, self.hu[z_index], z_index)

    def inside(self, d: np.ndarray) -> np.ndarray:
        """Fraction of each voxel inside the surface d = 0 (d < 0 inside, mm)."""
        return 0.5 - 0.5 * np.tanh(d / self.edge)

    def paint(self, d: np.ndarray, value, where=None) -> None:
        """Fill the solid d < 0 with `value` (a number or an array), blending at its edge."""
        f = self.inside(d)
        if where is not None:
            f = f * where
        self.hu += f * (np.asarray(value, np.float32) - self.hu)

    def ellipsoid(self, centre, radii) -> np.ndarray:
        """Approximate signed distance to an ellipsoid (Quilez): exact on the axes, smooth."""
        px = (self.x - centre[0]) / radii[0]
        py = (self.y - centre[1]) / radii[1]
        pz = (self.z - centre[2]) / radii[2]
        k0 = np.sqrt(px * px + py * py + pz * pz)
        k1 = np.sqrt((px / radii[0]) ** 2 + (py / radii[1]) ** 2 + (pz / radii[2]) ** 2)
        return k0 * (k0 - 1.0) / np.maximum(k1, 1e-6)

    def capsule(self, a, b, radius) -> np.ndarray:
        """Signed distance to the segment a-b thickened by `radius`."""
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        ab = b - a
        px, py, pz = self.x - a[0], self.y - a[1], self.z - a[2]
        t = np.clip((px * ab[0] + py * ab[1] + pz * ab[2]) / float(ab @ ab), 0.0, 1.0)
        return np.sqrt((px - t * ab[0]) ** 2 + (py - t * ab[1]) ** 2 + (pz - t * ab[2]) ** 2) - radius

    def arch(self, half_width, depth, y0, z0, radius, height, gap=0.0) -> np.ndarray:
        """A dental arch: the tube (elliptic in z, `radius` wide, `height` tall) along the front half
        of the ellipse x = half_width sin t, y = y0 - depth cos t (|t| <= 100 deg) at height z0;
        gap > 0 leaves out the middle (|x| < gap)."""
        d = np.full(self.hu.shape, 1e3, np.float32)
        for t in np.radians(np.linspace(-100.0, 100.0, 31)):
            px, py = half_width * np.sin(t), y0 - depth * np.cos(t)
            if abs(px) < gap:
                continue
            r = np.sqrt((self.x - px) ** 2 + (self.y - py) ** 2 + ((self.z - z0) * (radius / height)) ** 2)
            d = np.minimum(d, r - radius)
        return d


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Smooth union of two signed distances (blend radius k mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def demo_volume(size: int = 128) -> Volume:
    """A CT-like head phantom of size^3 voxels (int16 HU, modality "CT")."""
    size = int(size)
    if size < 16 or size > 512:
        raise ValueError(f"demo volume size must be 16..512, got {size}")
    g = _Grid(size)
    x, y, z = g.x, g.y, g.z

    # --- the head: cranium, face and neck, smoothly joined
    cranium = g.ellipsoid((0.0, 0.0, 17.0), (73.0, 88.0, 76.0))  # the vertex 10 mm under the top
    face = g.ellipsoid((0.0, -24.0, -36.0), (56.0, 60.0, 46.0))
    neck = np.maximum(np.sqrt((x / 44.0) ** 2 + ((y - 16.0) / 48.0) ** 2) * 44.0 - 44.0, z + 30.0)  # to the bottom
    head = _smin(_smin(cranium, face, 18.0), neck, 14.0)
    nose = _smin(g.capsule((0.0, -70.0, 10.0), (0.0, -88.0, -24.0), 6.0),
                 g.ellipsoid((0.0, -80.0, -26.0), (13.0, 11.0, 9.0)), 6.0)
    head = _smin(head, nose, 8.0)
    g.paint(head, 5.0)
    for side in (-1.0, 1.0):  # nostrils
        g.paint(g.ellipsoid((side * 6.0, -86.0, -31.0), (3.2, 4.5, 3.0)), -1000.0)

    # --- skull vault: tables and diploe between the outer surface (6 mm under the skin) and
    # the inner one; thicker at the back; the skull base closes it below
    outer = cranium + 6.0
    thickness = 6.0 + 2.0 * np.clip((y + 20.0) / 90.0, 0.0, 1.0)
    inner = -(outer + thickness)  # outside the inner surface: > 0
    vault = np.maximum(outer, inner)
    base_z = -22.0
    vault = np.maximum(vault, base_z - z)
    mid = outer + 0.5 * thickness  # the diploe sits mid-shell, no narrower than the voxels resolve
    bone = 1250.0 - 400.0 * np.exp(-(mid / np.maximum(0.3 * thickness, 1.3 * g.h)) ** 2)
    g.paint(vault, bone)
    inside_skull = -inner  # < 0 inside the inner surface
    skull_base = np.maximum(np.maximum(inside_skull, np.abs(z - (base_z + 3.0)) - 3.0), y - 60.0)
    g.paint(skull_base, 1100.0)

    # --- brain, ventricles
    brain = np.maximum(inside_skull + 1.0, (base_z + 6.0) - z)
    g.paint(brain, 35.0)
    for side in (-1.0, 1.0):
        g.paint(g.ellipsoid((side * 8.0, 6.0, 30.0), (5.5, 24.0, 9.0)), 8.0)

    # --- facial skeleton: a shell under the face's soft tissue from the brow to the upper jaw,
    # with the orbits (fat, a globe in each) and the nasal aperture cut out of it
    facial = np.maximum(np.maximum(face + 6.0, -(face + 10.5)), np.maximum(y + 18.0, np.abs(z + 6.0) - 30.0))
    orbits = [g.ellipsoid((side * 31.0, -62.0, 12.0), (16.0, 22.0, 14.0)) for side in (-1.0, 1.0)]
    aperture = g.ellipsoid((0.0, -74.0, -14.0), (10.0, 16.0, 15.0))
    holes = np.minimum(np.minimum(orbits[0], orbits[1]), aperture)
    g.paint(np.maximum(facial, -holes), 1150.0)
    for side, orbit in zip((-1.0, 1.0), orbits):
        g.paint(np.maximum(orbit, head + 2.0), -90.0)
        g.paint(g.ellipsoid((side * 31.0, -69.0, 12.0), (11.5, 11.5, 11.5)), 12.0)
    g.paint(np.maximum(aperture, head + 2.0), -600.0)  # the nasal cavity's air

    # --- maxilla and mandible with teeth, the mandible's rami
    s = g.slab(-32.0 - 16.0, -32.0 + 16.0)
    s.paint(s.arch(40.0, 44.0, -20.0, -32.0, 6.5, 9.0), 1250.0)             # maxilla
    s = g.slab(-68.0 - 20.0, -68.0 + 20.0)
    s.paint(s.arch(40.0, 46.0, -22.0, -68.0, 6.0, 12.0), 1250.0)            # mandible body
    for side in (-1.0, 1.0):
        s = g.slab(-75.0, -18.0)
        s.paint(s.capsule((side * 44.0, -10.0, -66.0), (side * 46.0, 6.0, -26.0), 5.0), 1250.0)
    for z0, half_width, depth, y0 in ((-41.0, 38.0, 42.0, -22.0), (-54.0, 37.0, 43.0, -23.0)):
        s = g.slab(z0 - 10.0, z0 + 10.0)
        teeth = np.full(s.hu.shape, 1e3, np.float32)
        for t in np.radians(np.linspace(-88.0, 88.0, 14)):
            c = (half_width * np.sin(t), y0 - depth * np.cos(t), z0)
            teeth = np.minimum(teeth, s.ellipsoid(c, (3.6, 3.6, 5.5)))
        s.paint(teeth, 2000.0)

    # --- cervical spine: vertebral bodies and discs, the canal behind them
    for k in range(7):
        zc = -38.0 - 15.0 * k
        if zc - 7.0 < -FIELD_OF_VIEW_MM / 2:
            break
        s = g.slab(zc - 14.0, zc + 8.0)
        s.paint(np.maximum(np.sqrt(s.x ** 2 + (s.y - 30.0) ** 2) - 9.0, np.abs(s.z - zc) - 5.5), 800.0)
        s.paint(np.maximum(np.sqrt(s.x ** 2 + (s.y - 30.0) ** 2) - 8.5, np.abs(s.z - zc + 7.5) - 1.6), 90.0)
        s.paint(s.capsule((0.0, 44.0, zc), (0.0, 58.0, zc - 4.0), 3.0), 800.0)  # spinous process

    # --- mild correlated noise, everywhere as in CT (a [1 2 1]/4 blur per axis of white noise)
    rng = np.random.default_rng(_SEED)
    noise = rng.standard_normal(g.hu.shape, dtype=np.float32) * np.float32(9.0)
    for axis in range(3):
        noise = 0.5 * noise + 0.25 * (np.roll(noise, 1, axis) + np.roll(noise, -1, axis))
    g.hu += noise

    # --- metallic fragment (left frontal lobe, off-centre), kept sharp: metal saturates the scanner
    frag_r = max(2.5, 0.9 * g.h)
    g.hu[((x - 24.0) ** 2 + (y + 38.0) ** 2 + (z - 42.0) ** 2) <= frag_r ** 2] = 3000.0

    data = np.clip(np.rint(g.hu), -1024, 3071).astype(np.int16)
    origin = tuple(float(-(size - 1) / 2 * g.h) for _ in range(3))
    return Volume(data=data, spacing=(g.h, g.h, g.h), modality="CT", origin=origin,
                  source_orientation="LPS", name="demo")
