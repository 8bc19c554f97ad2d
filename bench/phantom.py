"""The synthetic CT of the frame and scaling benchmarks (256^3, 512^3): the demo head of
voxlight before issue 9, kept here unchanged so that those benchmarks' figures stay
comparable with the earlier ones in BENCHMARKS.md.  (The embedded demo, voxlight/demo.py,
is a smoother head now; this one has binary edges under a [1 2 1] blur and 8 HU noise.)

Geometry, in mm about the volume centre, LPS: a cranium and face of +40 HU soft tissue,
a skull shell of about +1000 HU 4.5 .. 8 mm thick, brain +30 with ventricles, eye sockets,
jaws with teeth (+1500), a cervical spine (+700) and a +3000 HU fragment; 204.8 mm field of view.
"""

from __future__ import annotations

import numpy as np

from voxlight.volume import Volume

FIELD_OF_VIEW_MM = 204.8
_SEED = 20240611


def ct_phantom(size: int) -> Volume:
    """A CT-like head phantom of size^3 voxels (int16 HU, modality "CT")."""
    size = int(size)
    if size < 16 or size > 512:
        raise ValueError(f"demo volume size must be 16..512, got {size}")
    h = FIELD_OF_VIEW_MM / size  # isotropic spacing, mm
    c = (np.arange(size, dtype=np.float32) - (size - 1) / 2) * np.float32(h)
    z = c[:, None, None]
    y = c[None, :, None]
    x = c[None, None, :]

    hu = np.full((size, size, size), -1000.0, dtype=np.float32)

    def ell(cx, cy, cz, ax, ay, az):
        """Normalised ellipsoid radius (<= 1 inside)."""
        return np.sqrt(((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2 + ((z - cz) / az) ** 2)

    # --- head: cranium + face/jaw ellipsoids, neck below (chin ~ -85, vertex ~ +98)
    cranium = ell(0.0, 0.0, 20.0, 74.0, 92.0, 78.0) <= 1.0
    face = ell(0.0, -25.0, -40.0, 58.0, 62.0, 45.0) <= 1.0
    neck = ((x / 45.0) ** 2 + ((y - 15.0) / 50.0) ** 2 <= 1.0) & (z < -30.0)
    head = cranium | face
    hu[head | neck] = 40.0

    # nose: a ridge on the anterior (low y) skin surface, from between the
    # eyes (bridge, shallow) down to the tip (deep), with nostrils
    front = c[np.argmax(head, axis=1)][:, None, :]  # anterior skin y per (z, x)
    front = np.where(np.any(head, axis=1)[:, None, :], front, 0.0)
    z_tip, z_bridge = -38.0, 14.0
    along = np.clip((z - z_tip) / (z_bridge - z_tip), 0.0, 1.0)  # 0 tip .. 1 bridge
    depth = 4.0 + 22.0 * (1.0 - along) ** 0.7  # how far it stands out, mm
    out = np.clip((front - y) / depth, 0.0, None)  # 0 at the skin .. 1 at the ridge
    half_w = (6.0 + 12.0 * (1.0 - along)) * (1.0 - out) + 2.0
    nose = (z >= z_tip - 4.0) & (z <= z_bridge) & (y <= front + 2.0) & (out <= 1.0) & (np.abs(x) <= half_w)
    hu[nose] = 40.0
    for side in (-1.0, 1.0):
        nostril = ((x - side * 6.0) / 3.5) ** 2 + ((y - front + 10.0) / 7.0) ** 2 + ((z - z_tip - 1.0) / 4.0) ** 2 <= 1.0
        hu[nostril & nose] = -1000.0

    # --- skull vault: a shell whose thickness varies (4.5 .. 8 mm), diploe less dense
    vault_c, vault = 24.0, (68.0, 85.0, 72.0)
    r_skull = ell(0.0, 0.0, vault_c, *vault)
    theta = np.arctan2(y, x)
    thick_mm = 6.0 + 1.5 * np.sin(3.0 * theta) * np.cos((z - vault_c) / 25.0) + 0.5 * np.cos(5.0 * theta)
    inner = 1.0 - thick_mm / 78.0
    z_base = -22.0
    shell = (r_skull <= 1.0) & (r_skull >= inner) & (z > z_base)
    t = (1.0 - r_skull) / np.maximum(1.0 - inner, 1e-6)  # 0 outer table .. 1 inner table
    bone = 1050.0 - 350.0 * np.exp(-((t - 0.5) / 0.2) ** 2)
    hu[shell] = bone[shell]
    base = (r_skull < inner) & (z > z_base) & (z <= z_base + 7.0)  # skull base plate
    hu[base] = 900.0

    # --- brain above the base, two CSF ventricles
    brain = (r_skull < inner) & (z > z_base + 7.0)
    hu[brain] = 30.0
    vent = (((np.abs(x) - 9.0) / 5.0) ** 2 + ((y - 5.0) / 24.0) ** 2 + ((z - 32.0) / 10.0) ** 2) <= 1.0
    hu[vent & brain] = 5.0

    # --- eye sockets at the front (low y): holes in the skull filled with
    # orbital fat (-100 HU), a globe (+20 HU) inside each
    for side in (-1.0, 1.0):
        socket = (ell(side * 31.0, -64.0, 12.0, 17.0, 20.0, 15.0) <= 1.0) & head
        hu[socket] = -100.0
        globe = (ell(side * 31.0, -70.0, 12.0, 11.5, 11.5, 11.5) <= 1.0) & head
        hu[globe] = 20.0
    # nasal aperture: an opening in the facial bone behind the nose
    aperture = (ell(0.0, -70.0, -14.0, 10.0, 14.0, 16.0) <= 1.0) & shell
    hu[aperture] = -600.0

    # --- jaws: maxilla and mandible (horseshoes), teeth between, mandible rami
    def horseshoe(ax, ay, width, z_lo, z_hi, y_c=-25.0):
        rr = np.sqrt((x / ax) ** 2 + ((y - y_c) / ay) ** 2)
        return (np.abs(rr - 1.0) * min(ax, ay) <= width) & (y < y_c + 5.0) & (z >= z_lo) & (z <= z_hi)

    hu[horseshoe(42.0, 50.0, 5.0, -38.0, -28.0) & head] = 1000.0  # maxilla
    hu[horseshoe(40.0, 48.0, 5.0, -82.0, -54.0) & head] = 1100.0  # mandible body
    ramus = (np.abs(np.abs(x) - 40.0) <= 4.0) & (np.abs(y + 20.0) <= 9.0) & (z >= -80.0) & (z <= -30.0)
    hu[ramus & head] = 1100.0
    gaps = np.cos(np.arctan2(y + 25.0, x) * 16.0) > -0.5  # separate the teeth
    hu[horseshoe(40.0, 48.0, 3.5, -53.0, -39.0) & gaps & head] = 1500.0

    # --- cervical spine in the neck, vertebrae separated by discs
    spine = ((x / 9.0) ** 2 + ((y - 32.0) / 9.0) ** 2 <= 1.0) & (z < z_base) & (np.cos(z / 3.5) > -0.6)
    hu[spine & (head | neck)] = 700.0

    # --- a scanner's point spread: a [1 2 1]/4 blur along each axis turns the
    # voxelised tissue edges into smooth partial-volume ramps (no staircase in shading)
    for axis in range(3):
        hu = 0.5 * hu + 0.25 * (np.roll(hu, 1, axis) + np.roll(hu, -1, axis))

    # --- metallic fragment (left frontal lobe, off-centre), kept sharp: metal
    # saturates the scanner
    frag_r = max(2.5, 0.9 * h)
    frag = ((x - 24.0) ** 2 + (y + 38.0) ** 2 + (z - 42.0) ** 2) <= frag_r ** 2
    hu[frag] = 3000.0

    # --- mild deterministic noise, everywhere as in CT
    rng = np.random.default_rng(_SEED)
    hu += rng.standard_normal(hu.shape, dtype=np.float32) * np.float32(8.0)
    data = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)

    origin = tuple(float(-(size - 1) / 2 * h) for _ in range(3))
    return Volume(data=data, spacing=(h, h, h), modality="CT", origin=origin,
                  source_orientation="LPS", name="phantom")
