"""Converged illumination parts kept on disk (voxlight/illumination_store.py, gpu/illumination/persist.py)
and read back by a renderer that has never computed them (issue 24).

You should see: a converged scattering state (its three terms and its pre-lit volume) written
from idle time; a second renderer
(a restarted replica) answering its first frame converged, with the same picture and no
refinement step; a damaged file ignored (and removed) and the part computed again; the
budget removing the least recently used files; a state not used for another volume.
"""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from voxlight.camera import Camera, Light
from voxlight.demo import demo_volume
from voxlight.illumination_store import IlluminationStore
from voxlight.request import IlluminationParams, RenderRequest
from voxlight.transfer import preset

PARAMS = IlluminationParams(lao_directions=8, scatter_directions=4, shadow_size=32)


def request(**kw) -> RenderRequest:
    return RenderRequest(tf=preset("CT-Bone"), mode="scattering", width=64, height=64, seed=3,
                         camera=Camera(azimuth=30, elevation=15, fit="volume"), light=Light(-40, 30),
                         illumination=PARAMS, **kw)


def make_renderer(ctx, store_dir, budget=1 << 30):
    """A renderer with caches of its own on the session's GL context: a renderer that made its
    own context would leave it current once closed, and the next test's GL calls on the session
    context would go to a destroyed one (llvmpipe aborts the process)."""
    from voxlight.gpu.renderer import Renderer

    return Renderer(ctx=ctx, illumination_store_dir=str(store_dir), illumination_store_bytes=budget,
                    averaged_frames=2)


def converge_and_store(r, key, volume, **kw):
    (r._persist.store.root / key).mkdir(exist_ok=True)  # the volume's folder (service/store.py makes it)
    r.add_volume(key, volume)
    frame = r.render(key, request(converge=True, **kw))
    assert frame.refinement.converged
    for _ in range(200):  # idle time writes the converged parts
        if not r.refine_idle(50):
            break
    r._persist.store.flush(10)
    return frame


def stored_by_a_first_renderer(ctx, store_dir, key, volume):
    """Volume `key` converged and its state stored by a renderer that is then closed (the replica
    before its restart): its converged frame."""
    first = make_renderer(ctx, store_dir)
    try:
        return converge_and_store(first, key, volume)
    finally:
        first.close()


def stored_files(store_dir):
    return sorted(p for p in store_dir.rglob("*.npz"))


def kind(path) -> str:
    import json

    with np.load(path, allow_pickle=False) as z:
        return json.loads(bytes(z["meta"]).decode())["kind"]


@pytest.fixture(scope="module")
def volume():
    return demo_volume(48)


def test_a_restarted_renderer_answers_its_first_frame_from_the_stored_state(renderer, tmp_path, volume):
    cold = stored_by_a_first_renderer(renderer.ctx, tmp_path, "v1", volume)
    files = stored_files(tmp_path)
    # LAO, shadow, scattering, the pre-lit volume and scattering's matched exposure
    assert sorted(kind(p) for p in files) == ["gain", "lao", "prelit", "scatter", "shadow"], files
    assert {p.parent.name for p in files} == {"v1"}
    again = make_renderer(renderer.ctx, tmp_path)
    try:
        again.add_volume("v1", volume)
        first_frame = again.render("v1", request(refine_steps=0))  # no refinement step allowed
        warm = again.render("v1", request(converge=True))
        stats = again.stats()["illumination_store"]
    finally:
        again.close()
    r = first_frame.refinement
    assert r.step - r.averaged == r.total - r.frames > 0, f"the light converged without a step: {r}"
    assert stats["restored"] == 4 and stats["ignored"] == 0, stats
    np.testing.assert_array_equal(warm.rgba, cold.rgba)


def test_a_damaged_file_is_ignored_and_the_part_computed_again(renderer, tmp_path, volume):
    cold = stored_by_a_first_renderer(renderer.ctx, tmp_path, "v2", volume)
    files = [p for p in stored_files(tmp_path) if kind(p) != "gain"]
    raw = files[0].read_bytes()
    files[0].write_bytes(raw[: len(raw) // 2])  # truncated
    files[1].write_bytes(b"not a state at all")
    again = make_renderer(renderer.ctx, tmp_path)
    try:
        again.add_volume("v2", volume)
        warm = again.render("v2", request(converge=True))
        stats = again.stats()["illumination_store"]
    finally:
        again.close()
    assert stats["ignored"] == 2 and stats["restored"] == 2, stats
    assert not files[0].exists() and not files[1].exists(), "a damaged file is removed"
    assert warm.refinement.converged
    np.testing.assert_array_equal(warm.rgba, cold.rgba)


def test_a_state_is_not_used_for_another_volume_under_the_same_id(renderer, tmp_path, volume):
    stored_by_a_first_renderer(renderer.ctx, tmp_path, "v3", volume)
    other = demo_volume(40)
    again = make_renderer(renderer.ctx, tmp_path)
    try:
        again.add_volume("v3", other)
        frame = again.render("v3", request(refine_steps=1))
        assert not frame.refinement.converged
        assert again.stats()["illumination_store"]["restored"] == 0
    finally:
        again.close()


def test_the_budget_removes_the_least_recently_used_parts(tmp_path):
    store = IlluminationStore(tmp_path, budget_bytes=1 << 20)
    payload = {"light": np.random.default_rng(1).integers(0, 65535, 600, dtype=np.uint16)}
    paths = [store.path("v", f"part {i}") for i in range(3)]
    paths[0].parent.mkdir()
    for i, p in enumerate(paths):
        store.write(p, {"key": f"part {i}"}, payload)
        os.utime(p, (time.time() - 100 + i, time.time() - 100 + i))
    size = paths[0].stat().st_size
    assert 1200 < size < 1990, size  # two fit, three do not
    store.budget_bytes = 4000
    store.enforce_budget()
    assert [p.exists() for p in paths] == [False, True, True]
    assert store.load(paths[1], {"key": "part 1"}) is not None  # read: now the most recent
    store.write(paths[0], {"key": "part 0"}, payload)
    assert [p.exists() for p in paths] == [True, True, False]
    assert store.load(paths[1], {"key": "another part"}) is None and not paths[1].exists()
    paths[0].parent.rename(tmp_path / "deleted")
    store.write(paths[2], {"key": "part 2"}, payload)  # its volume was deleted: nothing is written
    assert not paths[2].parent.exists() and store.counts["dropped"] == 1


# --- the service: a restart answers from the stored state ---------------------------------------

FRAME = {"mode": "scattering", "preset": "CT-Bone", "width": 64, "height": 64, "azimuth": 30, "shadow_size": 32}


def _timing(response, stage: str) -> float:
    for item in response.headers["server-timing"].split(","):
        name, _, dur = item.strip().partition(";dur=")
        if name == stage:
            return float(dur)
    raise AssertionError(response.headers["server-timing"])


def _pixels(body: bytes, tmp) -> np.ndarray:
    from voxlight.encode import read_image

    f = tmp / f"f{time.monotonic_ns()}.png"
    f.write_bytes(body)
    return read_image(str(f))


def _phantom_upload(tmp) -> bytes:
    import nibabel as nib

    x, y, z = np.meshgrid(*(np.linspace(-1, 1, 40),) * 3, indexing="ij")
    a = np.full(x.shape, -1000, np.int16)
    a[x * x + y * y + z * z < 0.6] = 300
    a[(x - 0.2) ** 2 + y * y + (z + 0.1) ** 2 < 0.1] = 1500
    path = tmp / "ball.nii.gz"
    nib.save(nib.Nifti1Image(a, np.diag([1.5, 1.5, 1.5, 1.0])), str(path))
    return path.read_bytes()


@pytest.mark.http
def test_a_restarted_service_answers_its_first_frame_from_the_stored_state(tmp_path):
    import httpx

    from service_process import ServiceProcess

    data = tmp_path / "data"
    settings = dict(averaged_frames=1, render_process="true")  # a converged frame is one pass

    def server():
        return ServiceProcess(data, tmp_path / "server.log", **settings)

    with server() as s, httpx.Client(base_url=s.url, timeout=120) as c:
        vid = c.post("/volumes", files={"file": ("ball.nii.gz", _phantom_upload(tmp_path))}).json()["id"]
        cold = c.get(f"/volumes/{vid}/render", params={**FRAME, "converge": "true"})
        assert cold.status_code == 200 and cold.headers["x-converged"] == "true"
        folder = data / ".illumination" / vid
        deadline = time.monotonic() + 60
        while len(list(folder.glob("*.npz"))) < 5 and time.monotonic() < deadline:  # idle time writes them
            time.sleep(0.2)
        assert len(list(folder.glob("*.npz"))) == 5, list(folder.iterdir()) if folder.exists() else None

    with server() as s, httpx.Client(base_url=s.url, timeout=120) as c:
        warm = c.get(f"/volumes/{vid}/render", params={**FRAME, "steps": 0})  # no refinement step allowed
        assert warm.status_code == 200
        assert warm.headers["x-converged"] == "true", dict(warm.headers)
        assert warm.headers["x-refinement-step"] == cold.headers["x-refinement-step"]
        np.testing.assert_array_equal(_pixels(warm.content, tmp_path), _pixels(cold.content, tmp_path))
        assert c.get("/stats").json()["renderer"]["illumination_store"]["restored"] == 4
        # what is left of the illumination stage: the layout and the shaders a first frame compiles
        assert _timing(warm, "illumination") < 0.5 * _timing(cold, "illumination"), \
            (warm.headers["server-timing"], cold.headers["server-timing"])

    for f in folder.glob("*.npz"):  # damaged on disk: ignored, computed again, never a 500
        f.write_bytes(f.read_bytes()[:100])
    with server() as s, httpx.Client(base_url=s.url, timeout=120) as c:
        first = c.get(f"/volumes/{vid}/render", params={**FRAME, "steps": 0})
        assert first.status_code == 200 and first.headers["x-converged"] == "false"
        again = c.get(f"/volumes/{vid}/render", params={**FRAME, "converge": "true"})
        assert again.status_code == 200 and again.headers["x-converged"] == "true"
        np.testing.assert_array_equal(_pixels(again.content, tmp_path), _pixels(cold.content, tmp_path))
        assert c.delete(f"/volumes/{vid}").status_code == 204
        assert not folder.exists(), "a delete removes the volume's stored states"
