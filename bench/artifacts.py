"""Artifact measures on analytic phantoms (voxlight.phantoms), where the right picture is known.

- grain and rings: on the lit face of a smooth opaque sphere every illumination term is a
  smooth function of the surface normal, so the *high-pass energy* of the picture there
  (mean |luminance - Gaussian blur of sigma 3 px|, grey levels 0..255) is an artifact: rings
  where the surface runs tangent to a grid plane, grain from where a jittered sample lands.
  `diffuse` (no cached light) gives the floor.  The *seed-to-seed difference* (mean
  |luminance of two converged frames that differ only in the jitter seed|) is the noise left
  in what the product calls converged.
- self-shadowing: a flat opaque wall lit from the front (`wall_figures`): the lit part's
  luminance against `diffuse`'s (a surface must not shadow itself) and the occluder's cast
  shadow against the lit wall.

The surfaces measured (`SURFACES`): the sphere at 1 mm voxels and at 1 x 1 x 2 mm (a thick-slice
CT's grid, where the rings of a grid plane are further apart) and the thin shell; each mode at
the service's exposure (the renderer matches global's and scattering's to diffuse's), and
`clipped` says what share of the face clips at 255 (where a picture cannot show its grain).
bench/quality.py runs the same figures (`phantom_figures`) beside its reference comparisons and
judges them against the issue's targets (`TARGETS`).

    .venv/bin/python bench/artifacts.py [--size 384] [--modes ...] [--preset CT-AAA] [--only sphere|wall]

Prints JSON (the figures per mode) and writes nothing else.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import emit, machine  # noqa: E402

from voxlight import phantoms  # noqa: E402
from voxlight.phantoms import high_pass, lit_face, luminance  # noqa: E402
from voxlight.modes import MODES as MODE_TABLE  # noqa: E402
from voxlight.request import RenderRequest  # noqa: E402

ILLUMINATED = tuple(m.name for m in MODE_TABLE.values() if m.illumination and m.name not in ("emission",))
SPHERE_LIGHT = (30.0, 30.0)  # light azimuth / elevation of the sphere's views
WALL_LIGHT = (0.0, 45.0)  # head-on from above at 45 degrees


def request(volume, mode: str, size: int, preset: str = "CT-AAA", light=SPHERE_LIGHT, seed: int = 1,
            **params) -> RenderRequest:
    """The service's request for a phantom view with its defaults (camera from the front)."""
    from voxlight.service.schemas import RenderParams, to_request

    query = dict(mode=mode, preset=preset, width=size, height=size, azimuth=0.0, elevation=0.0,
                 light_azimuth=light[0], light_elevation=light[1], background="#00000000", fit="volume",
                 seed=seed)
    query.update(params)
    return to_request(RenderParams(**query), volume, max_image_size=4096)


def converged(renderer, key: str, req: RenderRequest) -> np.ndarray:
    return renderer.render(key, dataclasses.replace(req, converge=True)).rgba


# The smooth opaque surfaces: convex, so on their lit face every illumination term is smooth.
SURFACES = {
    "sphere": lambda: phantoms.sphere(),
    "sphere_1x1x2": lambda: phantoms.sphere(spacing=(1.0, 1.0, 2.0)),
    "shell": lambda: phantoms.shell(),
}


def surface_figures(renderer, modes, size: int, preset: str, volume=None, name: str = "sphere",
                    exposure: dict[str, float] | None = None) -> dict:
    """{mode: {high_pass, ring_ratio, seed_difference, mean, clipped, exposure}} on a smooth
    surface's lit face (grey levels; ring_ratio: high_pass over diffuse's, the floor of a picture
    without cached light; clipped: the share of the face with a channel at 255), at the
    service's exposure unless `exposure` names the mode's."""
    volume = volume if volume is not None else phantoms.sphere()
    renderer.add_volume(name, volume)
    base = converged(renderer, name, request(volume, "diffuse", size, preset))
    mask = lit_face(base)
    out = {"lit_pixels": int(mask.sum())}
    for mode in ["diffuse"] + [m for m in modes if m != "diffuse"]:
        exp = (exposure or {}).get(mode, 1.0)
        a = base if mode == "diffuse" else converged(renderer, name, request(volume, mode, size, preset, seed=1,
                                                                              exposure=exp))
        b = converged(renderer, name, request(volume, mode, size, preset, seed=2, exposure=exp))
        la, lb = luminance(a), luminance(b)
        energy = float(high_pass(la)[mask].mean())
        out[mode] = {"high_pass": energy, "ring_ratio": energy / max(out["diffuse"]["high_pass"], 1e-9)
                     if mode != "diffuse" else 1.0,
                     "seed_difference": float(np.abs(la - lb)[mask].mean()), "mean": float(la[mask].mean()),
                     "clipped": float((np.asarray(a)[..., :3].max(axis=2) >= 255)[mask].mean()),
                     "exposure": exp}
    renderer.remove_volume(name)
    return out


sphere_figures = surface_figures  # the sphere is the default surface


WALL_VIEW = dict(projection="orthographic", zoom=2.0)  # from the front, the wall filling the frame
LIT_BOX_MM = ((25.0, 55.0), (-30.0, 30.0))  # (x, z) ranges of lit wall, each side of the occluder
SHADOW_BOX_MM = ((-8.0, 8.0), (-44.0, -16.0))  # inside the occluder's cast shadow (WALL_LIGHT)


def wall_regions(volume, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(lit, shadow) pixel masks of the wall's face seen from the front (WALL_VIEW), from the
    geometry: phantoms.OCCLUDER_* and WALL_LIGHT put the cast shadow 12..48 mm below the centre."""
    from voxlight.camera import Camera

    rays = Camera(azimuth=0.0, elevation=0.0, fit="volume", **WALL_VIEW).rays(volume.extent_mm, size, size)
    col = (np.arange(size) + 0.5) / size * 2.0 - 1.0
    x_mm = col * rays["half_w"]  # camera right = the patient's left (+x), up = superior (+z)
    z_mm = -col * rays["half_h"]  # image row 0 is the top
    X, Z = np.meshgrid(x_mm, z_mm)

    def box(bx, bz):
        return (X >= bx[0]) & (X <= bx[1]) & (Z >= bz[0]) & (Z <= bz[1])

    (lx, lz), (sx, sz) = LIT_BOX_MM, SHADOW_BOX_MM
    lit = box(lx, lz) | box((-lx[1], -lx[0]), lz)
    return lit, box(sx, sz)


def wall_figures(renderer, modes, size: int, preset: str) -> dict:
    """{mode: {lit_ratio, shadow_ratio, lit_std}}: the lit wall's luminance over diffuse's, the
    shadow's over the lit wall's (same mode), the lit wall's noise (std, grey levels)."""
    volume = phantoms.wall()
    renderer.add_volume("wall", volume)
    lit, shadow = wall_regions(volume, size)

    def render(mode):
        return luminance(converged(renderer, "wall", request(volume, mode, size, preset, light=WALL_LIGHT,
                                                             **WALL_VIEW)))

    lum_d = render("diffuse")
    out = {}
    for mode in modes:
        lum = lum_d if mode == "diffuse" else render(mode)
        lit_mean = float(lum[lit].mean())
        out[mode] = {"lit_ratio": lit_mean / float(lum_d[lit].mean()),
                     "shadow_ratio": float(lum[shadow].mean()) / max(lit_mean, 1e-9),
                     "lit_std": float(lum[lit].std())}
    renderer.remove_volume("wall")
    return out


# The targets on the phantoms (every illuminated mode, converged).
TARGETS = {"high_pass": 2.5, "seed_difference": 2.5,  # grey levels on a smooth surface's lit face, at most
           "wall_lit_ratio": 0.6,  # the lit wall against diffuse's, at least (global)
           "wall_shadow_ratio": 0.5}  # the occluder's shadow against the lit wall, at most (global)
SHADOW_MODES = ("global", "scattering")  # the modes that cast the occluder's shadow


def phantom_figures(renderer, modes, size: int, preset: str = "CT-AAA", surfaces=tuple(SURFACES)) -> dict:
    """Every surface's figures and the wall's, each with what meets `TARGETS` ("met": mode -> bool)."""
    modes = ["diffuse"] + [m for m in modes if m != "diffuse"]
    out = {}
    for name in surfaces:
        fig = surface_figures(renderer, modes, size, preset, SURFACES[name](), name)
        fig["met"] = {m: fig[m]["high_pass"] <= TARGETS["high_pass"]
                      and fig[m]["seed_difference"] <= TARGETS["seed_difference"] for m in modes if m != "diffuse"}
        out[name] = fig
    wall = wall_figures(renderer, modes, size, preset)
    wall["met"] = {m: wall[m]["lit_ratio"] >= TARGETS["wall_lit_ratio"]
                   and wall[m]["shadow_ratio"] <= TARGETS["wall_shadow_ratio"] for m in modes if m in SHADOW_MODES}
    out["wall"] = wall
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--preset", default="CT-AAA")
    ap.add_argument("--modes", nargs="*", default=list(ILLUMINATED))
    ap.add_argument("--only", choices=(*SURFACES, "wall"), default=None)
    args = ap.parse_args(argv)
    from voxlight.gpu.renderer import Renderer

    renderer = Renderer(memory_budget_bytes=4 << 30)
    out = {"machine": machine(), "size": args.size, "preset": args.preset}
    modes = ["diffuse"] + [m for m in args.modes if m != "diffuse"]
    for name in SURFACES:
        if args.only in (None, name):
            out[name] = surface_figures(renderer, modes, args.size, args.preset, SURFACES[name](), name)
    if args.only in (None, "wall"):
        out["wall"] = wall_figures(renderer, modes, args.size, args.preset)
    renderer.close()
    emit(out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
