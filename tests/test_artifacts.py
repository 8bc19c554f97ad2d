"""The illumination on opaque surfaces (issue 18), on analytic phantoms whose right picture is
known (voxlight.phantoms): on a smooth sphere's lit face every illumination term is smooth, so
its high-pass energy is grain or rings; a flat wall lit from the front does not shadow itself,
and an occluder's shadow on it is dark.  One jittered pass each (averaged_frames=1), so what is
measured is the light, not the averaging of passes.  Figures before the fix (anti-aliased
classification and surface offset off) in the comments."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import artifacts  # noqa: E402

from voxlight import phantoms  # noqa: E402
from voxlight.phantoms import high_pass, lit_face, luminance  # noqa: E402

SIZE = 128


@pytest.fixture(scope="module")
def single_pass(renderer):
    """A renderer on the suite's context whose converged frame is one pass."""
    from voxlight.gpu.renderer import Renderer

    r = Renderer(ctx=renderer.ctx, memory_budget_bytes=1 << 30, averaged_frames=1)
    yield r
    r.close()


@pytest.fixture(scope="module")
def sphere(single_pass):
    vol = phantoms.sphere(radius_mm=30.0, field_mm=80.0)
    single_pass.add_volume("sphere", vol)
    yield vol
    single_pass.remove_volume("sphere")


def sphere_frame(renderer, vol, mode, seed=1, **params):
    req = artifacts.request(vol, mode, SIZE, "CT-AAA", seed=seed, zoom=1.8, **params)
    return renderer.render("sphere", dataclasses.replace(req, converge=True)).rgba


# exposure 0.45: global and scattering light a lit face with more than 1 (the TF's colour
# saturates), which would hide the grain
@pytest.mark.parametrize("mode, exposure, limit", [("lao_diffuse", 1.0, 3.5), ("global", 0.45, 1.5),
                                                   ("scattering", 0.45, 1.5), ("lao", 1.0, 2.0)])
def test_no_rings_or_grain_on_a_smooth_opaque_sphere(single_pass, sphere, mode, exposure, limit):
    mask = lit_face(sphere_frame(single_pass, sphere, "diffuse"))
    assert mask.sum() > 1500
    image = sphere_frame(single_pass, sphere, mode, exposure=exposure)
    energy = float(high_pass(luminance(image))[mask].mean())
    other = sphere_frame(single_pass, sphere, mode, seed=7, exposure=exposure)
    seed_difference = float(np.abs(luminance(image) - luminance(other))[mask].mean())
    # before: high-pass lao_diffuse 6.6, global 4.1, scattering 2.7, lao 4.1 (seed-to-seed 7.4 / 3.0 /
    # 2.1 / 4.6); after: 2.1, 0.6, 0.6, 0.9 (1.5 / 0.6 / 0.5 / 0.9)
    assert energy < limit, (mode, energy)
    assert seed_difference < limit, (mode, seed_difference)


def test_a_lit_wall_does_not_shadow_itself_and_the_occluder_shadows_it(single_pass):
    figures = artifacts.wall_figures(single_pass, ["global", "scattering"], SIZE, "CT-AAA")
    # before: global lit 0.41 of diffuse, shadow 0.29 of the lit wall; scattering 0.30 / 0.23
    for mode in ("global", "scattering"):
        assert figures[mode]["lit_ratio"] >= 0.6, figures
        assert figures[mode]["shadow_ratio"] <= 0.5, figures
        assert figures[mode]["lit_std"] < 8.0, figures


@pytest.mark.parametrize("mode", ["global", "scattering"])
def test_global_and_scattering_are_no_brighter_than_diffuse(single_pass, sphere, mode):
    """Lit without diffuse's cosine, an opaque surface in global and scattering got the TF's full
    colour and more (CT-AAA's bone turned white); their exposure is matched to diffuse's
    (Renderer._matched_exposure, seen from the light's side; this view is from the front).
    Before: global 1.61x diffuse's mean luminance, scattering 1.38x; now about 1.06x."""
    def mean(m):
        rgba = sphere_frame(single_pass, sphere, m)
        return float(luminance(rgba)[rgba[..., 3] > 128].mean())

    assert mean(mode) <= 1.10 * mean("diffuse")
