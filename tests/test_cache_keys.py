"""The typed cache keys (voxlight/cache_keys.py): one builder, one rounding rule,
shared by the illumination cache and the service's test double."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from voxlight.cache_keys import BakedKey, IlluminationConfig, plan_state
from voxlight.camera import Light
from voxlight.request import IlluminationParams
from voxlight.gpu.illumination.terms import LAOKey, ShadowKey  # (the terms register their key plans)
from voxlight.volume import Volume

VOL = Volume(np.zeros((20, 30, 40), np.int16), (0.5, 0.5, 1.25), "CT")
LIGHT = np.array([0.3, -0.5, 0.8])
CONFIG = IlluminationConfig(lod_budget_voxels=1 << 19)


def plan(needs=("lao", "shadow", "scatter"), light=LIGHT, **params):
    return plan_state("v", VOL, "tf", IlluminationParams(**params), light, frozenset(needs), CONFIG)


def test_keys_are_frozen_and_round_every_float_alike():
    k = LAOKey("v", "tf", 32, 4.0000000001, False, 0.0, "boundary", 0.0, 0.5, 0.5)
    assert k == LAOKey("v", "tf", 32, 4.0, False, 0.0, "boundary", 0.0, 0.5, 0.5) and k.radius_mm == 4.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        k.radius_mm = 5.0
    s = ShadowKey("v", "tf", (8, 8, 8), "sweep", 10.0, (0.123456789, 0.5, 0.6), 0.5)
    assert s.light == (0.1235, 0.5, 0.6), "the light direction is rounded to 1e-4"
    assert BakedKey("v", (k,), 3, "lao", (0.1 + 0.2, 1.0)).intensities == (0.3, 1.0)


def test_a_part_is_keyed_by_what_it_depends_on_only():
    a = plan()
    assert a.parts == (a.layout, a.lao, a.shadow, a.scatter) and a.scatter.shadow == a.shadow
    assert plan(scatter_directions=4).lao == a.lao, "LAO does not depend on scattering parameters"
    assert plan(scatter_directions=4).scatter != a.scatter
    assert plan(light=LIGHT + 1e-7).shadow == a.shadow, "a returning light is a hit"
    moved = plan(light=np.array([0.3, -0.4, 0.8]))
    assert moved.shadow != a.shadow and moved.lao == a.lao, "a light change keeps LAO"
    assert plan(emission_strength=3.0).lao == a.lao, "the strength matters only with emission"
    assert plan(emission=True, emission_strength=3.0).lao != plan(emission=True).lao
    assert plan(needs=("lao",)).shadow is None and plan(needs=("shadow",)).layout is None


def test_geometry_defaults_follow_the_volume():
    a = plan()
    assert a.radius_mm == 8 * 0.5 and a.step_mm == 0.5 and a.offset_mm == 0.5
    assert a.lao.radius_mm == 4.0 and a.shadow.dims == (40, 30, 20), "the volume's own grid by default"
    assert plan(shadow_size=64).shadow.dims == (51, 38, 64), "64 along the longest axis (z: 25 mm)"
    capped = plan_state("v", VOL, "tf", IlluminationParams(), LIGHT, frozenset({"shadow"}),
                        dataclasses.replace(CONFIG, shadow_max_cells=3000))
    assert np.prod(capped.shadow.dims) <= 3000 and capped.shadow.dims[0] > capped.shadow.dims[2], "in proportion"
    assert plan(shadow_size=64).shadow.method == "sweep"
    with pytest.raises(ValueError, match="needs"):
        plan(needs=("fog",))


def test_the_fake_renderer_keys_its_states_like_the_cache():
    from fake_renderer import FakeRenderer
    from voxlight.request import RenderRequest
    from voxlight.transfer import preset

    fake = FakeRenderer()
    fake.add_volume("v", VOL)
    tf = preset("CT-Bone")
    base = dict(tf=tf, width=16, height=16, light=Light(30, 20))
    fake.render("v", RenderRequest(mode="lao", **base))
    fake.render("v", RenderRequest(mode="lao_diffuse", **base, illumination=IlluminationParams(scatter_directions=3)))
    assert fake.cache == {"hits": 1, "misses": 1, "evictions": 0}, "lao and lao_diffuse share the LAO state"
    (key, parts), = fake._states
    assert key == "v" and isinstance(parts[1], LAOKey)
