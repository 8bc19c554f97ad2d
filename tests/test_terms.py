"""An illumination term is one class (gpu/illumination/terms.py) keyed by its plan in
voxlight/cache_keys.py (PART_PLANS): the mode table, the bakes' intensities and the LAO gain
follow the registered terms, each term reads through its own lookup in illumination.glsl, and a
converged term's textures can be read out and installed back by name."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from voxlight.cache_keys import PART_PLANS
from voxlight.gpu.illumination.cache import IlluminationCache
from voxlight.gpu.illumination.combine import BAKED_INTENSITIES
from voxlight.gpu.illumination.passes import read_field
from voxlight.gpu.illumination.terms import PARTS, TERMS
from voxlight.gpu.renderer import gain_probes
from voxlight.gpu.volume_gpu import VolumeGPU
from voxlight.modes import MODES, TERMS as MODE_TERMS, Mode
from voxlight.request import IlluminationParams, Shading
from voxlight.transfer import preset
from voxlight.volume import Volume

ROOT = Path(__file__).resolve().parents[1]


def test_every_planned_part_has_its_class_and_every_term_its_lookup():
    assert set(PARTS) == set(PART_PLANS)
    assert set(MODE_TERMS) == {"gradient"} | {t.name for t in TERMS}
    src = (ROOT / "shaders" / "include" / "illumination.glsl").read_text()
    for term in TERMS:
        assert PART_PLANS[term.name].term
        # the lookup is defined inside a block compiled under the term's define
        block = re.search(rf"#(?:el)?if[^\n]*\b{term.define}\b(?:(?!#endif).)*?\b\w+\s+{term.lookup}\(vec3 p_tex\)",
                          src, re.S)
        assert block, f"{term.name}: no {term.lookup}(vec3 p_tex) under {term.define} in illumination.glsl"
    assert BAKED_INTENSITIES == ("ambient", "light_intensity", *(i for t in TERMS for i in t.intensities))
    assert set(BAKED_INTENSITIES) <= set(Shading.__dataclass_fields__)


def test_a_mode_is_matched_on_its_own_probes_unless_it_names_one(monkeypatch):
    """A new LAO mode gets its own LAO gain, not lao_diffuse's; scattering says it takes
    lao_diffuse's; a mode that also needs another term must say which probe it takes."""
    assert gain_probes("lao") == ("lao", "lao_diffuse")
    assert MODES["scattering"].gain_probe == "lao_diffuse"
    soft = Mode("lao_soft", 90, frozenset({"gradient", "lao"}), "x", "x")
    monkeypatch.setitem(MODES, soft.name, soft)
    assert gain_probes("lao") == ("lao", "lao_diffuse", "lao_soft")
    mixed = Mode("lao_shadow", 91, frozenset({"lao", "shadow"}), "x", "x")
    monkeypatch.setitem(MODES, mixed.name, mixed)
    with pytest.raises(ValueError, match="gain_probe"):
        gain_probes("lao")
    monkeypatch.setitem(MODES, mixed.name, dataclasses.replace(mixed, gain_probe="lao_diffuse"))
    assert gain_probes("lao") == ("lao", "lao_diffuse", "lao_soft")


def test_a_converged_terms_textures_installed_in_a_fresh_state_give_the_same_light(renderer):
    """What persistence needs: a term's textures by name, and a term marked converged once they are
    written."""
    n = 24
    z, y, x = np.mgrid[:n, :n, :n]
    data = np.where((x - 12) ** 2 + (y - 11) ** 2 + (z - 13) ** 2 < 49, 400, -1000).astype(np.int16)
    vg = VolumeGPU(renderer.ctx, Volume(data, (1.0, 1.0, 1.0), "CT"), block=8)
    params = IlluminationParams(lao_directions=4, lao_radius_mm=4.0, scatter_directions=2, shadow_size=16)
    light, tf, needs = np.array([0.0, 0.6, 0.8]), preset("CT-Bone"), frozenset({"lao", "shadow", "scatter"})
    first = IlluminationCache(renderer.ctx, renderer.programs, 1 << 28, lao_directions_per_step=4)
    second = IlluminationCache(renderer.ctx, renderer.programs, 1 << 28, lao_directions_per_step=4)
    try:
        done = first.state(vg, tf, params, light, needs)
        done.converge()
        fresh = second.state(vg, tf, params, light, needs)
        assert [t.name for t in fresh.terms()] == ["shadow", "scatter", "lao"]
        assert all(t.fresh for t in fresh.terms()) and not fresh.converged
        for term in fresh.terms():
            for name, tex in term.textures().items():
                tex.write(done.term(term.name).textures()[name].read())
            term.mark_converged()
        assert fresh.converged and fresh.refinement == done.refinement
        for term in done.terms():
            for name, tex in term.textures().items():
                assert np.array_equal(read_field(fresh.term(term.name).textures()[name]), read_field(tex)), name
    finally:
        first.clear()
        second.clear()
        vg.release()
