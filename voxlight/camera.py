"""Camera and light geometry in the patient frame (plain numpy, no GL).

World space is millimetres in the LPS patient frame with the volume's box
centred at the origin.  azimuth 0 / elevation 0 looks at the patient's face
(camera on the anterior side, -y, looking towards +y, superior up, the
patient's left on the viewer's right); azimuth rotates about the superior
axis, elevation tilts the camera towards superior.  The light uses the same
angles for the direction *towards* the light.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .params import param

FOV_Y_DEG = 30.0


def direction_from_angles(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the volume centre towards the camera or the light."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])


@dataclass(frozen=True)
class Camera:
    azimuth: float = param(0.0, "camera degrees about the superior axis; 0 = anterior view", ge=-1e6, le=1e6)
    elevation: float = param(0.0, "camera degrees towards superior", ge=-90, le=90)
    zoom: float = param(1.0, "zoom (1: the whole volume fits)", ge=0.1, le=20)
    pan: tuple[float, float] = param((0.0, 0.0), "view centre shift in fractions of the view height "
                                                 "(x right, y up)", ge=-10, le=10, split=("pan_x", "pan_y"))
    projection: str = param("perspective", "camera projection", choices=("perspective", "orthographic"))

    def basis(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(right, up, forward) unit vectors of the view in world space."""
        back = direction_from_angles(self.azimuth, self.elevation)
        forward = -back
        # Superior is "up" except when looking straight down/up the z axis.
        world_up = np.array([0.0, 0.0, 1.0])
        if abs(forward @ world_up) > 0.999:
            world_up = np.array([0.0, 1.0, 0.0]) * (1 if forward[2] < 0 else -1)
        right = np.cross(forward, world_up)
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        return right, up, forward

    def rays(self, extent_mm, width: int, height: int):
        """Per-frame ray parameters for the ray caster.

        Returns a dict of world-space vectors: eye (perspective origin),
        right/up/forward, the half sizes of the image plane at unit distance
        (perspective) or in mm (orthographic), and the view centre.
        """
        radius = 0.5 * float(np.linalg.norm(extent_mm))
        right, up, forward = self.basis()
        aspect = width / height
        half_h_view = radius / max(self.zoom, 1e-6)  # world half height at the centre
        centre = (right * self.pan[0] + up * self.pan[1]) * 2 * half_h_view
        if self.projection == "orthographic":
            eye = centre - forward * (radius * 4)
            half_h = half_h_view
        else:
            tan_half = math.tan(math.radians(FOV_Y_DEG) / 2)
            dist = half_h_view / tan_half
            eye = centre - forward * dist
            half_h = tan_half
        return {
            "eye": eye,
            "right": right,
            "up": up,
            "forward": forward,
            "half_w": half_h * aspect,
            "half_h": half_h,
            "orthographic": self.projection == "orthographic",
        }
