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
from dataclasses import dataclass, field

import numpy as np

from .param import param

FOV_Y_DEG = 30.0
FITS = ("visible", "volume")
FRAME_MARGIN = 1.06  # fit "visible": the outline fits with 6 % to spare
# The front ends' default view (the viewer, HTTP, the CLI and its --server client all take it from
# the fields' `front`): the head from the front-left above, lit from the patient's left above, the
# view that shows the illumination best.  The model's own default stays the anterior view and the
# light 30/30, which the numerical tests' oracles (rays along y) are written for.
DEFAULT_VIEW = {"azimuth": 30.0, "elevation": 10.0}
DEFAULT_LIGHT = {"light_azimuth": 75.0, "light_elevation": 35.0}


def direction_from_angles(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the volume centre towards the camera or the light."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])


@dataclass(frozen=True)
class Camera:
    azimuth: float = param(0.0, "camera degrees about the superior axis; 0 = anterior view", ge=-1e6, le=1e6,
                           front=DEFAULT_VIEW["azimuth"])
    elevation: float = param(0.0, "camera degrees towards superior", ge=-90, le=90, front=DEFAULT_VIEW["elevation"])
    zoom: float = param(1.0, "zoom (1: what `fit` names fits with a small margin)", ge=0.1, le=20)
    pan: tuple[float, float] = param((0.0, 0.0), "view centre shift in fractions of the view height "
                                                 "(x right, y up)", ge=-10, le=10, split=("pan_x", "pan_y"))
    projection: str = param("perspective", "camera projection", choices=("perspective", "orthographic"))
    fit: str = param("visible", "what zoom 1 frames: the anatomy the transfer function shows (its main "
                                "connected parts, so a CT table beside the head does not count) or the "
                                "whole volume box", choices=FITS)
    """"volume" is the framing before (views that must match another renderer's)."""

    def __post_init__(self) -> None:
        if self.fit not in FITS:
            raise ValueError(f"unknown fit {self.fit!r}; expected one of {', '.join(FITS)}")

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

    def rays(self, extent_mm, width: int, height: int, framing: "Framing | None" = None):
        """Per-frame ray parameters for the ray caster.

        fit "volume" (or no `framing`): the view is centred on the volume box and zoom 1 fits
        the sphere around it.  fit "visible": centred on `framing`, a cylinder about the
        superior axis around what the transfer function shows, and zoom 1 brings the camera
        just close enough that the cylinder fits the view with FRAME_MARGIN to spare (a
        cylinder, not the anatomy's outline of this view, so that turning the azimuth does
        not change the scale).  Returns a dict of world-space vectors: eye (perspective
        origin), right/up/forward, the half sizes of the image plane at unit distance
        (perspective) or in mm (orthographic).
        """
        right, up, forward = self.basis()
        aspect = width / height
        tan_half = math.tan(math.radians(FOV_Y_DEG) / 2)
        perspective = self.projection != "orthographic"
        if self.fit == "visible" and framing is not None:
            centre0 = np.asarray(framing.centre, np.float64)
            pts = framing.outline() - centre0
            u, r, f = np.abs(pts @ up), np.abs(pts @ right), pts @ forward
            if perspective:  # eye at distance d: a point fits if |u| <= tan (d + f), |r| <= aspect tan (d + f)
                d = float(np.max(np.maximum(u / tan_half, r / (aspect * tan_half)) - f)) * FRAME_MARGIN
                half_h_fit = d * tan_half
            else:
                half_h_fit = float(np.max(np.maximum(u, r / aspect))) * FRAME_MARGIN
            radius = half_h_fit  # (the orthographic eye distance below)
        else:
            centre0 = np.zeros(3)
            radius = 0.5 * float(np.linalg.norm(extent_mm))
            half_h_fit = radius
        half_h_view = half_h_fit / max(self.zoom, 1e-6)  # world half height at the centre
        centre = centre0 + (right * self.pan[0] + up * self.pan[1]) * 2 * half_h_view
        if not perspective:
            eye = centre - forward * (max(radius, 0.5 * float(np.linalg.norm(extent_mm))) * 4)
            half_h = half_h_view
        else:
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
            "orthographic": not perspective,
        }


@dataclass(frozen=True)
class Light:
    """The directional light, by the angles of the direction towards it (the camera's angles).
    Its unit vector `direction` is worked out here, once per request: the ray caster's uniform,
    the illumination's keys and its passes all read it, and a request rebuilt with `replace()`
    (a shading, a probe view) carries the same Light."""

    azimuth: float = param(30.0, "direction towards the light: degrees about the superior axis "
                                 "(0: from the anterior)", ge=-1e6, le=1e6, front=DEFAULT_LIGHT["light_azimuth"],
                           name="light_azimuth")
    elevation: float = param(30.0, "direction towards the light: degrees towards superior", ge=-90, le=90,
                             front=DEFAULT_LIGHT["light_elevation"], name="light_elevation")
    direction: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    """Unit vector from the volume centre towards the light (normalised: the trigonometry leaves
    it an ulp off unit, and the illumination's keys are made from the normalised one)."""

    def __post_init__(self) -> None:
        v = direction_from_angles(self.azimuth, self.elevation)
        object.__setattr__(self, "direction", tuple(float(c) for c in v / np.linalg.norm(v)))


@dataclass(frozen=True)
class Framing:
    """What fit "visible" frames: a cylinder about the patient's superior (z) axis, world mm
    (the volume box centred at the origin)."""

    centre: tuple[float, float, float]
    radius: float  # in the x-y plane
    half_height: float  # along z

    def outline(self, n: int = 24) -> np.ndarray:
        """(2n, 3) points on the rims of its two end discs."""
        a = np.arange(n) * (2 * math.pi / n)
        ring = np.stack([np.cos(a), np.sin(a), np.zeros(n)], axis=1) * self.radius
        c = np.asarray(self.centre, np.float64)
        return np.concatenate([c + ring + [0, 0, -self.half_height], c + ring + [0, 0, self.half_height]])
