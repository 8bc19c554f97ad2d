"""Gradient opacity (3D Slicer's second transfer function, issue 23 item 7): the model, the ray
caster against the numpy reference, the illumination passes' classification and the HTTP checks."""

from __future__ import annotations

import numpy as np
import pytest

from voxlight.transfer import TransferFunction, TransferFunctionError

FLAT_TF = [[-1000, 1, 1, 1, 0], [0, 1, 0.9, 0.8, 0.0], [200, 1, 0.9, 0.8, 0.1], [1000, 1, 0.9, 0.8, 0.1]]
EDGES_ONLY = [[0, 0], [20, 0], [100, 1]]  # HU/mm: flat matter gone, boundaries kept


def test_the_model_evaluates_validates_and_keys_it():
    plain = TransferFunction(FLAT_TF)
    tf = TransferFunction.from_json({"points": FLAT_TF, "gradient_opacity": [[100, 1], [20, 0], [0, 0]]})
    np.testing.assert_allclose(tf.gradient_factor([0, 20, 60, 100, 5000]), [0, 0, 0.5, 1, 1])
    np.testing.assert_allclose(plain.gradient_factor([0, 60]), [1, 1])
    assert tf.to_json()["gradient_opacity"] == [[0, 0], [20, 0], [100, 1]]
    assert TransferFunction.from_json(tf.to_json()) == tf
    # another illumination state and textures (everything keyed by the TF's key), and the key of a
    # TF without it is the one it always had (stored illumination stays valid)
    assert tf.key != plain.key and tf != plain
    assert plain.key == TransferFunction(FLAT_TF, gradient_opacity=None).key
    assert TransferFunction(FLAT_TF, gradient_opacity=[[0, 0], [20, 0], [100, 0.9]]).key != tf.key
    assert tf.windowed(50, 2).gradient_opacity.tolist() == tf.gradient_opacity.tolist()
    import pickle
    assert pickle.loads(pickle.dumps(tf)) == tf
    table = tf.gradient_opacity_table(200.0, 5)  # magnitudes 0, 50, 100, 150, 200
    np.testing.assert_allclose(table, [0, 0.375, 1, 1, 1])
    for bad, says in (("x", "must be a list"), ([], "at least one point"), ([[1]], "expected [magnitude, opacity]"),
                      ([[-1, 0]], "magnitude -1 must be within"), ([[0, 1.5]], "opacity 1.5 is outside 0..1"),
                      ([[0, True]], "is not a number"), ([[0, float("nan")]], "must be finite"),
                      ([[k, 1] for k in range(65)], "at most 64 points")):
        with pytest.raises(TransferFunctionError, match=None) as err:
            TransferFunction(FLAT_TF, gradient_opacity=bad)
        assert says in str(err.value), (bad, str(err.value))


def hollow_candidate(n: int = 48) -> "Volume":
    """A homogeneous sphere (500 HU in air, a one-voxel ramp at its boundary): its inside has no
    gradient, its boundary a strong one."""
    from voxlight.volume import Volume

    z, y, x = np.mgrid[0:n, 0:n, 0:n].astype(np.float32)
    r = np.sqrt((x - (n - 1) / 2) ** 2 + (y - (n - 1) / 2) ** 2 + (z - (n - 1) / 2) ** 2)
    inside = np.clip(n / 3 - r + 0.5, 0.0, 1.0)
    return Volume((-1000.0 + 1500.0 * inside).astype(np.float32), (1.0, 1.0, 1.0), "CT")


def render(renderer, key, volume, tf, **kw):
    from voxlight.request import RenderRequest

    if not renderer.has_volume(key):
        renderer.add_volume(key, volume)
    req = RenderRequest(**{"tf": tf, "mode": "emission", "width": 48, "height": 48, "adaptive_tolerance": 0,
                           "interactive": True, **kw})
    return renderer.render(key, req, preintegrate=kw.pop("preintegrate", True)).rgba.astype(np.float64) / 255


def test_the_ray_caster_removes_the_homogeneous_inside_as_the_numpy_reference_does(renderer):
    import raycast_reference as ref

    vol = hollow_candidate()
    n = vol.shape[0]
    common = dict(width=n, height=n, camera=ref.fitting_camera(vol), jitter=False, skip_empty=False)
    plain, edges = TransferFunction(FLAT_TF), TransferFunction(FLAT_TF, gradient_opacity=EDGES_ONLY)
    from voxlight.request import RenderRequest

    images = {}
    for name, tf in (("plain", plain), ("edges", edges)):
        renderer.add_volume("hollow", vol) if not renderer.has_volume("hollow") else None
        req = RenderRequest(tf=tf, mode="emission", adaptive_tolerance=0, interactive=True, **common)
        got = renderer.render("hollow", req, preintegrate=False).rgba.astype(np.float64) / 255
        expected = ref.emission_absorption(vol, tf)
        np.testing.assert_allclose(got, expected, atol=3 / 255, err_msg=name)
        images[name] = got
    centre, limb = (n // 2, n // 2), (n // 2, n // 2 - n // 3 + 1)  # the disc's middle, just inside its rim
    # without it the sphere is a solid disc; with it the middle shows only the front and back shells
    # (red: the colour in front of the black background)
    assert images["plain"][centre][0] > 0.9 and images["edges"][centre][0] < 0.5, (images["plain"][centre],
                                                                                   images["edges"][centre])
    # the boundary stays: a ray along the rim runs in the shell
    assert images["edges"][limb][0] > 0.8 * images["plain"][limb][0] > 0.4, (images["edges"][limb],
                                                                             images["plain"][limb])


def test_the_illumination_passes_classify_with_it(renderer):
    """The pre-classified extinction the shadow, LAO and scattering passes march (classify.comp) is
    scaled by the same factor, so the light sees the matter the frame shows: 0 inside, kept at the
    boundary; and a lit frame of the hollow sphere differs from the solid one's."""
    from voxlight.gpu.gradient_opacity import GRADIENT_SCALE, TABLE_SIZE
    from voxlight.gpu.illumination import passes
    from voxlight.gpu.volume_gpu import VolumeGPU
    import raycast_reference as ref

    vol = hollow_candidate(32)
    plain, edges = TransferFunction(FLAT_TF), TransferFunction(FLAT_TF, gradient_opacity=EDGES_ONLY)
    vgpu = VolumeGPU(renderer.ctx, vol)
    try:
        # point classification (filter 0): the factor alone makes the difference
        sig = {name: np.frombuffer(passes.sigma_volume(renderer.programs, vgpu, tf, 0.0).read(), np.float16)
               .astype(np.float64).reshape(vol.data.shape) for name, tf in (("plain", plain), ("edges", edges))}
    finally:
        vgpu.release()
    t = ref.normalised(vol)
    g = np.stack([(np.take(t, np.minimum(np.arange(32) + 1, 31), axis=a) - np.take(t, np.maximum(np.arange(32) - 1, 0), axis=a)) / 2
                  for a in range(3)])
    vmin, vmax = vol.value_range
    factor = np.interp(np.clip(np.sqrt((g * g).sum(axis=0)) * GRADIENT_SCALE, 0, 1), np.linspace(0, 1, TABLE_SIZE),
                       edges.gradient_opacity_table((vmax - vmin) / GRADIENT_SCALE, TABLE_SIZE))
    assert sig["plain"][16, 16, 16] > 0.1 and sig["edges"][16, 16, 16] == 0  # -ln(1 - 0.1) inside
    np.testing.assert_allclose(sig["edges"], sig["plain"] * factor, rtol=2e-3, atol=2e-3)
    boundary = (factor > 0.99) & (sig["plain"] > 0.05)
    assert boundary.sum() > 100
    lit = {name: render(renderer, "hollow32", vol, tf, mode="global", width=32, height=32)
           for name, tf in (("plain", plain), ("edges", edges))}
    assert np.abs(lit["plain"] - lit["edges"]).max() > 0.2
    from voxlight.request import RenderRequest

    states = [renderer.illumination_state("hollow32", RenderRequest(tf=tf, mode="global", width=32, height=32))
              for tf in (plain, edges)]
    assert set(states[0].cache_keys()).isdisjoint(states[1].cache_keys()), "an illumination state of its own"


def test_http_takes_it_in_an_inline_tf_and_says_what_is_wrong(tmp_path):
    """POST .../render with a gradient opacity renders (the request's TF has it); a bad one is a
    422 naming the point and what is wrong with it; the OpenAPI document describes it."""
    from fastapi.testclient import TestClient

    from fake_renderer import recording_renderer
    from voxlight.service.app import create_app
    from voxlight.service.settings import Settings
    from voxlight.volume import Volume

    Recording, seen = recording_renderer()
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=Recording)
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(Volume(np.full((8, 8, 8), 100, np.int16), (1.0, 1.0, 1.0), "CT"))
        tf = {"points": FLAT_TF, "gradient_opacity": EDGES_ONLY}
        r = c.post("/volumes/demo/render", json={"width": 32, "height": 32, "tf": tf})
        assert r.status_code == 200, r.text
        assert seen[-1].tf.gradient_opacity.tolist() == EDGES_ONLY
        for bad, says in (([[0, 0], [50, 1.5]], "point 1 [50, 1.5]: the opacity 1.5 is outside 0..1"),
                          ([[-2, 0]], "the magnitude -2 must be within"), ("edges", "must be a list"),
                          ([], "at least one point"), ([[0, 1, 2]], "expected [magnitude, opacity]")):
            r = c.post("/volumes/demo/render", json={"width": 32, "height": 32,
                                                      "tf": {"points": FLAT_TF, "gradient_opacity": bad}})
            assert r.status_code == 422 and says in r.text, (bad, r.status_code, r.text)
        assert c.get("/healthz").status_code == 200  # still serving
        doc = c.get("/openapi.json").json()
        assert "gradient_opacity" in str(doc["components"]["schemas"])
