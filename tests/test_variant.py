"""A program's variant (its #defines) is worked out by one function, gpu/variant.py variant(),
for the ray caster and the bakes alike."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

from voxlight.gpu.variant import variant
from voxlight.modes import MODES
from voxlight.request import RenderRequest
from voxlight.transfer import preset

ROOT = Path(__file__).resolve().parents[1]


class _State:
    def __init__(self, **defines):
        self._defines = defines

    def defines(self):
        return dict(self._defines)


def test_the_mode_the_terms_and_the_baked_light_make_the_variant():
    lao = _State(HAS_LAO=1)
    assert variant("lao", lao) == {"SHADING_MODE": MODES["lao"].number, "HAS_LAO": 1}
    assert variant("emission") == {"SHADING_MODE": MODES["emission"].number}
    shadow = _State(HAS_SHADOW=1)
    assert variant("global", shadow, exact_shadows=True)["SHADOW_EXACT"] == 1
    assert "SHADOW_EXACT" not in variant("lao", lao, exact_shadows=True), "only a state with a shadow"
    prelit = (object(), 1.0)
    assert variant("lao", lao, prelit=prelit, combined=True)["PRELIT"] == 1
    assert "HAS_COMBINED" not in variant("lao", lao, prelit=prelit, combined=True), "the pre-lit volume wins"
    assert variant("lao", lao, combined=True)["HAS_COMBINED"] == 1


def test_the_frame_adds_the_ray_casters_defines():
    thick = SimpleNamespace(spacing=(0.5, 0.5, 2.0))
    request = RenderRequest(tf=preset("CT-Bone"), mode="diffuse", skip_empty=True, jitter=False, slice_filter="bspline")
    d = variant("diffuse", None, request, vgpu=thick, preintegrate=False)
    assert d == {"SHADING_MODE": MODES["diffuse"].number, "COMPOSITE": 0, "SKIP_EMPTY": 1, "PREINTEGRATE": 0,
                 "JITTER": 0, "SLICE_FILTER": 2, "SLICE_AXES": 4}
    assert variant("diffuse", None, request, vgpu=thick, composite="mip")["COMPOSITE"] == 1
    assert variant("mip", None, RenderRequest(tf=preset("CT-Bone"), mode="mip"), vgpu=thick)["COMPOSITE"] == 1, "the mode's own composite"


def test_no_other_gpu_module_writes_a_shading_mode_or_a_terms_define():
    offenders = []
    for path in (ROOT / "gpu").rglob("*.py"):
        if path.name == "variant.py":
            continue
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if re.search(r'["\'](SHADING_MODE|PRELIT|HAS_COMBINED|SHADOW_EXACT|COMPOSITE)["\']\s*:|'
                         r'\[["\'](SHADING_MODE|PRELIT|HAS_COMBINED|SHADOW_EXACT)["\']\]\s*=', line):
                offenders.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not offenders, offenders
