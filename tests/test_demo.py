"""The embedded demo volume."""

from __future__ import annotations

import time

import numpy as np
import pytest

from voxlight.demo import DEMO_ID, demo_volume
from voxlight.transfer import preset


@pytest.fixture(scope="module")
def vol():
    return demo_volume(128)


def test_shape_type_frame(vol):
    assert DEMO_ID == "demo"
    assert vol.data.shape == (128, 128, 128) and vol.data.dtype == np.int16
    assert vol.modality == "CT" and vol.name == "demo"
    assert vol.source_orientation == "LPS"
    assert 170 < vol.extent_mm[2] < 260


def test_hu_ranges(vol):
    d = vol.data
    lo, hi = vol.value_range
    assert -1024 <= lo <= -950 and 2500 <= hi <= 3071
    assert np.median(d[:, :, :8]) < -950  # air at the sides
    assert np.median(d[0]) < 100  # no bone filling the bottom slice
    c = d[85:95, 55:70, 55:70]  # inside the brain
    assert 15 < np.median(c) < 45
    assert np.count_nonzero((d > 700) & (d < 1300)) > 20000  # skull
    assert np.count_nonzero(d > 1350) > 100  # teeth


def test_fragment(vol):
    d = vol.data
    assert d.max() >= 2500
    zz, yy, xx = np.nonzero(d >= 2500)
    assert 1 <= len(zz) <= 200  # a few voxels
    # off-centre, inside the brain (surrounded by brain-like values), on the patient's left
    assert xx.mean() > 64 + 5
    box = d[zz.min() - 3:zz.max() + 4, yy.min() - 3:yy.max() + 4, xx.min() - 3:xx.max() + 4]
    rest = box[box < 2500]
    assert 0 < np.median(rest) < 60


def test_face_is_anterior(vol):
    d = vol.data
    nz, ny, nx = d.shape
    tissue = d > -300
    # at nose height in the midline: the head reaches further anterior (low y)
    # from the centre than posterior, because of the nose
    z_nose = int(nz / 2 + (-20.0) / vol.spacing[2])
    mid = tissue[z_nose, :, nx // 2 - 1:nx // 2 + 2].any(axis=1)
    first, last = np.argmax(mid), ny - 1 - np.argmax(mid[::-1])
    assert (ny / 2 - first) > (last - ny / 2) + 8
    # more tissue in front than behind at face height, near the midline
    front = tissue[z_nose - 5:z_nose + 5, : ny // 4, nx // 2 - 10: nx // 2 + 10].sum()
    back = tissue[z_nose - 5:z_nose + 5, -(ny // 4):, nx // 2 - 10: nx // 2 + 10].sum()
    assert front > back
    # eye sockets: fat/air holes in the front of the head at eye height, left and right
    z_eye = int(nz / 2 + 12.0 / vol.spacing[2])
    for x_mm in (-31.0, 31.0):
        xi = int(nx / 2 + x_mm / vol.spacing[0])
        yi = int(ny / 2 - 64.0 / vol.spacing[1])
        assert -300 < np.median(d[z_eye - 1:z_eye + 2, yi + 8:yi + 11, xi - 1:xi + 2]) < 0  # behind the globe


def test_bone_tf_sees_skull(vol):
    tf = preset("CT-Bone")
    occ = tf.max_alpha_in(vol.data.min(), vol.data.max())
    assert occ > 0
    sig = tf.sigma(vol.data[::4, ::4, ::4])
    assert 0.01 < np.mean(sig > 0.5) < 0.5


def test_deterministic_and_fast():
    t = time.perf_counter()
    a = demo_volume(128)
    elapsed = time.perf_counter() - t
    b = demo_volume(128)
    assert np.array_equal(a.data, b.data)
    assert elapsed < 2.0  # < 1 s on an idle core; slack for a shared machine
    small = demo_volume(64)
    assert small.data.shape == (64, 64, 64) and small.data.max() >= 2500
    assert small.spacing[0] == pytest.approx(2 * a.spacing[0])


def test_edges_are_smooth_partial_volume_ramps(vol):
    """Every surface is a smooth ramp over a couple of voxels (a scanner's blur), not a binary
    voxel edge: the old phantom's staircase edges showed as rings on the cranium."""
    d = vol.data.astype(np.float64)
    n = d.shape[0]
    column = d[n // 2:, n // 2, n // 2]  # from the centre up through the vertex
    steps = np.abs(np.diff(column))
    jump = column.max() - column.min()
    assert jump > 1500  # brain -> bone -> air
    assert steps.max() < 0.35 * jump, "an edge within about one voxel"  # the old phantom: 0.41
    # the skin's rise from air takes several voxels: no step is half of it
    k_air = n // 2 + int(np.flatnonzero(column > -900)[-1])
    profile = d[k_air - 4:k_air + 3, n // 2, n // 2]  # scalp -> air
    assert profile.min() < -990 and np.abs(np.diff(profile)).max() < 0.5 * 1025, profile  # the old one: 0.75
