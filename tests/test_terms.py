"""An illumination term is one class (gpu/illumination/terms.py) that declares its key and
registers its plan in voxlight/cache_keys.py (PART_PLANS) when it is defined: the mode table, the
bakes' intensities and the LAO gain follow the registered terms, each term reads through its own
lookup in shaders/include/terms/<name>.glsl (which illumination.glsl includes without a line for
it), and a converged term's textures can be read out and installed back by name."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import pytest

from voxlight import cache_keys
from voxlight.cache_keys import PART_PLANS, IlluminationConfig, plan_state
from voxlight.gpu.illumination import terms as term_classes
from voxlight.gpu.illumination.cache import IlluminationCache
from voxlight.gpu.illumination.combine import BAKED_INTENSITIES
from voxlight.gpu.illumination.passes import read_field
from voxlight.gpu.illumination.terms import LAO, PARTS, TERMS, LAOKey
from voxlight.gpu.renderer import gain_probes
from voxlight.gpu.shaderlib import preprocess
from voxlight.gpu.volume_gpu import VolumeGPU
from voxlight.modes import MODES, Mode, check_terms
from voxlight.request import IlluminationParams, Shading
from voxlight.transfer import preset
from voxlight.volume import Volume

ROOT = Path(__file__).resolve().parents[1]


def test_every_planned_part_has_its_class_and_every_term_its_lookup():
    assert list(PARTS) == list(PART_PLANS) and {"layout", "lao", "shadow", "scatter"} <= set(PARTS)
    order = [t.name for t in TERMS]
    assert all(order.index(u) < order.index(t.name) for t in TERMS for u in t.uses if u in order), \
        "a term is refined after the terms it reads"
    assert [t.fills_budget for t in TERMS] == sorted(t.fills_budget for t in TERMS), "LAO fills the budget last"
    check_terms(frozenset(t.name for t in TERMS))  # every mode's terms are registered
    for term in TERMS:
        assert PART_PLANS[term.name].term and PART_PLANS[term.name].uses == term.uses
        # the lookup is defined in the term's own include, inside a block compiled under its define
        src = (ROOT / "shaders" / "include" / "terms" / f"{term.name}.glsl").read_text()
        block = re.search(rf"#(?:el)?if[^\n]*\b{term.define}\b(?:(?!#endif).)*?\b\w+\s+{term.lookup}\(vec3 p_tex\)",
                          src, re.S)
        assert block, f"{term.name}: no {term.lookup}(vec3 p_tex) under {term.define} in terms/{term.name}.glsl"
    assert BAKED_INTENSITIES == ("ambient", "light_intensity", *dict.fromkeys(i for t in TERMS for i in t.intensities))
    assert set(BAKED_INTENSITIES) <= set(Shading.__dataclass_fields__)


def test_a_term_class_alone_keys_its_state_and_its_lookup_file_alone_is_compiled(monkeypatch, tmp_path):
    """A new term is its class and its include: defining the class registers its key plan (the
    core plans it, after the parts it uses), and a file in shaders/include/terms/ is pasted into
    every program that includes illumination.glsl."""
    monkeypatch.setattr(cache_keys, "PART_PLANS", dict(PART_PLANS))
    monkeypatch.setattr(term_classes, "PARTS", dict(PARTS))

    @dataclasses.dataclass(frozen=True)
    class ProbeKey(LAOKey):  # a key class of its own: it never equals the LAO's
        pass

    class WideLAO(LAO):
        name = "lao_probe"
        define = "HAS_LAO_PROBE"
        lookup = "probe_at"

        @staticmethod
        def plan_key(v, keys):
            return ProbeKey(**vars(LAO.plan_key(v, keys)))

    assert cache_keys.PART_PLANS["lao_probe"].uses == ("layout",) and term_classes.PARTS["lao_probe"] is WideLAO
    vol = Volume(np.zeros((8, 8, 8), np.int16), (1.0, 1.0, 1.0), "CT")
    plan = plan_state("v", vol, "tf", IlluminationParams(), (0.0, 0.0, 1.0), frozenset({"lao_probe"}),
                      IlluminationConfig())
    assert list(plan.keys) == ["layout", "lao_probe"] and type(plan.lao_probe) is ProbeKey
    with pytest.raises(ValueError, match="registered twice"):
        type("Again", (LAO,), {"name": "lao_probe"})
    with pytest.raises(ValueError, match="registered after it"):
        type("Early", (LAO,), {"name": "early", "uses": ("later",)})

    shaders = tmp_path / "shaders"
    (shaders / "include").mkdir(parents=True)
    for src in (ROOT / "shaders" / "include").rglob("*.glsl"):
        (shaders / src.relative_to(ROOT / "shaders")).parent.mkdir(parents=True, exist_ok=True)
        (shaders / src.relative_to(ROOT / "shaders")).write_text(src.read_text())
    (shaders / "probe.comp").write_text('#include "illumination.glsl"\nvoid main() {}\n')
    (shaders / "include" / "terms" / "lao_probe.glsl").write_text(
        "#ifdef HAS_LAO_PROBE\nfloat probe_at(vec3 p_tex) { return 1.0; }\n#endif\n")
    monkeypatch.setattr("voxlight.gpu.shaderlib.shader_dir", lambda: shaders)
    source, files = preprocess("probe.comp", {"HAS_LAO_PROBE": 1})
    assert "include/terms/lao_probe.glsl" in files and "float probe_at(vec3 p_tex)" in source
    assert source.index("float shadow_at(vec3 p_tex) {") < source.index("float scatter_at(vec3 p_tex) {"), \
        "a term's file includes what it reads"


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
