"""GET /volumes/{id}/turntable (service/routes/export.py) with the numpy stand-in renderer.

You should see: an animated GIF of `frames` converged frames, the first the view asked for, the
others turned about the superior axis; a readable file name; bad sizes and counts a 422.
"""

from __future__ import annotations

import numpy as np
import OpenImageIO as oiio
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from voxlight.encode import decode_image
from voxlight.service.app import create_app
from voxlight.service.settings import Settings
from voxlight.volume import Volume


@pytest.fixture()
def client(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=FakeRenderer)
    with TestClient(app, raise_server_exceptions=False) as c:
        data = np.full((24, 20, 16), -1000, np.int16)
        data[4:20, 6:14, 3:7] = 1500  # a bar off the superior axis: every azimuth sees it elsewhere
        app.state.voxlight.store.add_demo(Volume(data, (1.0, 1.0, 1.0), "CT"))
        yield c


def gif_frames(body: bytes, tmp_path) -> list[np.ndarray]:
    path = tmp_path / "turn.gif"
    path.write_bytes(body)
    inp = oiio.ImageInput.open(str(path))
    frames, k = [], 0
    while inp.seek_subimage(k, 0):
        frames.append(np.asarray(inp.read_image(format=oiio.UINT8))[..., :3])
        k += 1
    inp.close()
    return frames


def test_a_turntable_is_one_turn_of_converged_frames(client, tmp_path):
    q = {"width": 32, "height": 32, "mode": "diffuse", "azimuth": 10, "frames": 6}
    r = client.get("/volumes/demo/turntable", params=q)
    assert r.status_code == 200 and r.headers["content-type"] == "image/gif", r.text
    assert r.content[:6] == b"GIF89a" and b"NETSCAPE2.0" in r.content  # it loops
    name = r.headers["content-disposition"]
    assert name.startswith('attachment; filename="demo_diffuse_') and name.endswith('.gif"'), name
    frames = gif_frames(r.content, tmp_path)
    assert len(frames) == 6 and frames[0].shape == (32, 32, 3)
    first = client.get("/volumes/demo/render", params={"width": 32, "height": 32, "mode": "diffuse", "azimuth": 10,
                                                       "converge": True})
    assert np.abs(frames[0].astype(int) - decode_image(first.content)[..., :3]).max() <= 8  # the GIF's palette
    assert all(np.abs(frames[0].astype(int) - f).mean() > 1 for f in frames[1:]), "the others are turned"
    assert client.get("/openapi.json").json()["paths"]["/volumes/{volume_id}/turntable"]["get"]


@pytest.mark.parametrize("query,words", [({"frames": 3}, ("frames",)), ({"frames": 100}, ("frames",)),
                                         ({"width": 1024, "height": 64}, ("width",)),
                                         ({"width": 384, "height": 384, "frames": 24}, ("pixels in all",)),
                                         ({"fps": 0}, ("fps",)), ({"colour": "red"}, ("colour",))])
def test_bad_turntables_are_422(client, query, words):
    r = client.get("/volumes/demo/turntable", params={"width": 32, "height": 32, **query})
    assert r.status_code == 422, r.text
    assert all(w in str(r.json()["detail"]) for w in words), r.json()
