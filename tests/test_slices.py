"""Slices and thick slabs (voxlight/slices.py, GET /volumes/{id}/slice) against numpy.

You should see: each axis plane is the numpy slice of the LPS voxels in the radiological
orientation (axial data[k], coronal data[::-1, j, :], sagittal data[::-1, :, i]), an oblique
plane with an axis plane's normal the same picture, a slab's MIP/MinIP/average numpy's
max/min/mean over its slices, the window in the volume's units, and a JSON 4xx naming the
problem for every bad input.
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from voxlight import slices
from voxlight.encode import read_image
from voxlight.service.app import create_app
from voxlight.service.settings import Settings
from voxlight.volume import Volume

SHAPE_ZYX = (20, 30, 40)


def phantom(spacing=(1.0, 1.0, 1.0)) -> Volume:
    """Random 'HU' in [-1000, 1000): every voxel different, so a wrong axis or flip shows."""
    data = np.random.default_rng(3).integers(-1000, 1000, SHAPE_ZYX).astype(np.int16)
    return Volume(data, spacing, "CT")


def centre_of(vol: Volume, i: int, j: int, k: int) -> list[float]:
    """Voxel (x=i, y=j, z=k)'s centre in the centred LPS frame (mm)."""
    return [(n + 0.5) * s - e / 2 for n, s, e in zip((i, j, k), vol.spacing, vol.extent_mm)]


def test_axis_planes_are_the_numpy_slices_in_patient_orientation():
    vol = phantom()
    d = vol.data.astype(np.float32)
    p = centre_of(vol, 13, 11, 7)
    for plane, want in (("axial", d[7]), ("coronal", d[::-1, 11, :]), ("sagittal", d[::-1, :, 13])):
        got, geometry = slices.make_slice(vol, plane, p)
        assert np.array_equal(got, want), plane
        # pixel (13 or 11, row of voxel 7) maps back to the point: the geometry is where the picture lies
        col = 11 if plane == "sagittal" else 13
        row = 11 if plane == "axial" else SHAPE_ZYX[0] - 1 - 7
        at = np.add(geometry.origin_mm, np.multiply(col, geometry.column_mm) + np.multiply(row, geometry.row_mm))
        np.testing.assert_allclose(at, p, atol=1e-9)
        # the same normal as an oblique plane: the same picture, trilinear at the voxel centres
        oblique, _ = slices.make_slice(vol, "oblique", p, normal=geometry.normal)
        np.testing.assert_allclose(oblique, want, atol=1e-3)
    # one number: mm along the normal from the centre (axial: superior)
    got, _ = slices.make_slice(vol, "axial", [p[2]])
    assert np.array_equal(got, d[7])


def test_slabs_are_numpy_max_min_and_mean_over_their_slices():
    vol = phantom()
    d = vol.data.astype(np.float32)
    p = centre_of(vol, 13, 11, 7)
    for slab, reduce in (("mip", np.max), ("minip", np.min), ("average", np.mean)):
        got, geometry = slices.make_slice(vol, "axial", p, thickness_mm=5, slab=slab)
        np.testing.assert_allclose(got, reduce(d[5:10], axis=0), rtol=1e-6)
        assert geometry.planes == 5 and geometry.thickness_mm == 5
        got, _ = slices.make_slice(vol, "sagittal", p, thickness_mm=3, slab=slab)
        np.testing.assert_allclose(got, reduce(d[::-1, :, 12:15], axis=2), rtol=1e-6)
    # an oblique slab along z, 3 planes 1 mm apart through voxel centres: the same as the axial slab
    got, geometry = slices.make_slice(vol, "oblique", p, normal=(0, 0, 1), thickness_mm=3)
    np.testing.assert_allclose(got, d[6:9].max(axis=0), atol=1e-3)
    assert geometry.planes == 3


def test_anisotropic_in_plane_spacing_is_resampled_to_square_pixels():
    vol = phantom(spacing=(1.0, 1.0, 2.0))  # 2 mm slices: the coronal picture is 40 x 40 mm at 1 mm
    got, geometry = slices.make_slice(vol, "coronal", centre_of(vol, 0, 11, 0))
    assert got.shape == (40, 40) and np.allclose(geometry.row_mm, (0, 0, -1))
    d = vol.data.astype(np.float32)
    # rows 1, 3, 5 ... fall on slice centres (top row: 0.5 mm below the top face)
    np.testing.assert_allclose(got[1::2][:-1], d[::-1, 11, :][:-1] * 0.75 + d[::-1, 11, :][1:] * 0.25, atol=1e-2)


def test_windowing_is_linear_in_the_volumes_units():
    grey = slices.windowed(np.array([[-300.0, -160.0, -60.0, 240.0, np.nan]]), 40, 400)
    assert grey.tolist() == [[0, 0, 64, 255, 0]]  # level - width / 2 black, outside the volume black


@pytest.fixture()
def client(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=FakeRenderer)
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(phantom())
        yield c


def _grey(resp, tmp_path) -> np.ndarray:
    path = tmp_path / "slice.png"
    path.write_bytes(resp.content)
    return read_image(str(path))[..., 0]


def test_the_endpoint_answers_the_windowed_slice_and_where_it_lies(client, tmp_path):
    vol = client.app.state.voxlight.store.lookup("demo").volume
    p = ",".join(str(c) for c in centre_of(vol, 13, 11, 7))
    r = client.get("/volumes/demo/slice", params={"plane": "coronal", "position": p, "level": 0, "width": 2000})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    want = slices.windowed(vol.data[::-1, 11, :].astype(np.float32), 0, 2000)
    assert np.array_equal(_grey(r, tmp_path), want)
    info = json.loads(r.headers["x-voxlight-slice"])
    assert info["window"] == [0, 2000] and info["width"] == 40 and info["height"] == 20 and info["slab"] is None
    assert "slice;dur=" in r.headers["server-timing"]
    r = client.get("/volumes/demo/slice", params={"plane": "axial", "position": p, "thickness": 5, "slab": "mip",
                                                  "level": 0, "width": 2000})
    assert np.array_equal(_grey(r, tmp_path), slices.windowed(vol.data[5:10].max(axis=0).astype(np.float32), 0, 2000))
    assert json.loads(r.headers["x-voxlight-slice"])["window"] == [0, 2000]
    assert json.loads(r.headers["x-voxlight-slice"])["slab"] == "mip"
    jpeg = client.get("/volumes/demo/slice", params={"format": "jpeg"})
    assert jpeg.status_code == 200 and jpeg.content[:2] == b"\xff\xd8"
    spec = client.get("/openapi.json").json()["paths"]["/volumes/{volume_id}/slice"]["get"]
    assert {p["name"] for p in spec["parameters"]} >= {"plane", "position", "normal", "thickness", "slab",
                                                         "level", "width", "format"}


@pytest.mark.parametrize("query,status,words", [
    ({"plane": "transverse"}, 422, ("plane", "axial")),
    ({"position": "1,2"}, 422, ("position", "pattern")),
    ({"position": "a,b,c"}, 422, ("position", "pattern")),
    ({"position": "nan"}, 422, ("position",)),
    ({"position": "0,0,500"}, 400, ("outside the volume",)),
    ({"plane": "oblique"}, 422, ("normal",)),
    ({"plane": "oblique", "normal": "0,0,0"}, 422, ("non-zero",)),
    ({"plane": "axial", "normal": "0,0,1"}, 422, ("oblique",)),
    ({"thickness": -1}, 422, ("thickness",)),
    ({"slab": "max"}, 422, ("slab",)),
    ({"width": 0}, 422, ("width",)),
    ({"format": "gif"}, 422, ("format",)),
])
def test_every_bad_input_is_a_clear_4xx(client, query, status, words):
    r = client.get("/volumes/demo/slice", params=query)
    assert r.status_code == status, r.text
    detail = json.dumps(r.json()["detail"]).lower()
    assert all(w.lower() in detail for w in words), detail
    assert client.get("/volumes/nope/slice").status_code == 404
    assert client.get("/volumes/demo/slice").status_code == 200  # it keeps serving


def test_a_512_slice_takes_tens_of_milliseconds():
    """Measured, not asserted tightly (the machine is shared): a 512 x 512 axial slice and an
    oblique one of a 512 x 512 x 256 volume."""
    data = np.random.default_rng(0).integers(-1000, 1000, (256, 512, 512)).astype(np.int16)
    vol = Volume(data, (1.0, 1.0, 1.0), "CT")
    times = {}
    for name, kw in (("axial", {}), ("oblique", {"normal": (0.3, 0.2, 1.0)})):
        t = time.perf_counter()
        values, _ = slices.make_slice(vol, name if name == "axial" else "oblique", max_size=512, **kw)
        slices.windowed(values, 40, 400)
        times[name] = (time.perf_counter() - t) * 1000
    print(times)
    assert times["axial"] < 100 and times["oblique"] < 400, times


def test_a_tilted_plane_keeps_its_neighbours_orientation_and_covers_its_section():
    """A plane tilted 20 degrees from axial is seen as the axial is (rows towards posterior,
    columns towards the patient's left) and its picture spans the plane's section of the box,
    not the box's whole outline (before: 48 % of such a picture lay outside the volume)."""
    vol = Volume(np.zeros((64, 128, 128), np.int16), (1.0, 1.0, 1.0), "CT")
    values, g = slices.make_slice(vol, "oblique", normal=(0.3, 0.2, 1.0))
    column, row = np.array(g.column_mm), np.array(g.row_mm)
    assert column[0] > 0.9 and row[1] > 0.9, (column, row)
    assert np.isnan(values).mean() < 0.1
    _, coronal = slices.make_slice(vol, "oblique", normal=(0.1, 1.0, 0.2))  # nearer coronal: superior up
    assert coronal.row_mm[2] < -0.9
