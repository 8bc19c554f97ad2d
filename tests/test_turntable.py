"""GET /volumes/{id}/turntable (service/routes/export.py) with the numpy stand-in renderer.

You should see: an animated GIF of `frames` converged frames, the first the view asked for, the
others turned about the superior axis; a readable file name; bad sizes and counts a 422.
"""

from __future__ import annotations

import re

import numpy as np
import OpenImageIO as oiio
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer, recording_renderer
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


def test_a_file_name_is_the_volume_mode_and_time_without_spaces():
    from voxlight.service.routes.export import file_name

    name = file_name("Stanford/UNC CThead cadaver CT; value=raw-1024", "mip", "gif")
    assert re.fullmatch(r"Stanford_UNC_CThead_cadaver_CT_value_raw-1024_mip_\d{4}-\d\d-\d\d_\d{4}\.gif", name), name
    assert file_name(" ;; ", "lao", "mp4").startswith("volume_lao_")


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


@pytest.mark.parametrize("fmt,media,magic", [("webp", "image/webp", (0, b"RIFF")), ("mp4", "video/mp4", (4, b"ftyp"))])
def test_a_turntable_as_animated_webp_or_mp4(client, tmp_path, fmt, media, magic):
    q = {"width": 33, "height": 32, "mode": "diffuse", "frames": 5, "fps": 10, "format": fmt}
    r = client.get("/volumes/demo/turntable", params=q)
    assert r.status_code == 200 and r.headers["content-type"] == media, r.text
    at, word = magic
    assert r.content[at:at + len(word)] == word
    assert r.headers["content-disposition"].endswith(f'.{fmt}"')
    path = tmp_path / f"turn.{fmt}"
    path.write_bytes(r.content)
    if fmt == "webp":
        from PIL import Image

        with Image.open(path) as im:
            assert im.n_frames == 5 and im.size == (33, 32) and im.info.get("loop") == 0
    else:
        import imageio_ffmpeg

        frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(path))
        assert frames == 5 and abs(seconds - 0.5) < 0.05, (frames, seconds)


def test_a_posted_turntable_renders_the_body_s_inline_tf(tmp_path):
    """The viewer's edited TF goes in a POST body (a query cannot carry it): every frame of the
    turn is rendered with it, converged."""
    Recording, seen = recording_renderer()
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=Recording)
    edited = {"points": [[-1000, 0, 0, 0, 0], [300, 1, 0.5, 0.2, 0.4]], "gradient_opacity": [[0, 0], [50, 1]]}
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(Volume(np.full((8, 8, 8), 100, np.int16), (1.0, 1.0, 1.0), "CT"))
        r = c.post("/volumes/demo/turntable", json={"width": 32, "height": 32, "frames": 4, "tf": edited,
                                                    "azimuth": 5, "mode": "lao"})
        assert r.status_code == 200 and r.headers["content-type"] == "image/gif", r.text
        assert len(gif_frames(r.content, tmp_path)) == 4
        turn = [q for q in seen if q.width == 32]
        assert len(turn) == 4 and all(q.converge for q in turn)
        assert [q.camera.azimuth for q in turn] == [5, 95, 185, 275]
        assert all(q.tf.points[:, 0].tolist() == [-1000, 300] and q.tf.gradient_opacity.tolist() == [[0, 0], [50, 1]]
                   for q in turn)
        bad = c.post("/volumes/demo/turntable", json={"width": 32, "height": 32, "tf": {"points": [[0, 2, 0, 0, 0]]}})
        assert bad.status_code == 422 and "outside 0..1" in bad.text, bad.text
        bad = c.post("/volumes/demo/turntable",
                     json={"width": 32, "height": 32, "tf": {**edited, "gradient_opacity": [[-5, 1]]}})
        assert bad.status_code == 422 and "magnitude -5" in bad.text, bad.text
        assert c.get("/volumes/demo/turntable", params={"format": "avi"}).status_code == 422
        paths = c.get("/openapi.json").json()["paths"]["/volumes/{volume_id}/turntable"]
        assert set(paths) == {"get", "post"}
        assert set(paths["get"]["responses"]["200"]["content"]) == {"image/gif", "image/webp", "video/mp4"}
