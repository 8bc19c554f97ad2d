"""The mode table (voxlight/modes.py) is the one place a mode is described:
the shaders compare SHADING_MODE only with its MODE_* constants, and its
unoccluded light is what shading.glsl's mode_light() gives with every term 1."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from voxlight.gpu.illumination.combine import BAKED_INTENSITIES
from voxlight.modes import MODE_NAMES, MODES, Mode, check_terms, shader_constants
from voxlight.request import Shading

ROOT = Path(__file__).resolve().parents[1]
SOURCES = [p for d in ("voxlight", "gpu", "service", "shaders") for p in (ROOT / d).rglob("*")
           if p.suffix in (".py", ".comp", ".glsl", ".js", ".html")]


def test_no_source_compares_against_a_bare_mode_number():
    bare = re.compile(r"SHADING_MODE\s*[=!<>]=?\s*\d|\bmode\s*[=!]=\s*\d")
    offenders = [f"{p.relative_to(ROOT)}:{i}" for p in SOURCES
                 for i, line in enumerate(p.read_text().splitlines(), 1) if bare.search(line)]
    assert not offenders, offenders


def test_the_viewer_and_the_api_list_the_table():
    page = (ROOT / "service" / "static" / "index.html").read_text()
    assert not any(f'value="{m}"' in page for m in MODE_NAMES), "the viewer gets its modes from GET /modes"
    assert shader_constants()["MODE_LAO_DIFFUSE"] == MODES["lao_diffuse"].number
    assert len(set(shader_constants().values())) == len(MODES)


def test_a_baked_mode_must_say_its_unoccluded_light():
    with pytest.raises(ValueError, match="unoccluded"):
        Mode("x", 9, frozenset({"lao"}), "x", "x", combined=True)
    with pytest.raises(ValueError, match="mode x: unknown terms"):  # checked against the registered terms
        check_terms(frozenset({"lao", "shadow", "scatter"}), [Mode("x", 9, frozenset({"gradient", "fog"}), "x", "x")])


def mode_light(renderer, mode: Mode, shading: Shading, terms) -> np.ndarray:
    """shading.glsl's mode_light(lao, shadow, scatter) for each row of `terms`."""
    prog = renderer.programs.compute("mode_probe.comp", {"SHADING_MODE": mode.number})
    for name in BAKED_INTENSITIES:
        if f"u_{name}" in prog:
            prog[f"u_{name}"].value = float(getattr(shading, name))
    ctx = renderer.ctx
    src = ctx.buffer(np.asarray([[*t, 0.0] for t in terms], np.float32).tobytes())
    dst = ctx.buffer(reserve=16 * len(terms))
    src.bind_to_storage_buffer(0)
    dst.bind_to_storage_buffer(1)
    prog.run(len(terms))
    ctx.finish()
    out = np.frombuffer(dst.read(), np.float32).reshape(-1, 4)[:, :3].copy()
    src.release()
    dst.release()
    return out


@pytest.mark.parametrize("name", [m.name for m in MODES.values() if m.unoccluded_light is not None])
def test_unoccluded_light_is_mode_light_of_unoccluded_terms(renderer, name):
    mode = MODES[name]
    shading = Shading(ambient=0.3, light_intensity=1.7, scattering=0.6, lao_gain=2.5)
    light = mode_light(renderer, mode, shading, [(1.0, 1.0, 1.0), (0.5, 0.25, 0.125)])
    assert light[0] == pytest.approx([mode.unoccluded_light(shading)] * 3, rel=1e-6)
    # and the light follows the terms the mode says it needs (the others are ignored)
    used = mode.illumination
    assert (light[1] != light[0]).any() == bool(used), (name, light)


def test_the_bake_keys_list_every_intensity_mode_light_reads():
    """A baked texture is keyed by BAKED_INTENSITIES: an intensity that mode_light() reads
    but the list misses would leave stale baked light when it changes."""
    src = (ROOT / "shaders" / "include" / "shading.glsl").read_text()
    body = src[src.index("vec3 mode_light(vec3 lao"):src.index("// mode_light() of the terms stored")]
    read = set(re.findall(r"\bu_(\w+)", body))
    assert read and read <= set(BAKED_INTENSITIES), read - set(BAKED_INTENSITIES)
    assert set(BAKED_INTENSITIES) <= set(Shading.__dataclass_fields__)


def test_set_uniform_skips_optimised_out_uniforms_and_refuses_unknown_ones(renderer):
    from voxlight.gpu.shaderlib import ShaderError, declared_uniforms, set_uniform

    prog = renderer.programs.compute("mode_probe.comp", {"SHADING_MODE": MODES["lao"].number})
    assert "u_scattering" not in prog and "u_scattering" in prog.extra["uniforms"]
    set_uniform(prog, "u_scattering", 1.0)  # declared, unused by `lao`: optimised away, skipped
    set_uniform(prog, "u_lao_gain", 2.0)
    assert prog["u_lao_gain"].value == 2.0
    with pytest.raises(ShaderError, match="u_lao_gian"):
        set_uniform(prog, "u_lao_gian", 2.0)  # a typo is a bug, not a skipped uniform
    assert declared_uniforms("uniform vec4 u_a[64], u_b; // uniform float u_c;\nlayout(r8) uniform image3D u_d;") \
        == {"u_a", "u_b", "u_d"}
