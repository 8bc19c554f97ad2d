"""bench/quality.py's grouping of the Slicer presets and its reading of issue 18's targets: no
rendering, the rule and the bookkeeping only."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import quality  # noqa: E402

from voxlight import phantoms  # noqa: E402
from voxlight.transfer import TransferFunction, preset  # noqa: E402


@pytest.fixture(scope="module")
def sphere():
    """A ball with a 3 mm partial-volume edge: 2000 HU over 3 mm, about 670 HU a mm."""
    return phantoms.sphere(radius_mm=20.0, field_mm=56.0)


def test_a_narrow_ramp_is_opaque_and_a_wide_one_soft(sphere):
    # CT-AAA rises to half its opacity over ~14 HU: 0.02 mm of this edge
    assert quality.ramp_width_mm(preset("CT-AAA"), sphere) < 0.1
    assert quality.preset_group("CT-AAA", sphere) == "opaque"
    assert quality.preset_group("CT-MIP", sphere) == "mip"  # by name, whatever its ramp


def test_the_ramp_is_measured_in_mm_of_the_data():
    # the same TF on a blurrier edge (12 mm instead of 3) takes 4x the mm to cross its ramp
    tf = TransferFunction([[-1000, 1, 1, 1, 0.0], [-200, 1, 1, 1, 0.0], [200, 1, 1, 1, 0.8], [3000, 1, 1, 1, 0.8]])
    sharp = phantoms.sphere(radius_mm=20.0, field_mm=56.0, edge_mm=3.0)
    blurred = phantoms.sphere(radius_mm=20.0, field_mm=56.0, edge_mm=12.0)
    w_sharp, w_blurred = quality.ramp_width_mm(tf, sharp), quality.ramp_width_mm(tf, blurred)
    assert w_blurred == pytest.approx(4 * w_sharp, rel=0.1)
    # 200 HU of a 2000 HU ramp over 12 mm: 1.2 mm, more than the 1 mm voxel: soft there
    assert w_blurred == pytest.approx(1.2, rel=0.1)


def test_a_step_is_opaque_and_an_invisible_tf_is_not(sphere):
    step = TransferFunction([[-1000, 1, 1, 1, 0.0], [99, 1, 1, 1, 0.0], [100, 1, 1, 1, 1.0], [3000, 1, 1, 1, 1.0]])
    assert quality.ramp_width_mm(step, sphere) == 0.0
    nothing = TransferFunction([[-1000, 1, 1, 1, 0.0], [3000, 1, 1, 1, 0.0]])
    assert quality.ramp_width_mm(nothing, sphere) == float("inf")


def test_every_slicer_preset_is_measured_or_said_why_not():
    from voxlight.transfer import preset_names

    class Vol:
        def __init__(self, modality):
            self.modality = modality

    measured = set(quality.presets_for(Vol("CT"))) | set(quality.presets_for(Vol("MR")))
    assert measured | set(quality.NOT_MEASURED) == set(preset_names())
    assert set(quality.MIP_PRESETS) <= measured


def _view(volume, preset_name, group, mode, flip, light="grazing"):
    return {"volume": volume, "preset": preset_name, "group": group, "mode": mode, "light": light, "flip": flip,
            "ssim": 0.99}


def test_targets_name_the_worst_view_and_the_refinement_that_does_not_fall():
    views = [_view("ct_head", "CT-Bone", "soft", "scattering", 0.03),
             _view("mr_head", "MR-Default", "soft", "scattering", 0.06),
             _view("ct_head", "CT-AAA", "opaque", "global", 0.04),
             _view("ct_abdomen", "CT-AAA", "opaque", "global", 0.09),
             _view("ct_abdomen", "CT-Bones", "opaque", "global", 0.50)]  # not a target view
    progression = [{"volume": "ct_head", "preset": "CT-AAA", "mode": "global", "converged_is_minimum": False,
                    "steps": [{"flip": 0.2}, {"flip": 0.1}, {"flip": 0.12}]}]
    got = {t["target"]: t for t in quality.targets({"views": views, "progression": progression})}
    soft = got["FLIP soft scattering (CT head, MR head)"]
    assert not soft["met"] and soft["value"] == 0.06 and soft["where"].startswith("mr_head MR-Default")
    assert got["FLIP opaque global (CT head, MR head)"]["met"]  # the abdomen is judged on its own
    assert got["FLIP CT abdomen CT-AAA global"]["met"]
    rise = got["FLIP falls by refinement step: ct_head CT-AAA global"]
    assert not rise["met"] and rise["value"] == pytest.approx(0.02)


def test_phantom_targets_read_the_figures_against_the_issues_limits():
    def surface(high_pass):
        return {"diffuse": {"high_pass": 0.8, "seed_difference": 0.5},
                **{m: {"high_pass": high_pass, "seed_difference": 0.5} for m in quality.ILLUMINATED}}

    phantoms_ = {name: surface(3.0 if name == "shell" else 1.0) for name in quality.artifacts.SURFACES}
    phantoms_["wall"] = {"global": {"lit_ratio": 0.9, "shadow_ratio": 0.6},
                         "scattering": {"lit_ratio": 0.5, "shadow_ratio": 0.1}}
    got = {t["target"]: t["met"] for t in quality.targets({"views": [], "phantoms": phantoms_})}
    assert got["sphere high-pass lao"] and not got["shell high-pass lao"]
    assert got["wall lit / diffuse global"] and not got["wall shadow / lit global"]
    assert not got["wall lit / diffuse scattering"] and got["wall shadow / lit scattering"]
