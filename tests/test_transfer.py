"""Transfer functions and presets (plain numpy, quick)."""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

import voxlight.transfer as T
from voxlight.transfer import (TransferFunction, TransferFunctionError, default_for, load_tf, preset,
                               preset_names, table_values)

XML = Path(__file__).resolve().parents[2] / "shared" / "data" / "presets" / "slicer-presets.xml"

EXPECTED = ["CT-Bone", "CT-Soft-Tissue", "CT-Muscle", "CT-Lung", "CT-AAA", "CT-Chest-Contrast-Enhanced",
            "CT-Cardiac", "MR-Default", "MR-T2-Brain", "MR-Angio", "MR-MIP"]


def tf_of(*rows, **kw) -> TransferFunction:
    return TransferFunction([list(r) for r in rows], **kw)


# --- presets -------------------------------------------------------------------

def test_presets_exist_and_are_valid():
    names = preset_names()
    for name in EXPECTED:
        assert name in names
    assert len(names) == 25
    for name in names:
        tf = preset(name)
        assert tf.name == name
        assert np.all(np.diff(tf.points[:, 0]) > 0)
        assert not tf.is_transparent()
    assert isinstance(T.PRESETS, dict) and set(T.PRESETS) == set(names)
    assert "3D Slicer" in T.PRESET_SOURCE and "1a889b0d" in T.PRESET_SOURCE


def test_preset_json_carries_citation():
    from importlib import resources
    doc = json.loads(resources.files("voxlight").joinpath("presets/slicer.json").read_text())
    assert doc["source"] == ("3D Slicer, Modules/Loadable/VolumeRendering/Resources/presets.xml @ 1a889b0d "
                             "(3D Slicer License, BSD-style); https://www.slicer.org")


def test_preset_lookup_case_insensitive_and_unknown():
    assert preset("ct-bone") is preset("CT-Bone")
    assert preset("  MR-default ") is preset("MR-Default")
    with pytest.raises(TransferFunctionError) as e:
        preset("CT-Nonexistent")
    assert "CT-Bone" in str(e.value) and "MR-Default" in str(e.value)


def test_default_for_modality():
    assert default_for("CT").name == "CT-Bone"
    assert default_for("ct").name == "CT-Bone"
    assert default_for("MR").name == "MR-Default"
    assert default_for("OT").name == "MR-Default"


def _xml_preset(name):
    if not XML.is_file():
        pytest.skip("shared/data/presets/slicer-presets.xml not available")
    for vp in ET.parse(XML).getroot().iter("VolumeProperty"):
        if vp.get("name") == name:
            c = [float(v) for v in vp.get("colorTransfer").split()]
            o = [float(v) for v in vp.get("scalarOpacity").split()]
            assert int(c[0]) == len(c) - 1 and int(o[0]) == len(o) - 1
            return np.array(c[1:]).reshape(-1, 4), np.array(o[1:]).reshape(-1, 2), vp
    raise AssertionError(name)


@pytest.mark.parametrize("name", ["CT-Bone", "CT-Chest-Contrast-Enhanced", "MR-T2-Brain"])
def test_converted_preset_matches_xml(name):
    colour, opacity, vp = _xml_preset(name)
    tf = preset(name)
    # every XML control point is reproduced exactly (to the JSON's 1e-6 rounding)
    for x, r, g, b in colour:
        assert np.allclose(tf.evaluate(x)[:3], [r, g, b], atol=2e-6)
    for x, a in opacity:
        assert tf.alpha(x) == pytest.approx(a, abs=2e-6)
    # and between points both stay linear in value
    xs = np.linspace(opacity[0, 0], opacity[-1, 0], 97)
    assert np.allclose(tf.alpha(xs), np.interp(xs, opacity[:, 0], opacity[:, 1]), atol=2e-6)
    for ch in range(3):
        assert np.allclose(tf.evaluate(xs)[:, ch], np.interp(xs, colour[:, 0], colour[:, ch + 1]), atol=2e-6)
    assert tf.ambient == float(vp.get("ambient"))
    assert tf.diffuse == float(vp.get("diffuse"))
    assert tf.specular == float(vp.get("specular"))
    assert tf.specular_power == float(vp.get("specularPower"))


def test_ct_bone_known_points():
    tf = preset("CT-Bone")
    assert tf.alpha(641.385) == pytest.approx(0.715686)
    assert tf.alpha(-16.4458) == 0.0
    assert np.allclose(tf.evaluate(-16.4458)[:3], [0.729412, 0.254902, 0.301961])
    assert tf.alpha(-1000) == 0.0
    assert 0.7 < tf.alpha(1000) < 0.72


# --- construction and evaluation -----------------------------------------------

def test_sorting_and_interpolation_and_clamping():
    tf = tf_of([100, 1, 1, 1, 0.5], [0, 0, 0, 0, 0])
    assert np.array_equal(tf.points[:, 0], [0, 100])
    assert tf.alpha(50) == pytest.approx(0.25)
    assert np.allclose(tf.evaluate(25), [0.25, 0.25, 0.25, 0.125])
    # held beyond the ends
    assert np.allclose(tf.evaluate([-1e6, -1]), 0)
    assert np.allclose(tf.evaluate([101, 1e9]), [1, 1, 1, 0.5])
    assert tf.evaluate(np.zeros((2, 3))).shape == (2, 3, 4)
    assert tf.name is None
    assert (tf.ambient, tf.diffuse, tf.specular, tf.specular_power) == (0.2, 0.8, 0.2, 10.0)


def test_immutable():
    tf = tf_of([0, 0, 0, 0, 0], [1, 1, 1, 1, 1])
    with pytest.raises(AttributeError):
        tf.name = "x"
    with pytest.raises(ValueError):
        tf.points[0, 0] = 5


def test_extinction():
    assert T.extinction(0.0) == 0.0
    d = 2.5
    s = T.extinction(0.3)
    assert 1 - np.exp(-s * 1.0) == pytest.approx(0.3)  # opacity over 1 mm is alpha
    assert 1 - np.exp(-s * d) == pytest.approx(1 - 0.7 ** d)
    assert T.extinction(1.0) == pytest.approx(-np.log(0.001))
    assert TransferFunction.extinction(1.0) == T.extinction(0.999)


def test_key_stable_and_sensitive():
    a = tf_of([0, 0, 0, 0, 0], [100, 1, 0.5, 0.25, 0.5])
    b = tf_of([100, 1, 0.5, 0.25, 0.5 + 1e-9], [0, 0, 0, 0, 0], name="other")
    c = tf_of([0, 0, 0, 0, 0], [100, 1, 0.5, 0.25, 0.51])
    assert a.key == b.key  # rounding to 1e-6, independent of input order and name
    assert a.key != c.key
    assert isinstance(a.key, str) and 8 <= len(a.key) <= 32
    assert preset("CT-Bone").key == preset("ct-bone").key


def test_json_round_trip():
    tf = tf_of([0, 0, 0, 0, 0], [250.5, 1, 0.5, 0.25, 0.125], name="mine", ambient=0.1, specular_power=40)
    obj = tf.to_json()
    back = TransferFunction.from_json(json.loads(json.dumps(obj)))
    assert back == tf and back.key == tf.key
    assert np.array_equal(back.points, tf.points)
    assert back.name == "mine" and back.ambient == 0.1 and back.specular_power == 40
    inline = TransferFunction.from_json({"points": [[0, 0, 0, 0, 0], [1, 1, 1, 1, 1]]})
    assert inline.name is None and "name" not in inline.to_json()
    for name in preset_names():
        p = preset(name)
        assert TransferFunction.from_json(p.to_json()) == p


@pytest.mark.parametrize("obj, fragment", [
    ({"points": []}, "at least one"),
    ({}, "points"),
    ([[0, 0, 0, 0, 0]], "JSON object"),
    ({"points": "CT-Bone"}, "list"),
    ({"points": 5}, "list"),
    ({"points": [[0, 0, 0, 0]]}, "point 0"),
    ({"points": [[0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0]]}, "point 1"),
    ({"points": [[0, 0, 0, 0, 0], [2e9, 0, 0, 0, 0]]}, "beyond"),
    ({"points": [[0, 0, 0, 0, 0], [float("nan"), 0, 0, 0, 0]]}, "point 1"),
    ({"points": [[0, 0, 0, 0, 0], [1, 1.5, 0, 0, 0]]}, "r 1.5 is outside 0..1"),
    ({"points": [[0, 0, 0, 0, 0], [1, 0, -0.1, 0, 0]]}, "g -0.1 is outside"),
    ({"points": [[0, 0, 0, 0, 2]]}, "alpha 2 is outside"),
    ({"points": [[0, 0, 0, 0, 0], [1, 0, 0, "x", 0]]}, "point 1"),
    ({"points": [[0, 0, 0, 0, 0], [None, 0, 0, 0, 0]]}, "not a number"),
    ({"points": [[0, 0, 0, 0, 0], [1, True, 0, 0, 0]]}, "not a number"),
    ({"points": [[0, 0, 0, 0, 0], "abc"]}, "point 1"),
    ({"points": [[0, 0, 0, 0, 0]], "ambient": -1}, "ambient"),
    ({"points": [[0, 0, 0, 0, 0]], "specular_power": "high"}, "specular_power"),
    ({"points": [[0, 0, 0, 0, 0]], "name": 3}, "name"),
    ({"point": [[0, 0, 0, 0, 0]]}, "unknown"),
])
def test_bad_json(obj, fragment):
    with pytest.raises(TransferFunctionError) as e:
        TransferFunction.from_json(obj)
    assert fragment in str(e.value)


def test_load_tf(tmp_path):
    assert load_tf("CT-Bone") is preset("CT-Bone")
    assert load_tf("mr-default").name == "MR-Default"
    f = tmp_path / "tf.json"
    f.write_text(json.dumps({"name": "file", "points": [[0, 0, 0, 0, 0], [10, 1, 1, 1, 1]]}))
    assert load_tf(str(f)).name == "file"
    assert load_tf(f).name == "file"
    assert load_tf('{"points": [[0, 1, 1, 1, 0.5]]}').alpha(3) == 0.5
    with pytest.raises(TransferFunctionError, match="neither"):
        load_tf(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(TransferFunctionError, match="cannot read"):
        load_tf(str(bad))
    bad.write_text('{"points": []}')
    with pytest.raises(TransferFunctionError, match="at least one"):
        load_tf(str(bad))


def test_is_transparent():
    assert tf_of([0, 1, 1, 1, 0], [5, 0, 0, 0, 0]).is_transparent()
    assert not tf_of([0, 1, 1, 1, 0], [5, 0, 0, 0, 1e-6]).is_transparent()


# --- GPU tables ----------------------------------------------------------------

def test_table_values():
    v = table_values(-1000, 3000, 5)
    assert np.array_equal(v, [-1000, 0, 1000, 2000, 3000])


def test_lookup_table_matches_evaluate_on_smooth_tf():
    tf = preset("CT-Muscle")
    lut = tf.lookup_table(-1024, 3071, 1024)
    assert lut.shape == (1024, 4) and lut.dtype == np.float32
    v = table_values(-1024, 3071, 1024)
    direct = tf.evaluate(v)
    # bin averages equal point values except in the bins holding a kink
    kink = np.zeros(1024, bool)
    h = v[1] - v[0]
    for x in tf.points[:, 0]:
        kink |= np.abs(v - x) < h
    # (sigma is convex in alpha: a bin average differs by about sigma'' h^2 / 24, ~1e-6 here)
    assert np.allclose(lut[~kink, 3], T.extinction(direct[~kink, 3]), rtol=1e-4, atol=1e-5)
    # colour is extinction-weighted over the bin: it shifts slightly where sigma starts from 0
    assert np.allclose(lut[~kink, :3], direct[~kink, :3], atol=1e-3)
    assert np.allclose(lut[kink, 3], T.extinction(direct[kink, 3]), atol=0.05)
    # a linear ramp: every bin equals the point value
    ramp = tf_of([0, 0, 0, 0, 0], [100, 1, 1, 1, 0.5])
    lut = ramp.lookup_table(10, 90, 81)
    assert np.allclose(lut[:, 3], T.extinction(ramp.alpha(np.arange(10, 91))), rtol=2e-4)


def test_lookup_table_keeps_narrow_peak():
    # a 2 HU wide spike between entries 10 HU apart
    tf = tf_of([0, 1, 1, 1, 0], [104, 1, 1, 1, 0], [105, 1, 0, 0, 0.8], [106, 1, 1, 1, 0], [200, 1, 1, 1, 0])
    lut = tf.lookup_table(0, 200, 21)  # entries at 0, 10, ..., 200
    assert tf.alpha(table_values(0, 200, 21)).max() == 0  # point sampling would lose it
    i = 10  # bin [95, 105] + [105, 115]: entries 10 and 11 share the spike
    assert lut[i, 3] > 0 and lut[i + 1, 3] > 0
    # the table keeps the spike's integral of sigma over value
    h = 10.0
    fine = np.linspace(103, 107, 40001)
    exact = np.trapezoid(tf.sigma(fine), fine)
    assert lut[:, 3].sum() * h == pytest.approx(exact, rel=1e-4)
    assert lut[i, 0] > 0.95 and lut[i, 1] < 0.5 and lut[i, 2] < 0.5  # the spike's red dominates


def test_preintegration_constant_tf():
    tf = tf_of([0, 0.2, 0.4, 0.6, 0.3])
    pre = tf.preintegration_table(-100, 100, 32)
    s = T.extinction(0.3)
    assert pre.shape == (32, 32, 4) and pre.dtype == np.float32
    assert np.allclose(pre, [0.2 * s, 0.4 * s, 0.6 * s, s], rtol=1e-5)


def _numeric_average(tf, f, b, m=20001):
    v = np.linspace(f, b, m)
    ev = tf.evaluate(v)
    sig = T.extinction(ev[:, 3])
    vals = np.stack([sig * ev[:, 0], sig * ev[:, 1], sig * ev[:, 2], sig], axis=1)
    return np.trapezoid(vals, v, axis=0) / (b - f)


def test_preintegration_ramp_vs_numeric():
    tf = tf_of([-200, 0, 0, 1, 0], [300, 1, 0.5, 0, 1.0], [500, 0.5, 1, 0.2, 0.2])
    n = 64
    vmin, vmax = -500, 800
    pre = tf.preintegration_table(vmin, vmax, n)
    v = table_values(vmin, vmax, n)
    rng = np.random.default_rng(1)
    for _ in range(40):
        f, b = rng.integers(0, n, 2)
        if f == b:
            continue
        ref = _numeric_average(tf, v[f], v[b])
        assert np.allclose(pre[b, f], ref, rtol=1e-3, atol=1e-5), (f, b)
        assert np.allclose(pre[f, b], pre[b, f])  # symmetric in direction
    # diagonal: point values
    ev = tf.evaluate(v)
    s = T.extinction(ev[:, 3])
    diag = pre[np.arange(n), np.arange(n)]
    assert np.allclose(diag[:, 3], s, rtol=1e-6)
    assert np.allclose(diag[:, :3], ev[:, :3] * s[:, None], rtol=1e-6, atol=1e-7)


def test_preintegration_steep_presets_vs_numeric():
    # clamp region (alpha 1 -> sigma = ln 1000) and steep ramps of real presets
    for name in ("CT-MIP", "CT-Soft-Tissue", "CT-AAA"):
        tf = preset(name)
        n = 48
        pre = tf.preintegration_table(-1024, 3071, n)
        v = table_values(-1024, 3071, n)
        for f, b in [(0, n - 1), (10, 20), (23, 22), (30, 5), (17, 18)]:
            ref = _numeric_average(tf, v[f], v[b], 400001)
            assert np.allclose(pre[b, f], ref, rtol=1e-3, atol=1e-5), (name, f, b)


def test_preintegration_step_independence():
    """Compositing one 2 mm segment equals two 1 mm segments through the midpoint value."""
    tf = tf_of([0, 1, 0, 0, 0], [100, 0, 1, 0, 0.9])
    n = 201
    pre = tf.preintegration_table(0, 100, n).astype(np.float64)

    def seg(f, b, d):
        e = pre[b, f]
        a = 1 - np.exp(-d * e[3])
        return e[:3] / e[3] * a, a

    c_one, a_one = seg(0, 200, 2.0)
    c1, a1 = seg(0, 100, 1.0)
    c2, a2 = seg(100, 200, 1.0)
    assert a1 + (1 - a1) * a2 == pytest.approx(a_one, rel=1e-6)  # optical depth adds exactly
    assert np.allclose(c1 + (1 - a1) * c2, c_one, atol=0.05)  # colour: first-order agreement


def test_tables_degenerate_range():
    tf = preset("CT-Bone")
    lut = tf.lookup_table(500, 500, 16)
    assert np.allclose(lut[:, 3], T.extinction(tf.alpha(500)))
    pre = tf.preintegration_table(500, 500, 8)
    assert pre.shape == (8, 8, 4) and np.allclose(pre[..., 3], T.extinction(tf.alpha(500)))
    with pytest.raises(TransferFunctionError):
        tf.lookup_table(10, 0)


# --- block emptiness -----------------------------------------------------------

def test_max_alpha_in_vs_brute_force():
    rng = np.random.default_rng(7)
    xs = np.sort(rng.uniform(-1000, 3000, 12))
    al = rng.uniform(0, 1, 12) * (rng.uniform(size=12) > 0.4)
    pts = np.column_stack([xs, rng.uniform(size=(12, 3)), al])
    # a narrow peak between two zero points
    pts = np.vstack([pts, [1500.2, 1, 1, 1, 0.0], [1500.5, 1, 0, 0, 0.6], [1500.8, 1, 1, 1, 0.0]])
    pts = pts[np.argsort(pts[:, 0])]
    pts = pts[np.concatenate([[True], np.diff(pts[:, 0]) > 0])]
    tf = TransferFunction(pts)
    lo = rng.uniform(-1500, 3500, 3000)
    hi = lo + rng.exponential(300, 3000)
    got = tf.max_alpha_in(lo, hi)
    for a, b, g in zip(lo[:400], hi[:400], got[:400]):
        dense = np.concatenate([np.linspace(a, b, 2001), tf.points[(tf.points[:, 0] >= a) & (tf.points[:, 0] <= b), 0]])
        assert g == pytest.approx(tf.alpha(dense).max(), abs=1e-12)
    # narrow peak inside a block whose range is sampled nowhere near it
    assert tf.max_alpha_in(np.array([1500.0]), np.array([1501.0]))[0] >= 0.6
    assert tf.max_alpha_in(np.array([1490.0]), np.array([1510.0]))[0] >= 0.6
    # reversed intervals and shape
    assert np.allclose(tf.max_alpha_in(hi[:50], lo[:50]), got[:50])
    assert tf.max_alpha_in(lo.reshape(30, 100), hi.reshape(30, 100)).shape == (30, 100)


def test_max_alpha_in_emptiness_is_conservative():
    tf = preset("CT-Bone")  # alpha 0 below -16.4458
    assert tf.max_alpha_in([-1000.0], [-20.0])[0] == 0
    assert tf.max_alpha_in([-1000.0], [-16.0])[0] > 0
    z = tf_of([0, 0, 0, 0, 0], [10, 0, 0, 0, 0], [10.001, 0, 0, 0, 0.01], [11, 0, 0, 0, 0])
    assert z.max_alpha_in([0.0], [10.0005])[0] > 0
    assert z.max_alpha_in([0.0], [10.0])[0] == 0
    assert z.max_alpha_in([11.0], [1e6])[0] == 0
    assert z.max_alpha_in(np.array([5.0], np.float32), np.array([10.5], np.float32))[0] == 0.01
    assert z.max_alpha_in([0.0], [9.5], pad=0.6)[0] > 0
    assert z.max_alpha_in([0.0], [9.5], pad=0.4)[0] == 0
    # NaN bounds: conservative (global maximum)
    assert z.max_alpha_in([np.nan], [0.0])[0] == 0.01


def test_lookup_table_support_within_documented_pad():
    """Where max_alpha_in(pad=1.5 h) says 0, the linearly filtered table is 0 too."""
    tf = preset("CT-Bone")
    n, vmin, vmax = 1024, -1024.0, 3071.0
    lut = tf.lookup_table(vmin, vmax, n)
    h = (vmax - vmin) / (n - 1)
    t = np.linspace(0, 1, 20001)
    filtered = np.interp(t * (n - 1), np.arange(n), lut[:, 3])  # GL linear filtering, texel centres
    v = vmin + t * (vmax - vmin)
    empty = tf.max_alpha_in(v, v, pad=1.5 * h) == 0
    assert empty.any() and np.all(filtered[empty] == 0)


def test_window_is_the_span_of_the_inner_points():
    # Slicer's end points only mark the value range: CT-Bone's window is its ramp
    assert preset("CT-Bone").window() == pytest.approx(((-16.4458 + 641.385) / 2, 641.385 + 16.4458))
    assert preset("CT-Lung").window() == pytest.approx(((-600 - 399) / 2, 201))
    three = TransferFunction([[-1000, 0, 0, 0, 0], [200, 1, 0.8, 0.6, 0.05], [3000, 1, 1, 1, 0.5]])
    assert three.window() == (1000.0, 4000.0)  # too few points: all of them


def test_windowed_moves_and_stretches_about_the_level():
    tf = preset("CT-Bone")
    level, width = tf.window()
    w = tf.windowed(shift=50, scale=0.5)
    assert w.window() == pytest.approx((level + 50, width * 0.5))
    # what was at value v is now at level + 50 + (v - level) / 2: same colours and opacities
    v = np.linspace(-500, 1500, 41)
    np.testing.assert_allclose(w.evaluate(level + 50 + (v - level) * 0.5), tf.evaluate(v), atol=1e-12)
    assert (w.name, w.ambient, w.specular_power) == (tf.name, tf.ambient, tf.specular_power)
    assert tf.windowed() is tf
    with pytest.raises(TransferFunctionError, match="scale must be > 0"):
        tf.windowed(scale=0)


def test_points_at_the_same_value_make_a_step():
    tf = TransferFunction.from_json({"points": [[0, 0, 0, 0, 0], [10, 0, 0, 0, 0], [10, 1, 1, 1, 1], [20, 1, 1, 1, 1]]})
    assert tf.points[2, 0] > 10 and tf.points[2, 0] - 10 < 1e-12
    np.testing.assert_allclose(tf.alpha([5, 9.999, 10.001, 15]), [0, 0, 1, 1], atol=1e-6)
