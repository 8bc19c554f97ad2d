"""Gradient opacity (3D Slicer's second transfer function, issue 23 item 7): the model, the ray
caster against the numpy reference, the illumination passes' classification and the HTTP checks."""

from __future__ import annotations

import numpy as np
import pytest

from voxlight.transfer import TransferFunction, TransferFunctionError

FLAT_TF = [[-1000, 1, 1, 1, 0], [0, 1, 0.9, 0.8, 0.0], [200, 1, 0.9, 0.8, 0.25], [1000, 1, 0.9, 0.8, 0.25]]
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
