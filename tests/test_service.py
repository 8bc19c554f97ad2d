"""HTTP tests against a real uvicorn server (a subprocess on 127.0.0.1) and the real renderer.

You should see: uploads of every format answered 201 and rendered, frames
refining until `X-Converged: true`, camera changes keeping the refinement,
light changes restarting it (and a return being a cache hit), 503 + Retry-After
under a flood, a JSON 4xx naming the problem for every bad input, the API key
enforced when set, and uploads surviving a restart.
"""

from __future__ import annotations

import asyncio
import gzip
import importlib.util
import json
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight import __version__
from voxlight.config import RendererConfig

pytestmark = pytest.mark.http

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SMALL = {"width": 32, "height": 32}
ILLUMINATION = importlib.util.find_spec("voxlight.gpu.illumination.cache") is not None
needs_illumination = pytest.mark.skipif(not ILLUMINATION, reason="the illumination passes are not in this tree yet")


class Server(ServiceProcess):
    """The real server, with access logs (the tests read them) and ready once it answers."""

    ready_path = "/healthz"
    log_level = "info"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("service")
    s = Server(d / "data", d / "server.log", idle_refine="false", max_upload_bytes=8 << 20,
               max_voxels=8_000_000).start()
    yield s
    s.stop()


def refinement(resp: httpx.Response) -> tuple[int, int, bool]:
    h = resp.headers
    return int(h["x-refinement-step"]), int(h["x-refinement-total"]), h["x-converged"] == "true"


def assert_problem(resp: httpx.Response, status: int, *words: str) -> None:
    assert resp.status_code == status, (resp.status_code, resp.text)
    assert resp.headers["content-type"].startswith("application/json")
    detail = resp.json()["detail"]
    assert isinstance(detail, str) and detail
    for w in words:
        assert w.lower() in detail.lower(), detail


# --------------------------------------------------------------------------- volume files
def _phantom(shape=(20, 24, 28)) -> np.ndarray:
    """[x, y, z] int16 'HU': air with a dense ball and a brighter core."""
    x, y, z = np.meshgrid(*(np.linspace(-1, 1, n) for n in shape), indexing="ij")
    r = np.sqrt(x * x + y * y + z * z)
    a = np.full(shape, -1000, np.int16)
    a[r < 0.8] = 300
    a[r < 0.3] = 1500
    return a


def make_files(tmp: Path) -> dict[str, Path]:
    import nibabel as nib
    import nrrd
    import SimpleITK as sitk

    a = _phantom()
    out: dict[str, Path] = {}
    img = nib.Nifti1Image(a, np.diag([1.5, 1.2, 1.0, 1.0]))
    out["nii"] = tmp / "ball.nii"
    nib.save(img, out["nii"])
    out["nii.gz"] = tmp / "ball.nii.gz"
    nib.save(img, out["nii.gz"])
    out["nrrd"] = tmp / "ball.nrrd"
    nrrd.write(str(out["nrrd"]), a, {"space": "left-posterior-superior",
                                      "space directions": np.diag([1.0, 1.0, 2.0]), "space origin": [0, 0, 0]})
    nhdr_dir = tmp / "nhdr"
    nhdr_dir.mkdir()
    nrrd.write(str(nhdr_dir / "ball.nhdr"), a, {"space": "left-posterior-superior",
                                                 "space directions": np.diag([1.0, 1.0, 1.0])},
               detached_header=True)
    out["nhdr.zip"] = _zip(tmp / "nhdr.zip", nhdr_dir)
    im = sitk.GetImageFromArray(np.ascontiguousarray(a.transpose(2, 1, 0)))  # sitk wants [z, y, x]
    im.SetSpacing((1.0, 1.0, 1.5))
    out["mha"] = tmp / "ball.mha"
    sitk.WriteImage(im, str(out["mha"]))
    mhd_dir = tmp / "mhd"
    mhd_dir.mkdir()
    sitk.WriteImage(im, str(mhd_dir / "ball.mhd"))
    out["mhd.zip"] = _zip(tmp / "mhd.zip", mhd_dir)
    raw_dir = tmp / "raw"
    raw_dir.mkdir()
    a.transpose(2, 1, 0).astype("<i2").tofile(raw_dir / "ball.raw")
    (raw_dir / "ball.json").write_text(json.dumps({
        "data_file": "ball.raw", "dims_xyz": list(a.shape), "dtype": "int16", "endianness": "little",
        "spacing_mm": [1, 1, 1], "modality": "CT"}))
    out["raw.zip"] = _zip(tmp / "raw.zip", raw_dir)
    dcm_dir = tmp / "dicom"
    _dicom_series(dcm_dir, a)
    out["dicom.zip"] = _zip(tmp / "dicom.zip", dcm_dir)
    return out


def _zip(path: Path, folder: Path) -> Path:
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(folder.rglob("*")):
            zf.write(f, f.relative_to(folder).as_posix())
    return path


def _dicom_series(folder: Path, a: np.ndarray) -> None:
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, generate_uid

    folder.mkdir()
    series, study = generate_uid(), generate_uid()
    for k in range(a.shape[2]):
        meta = FileMetaDataset()
        meta.MediaStorageSOPClassUID = CTImageStorage
        meta.MediaStorageSOPInstanceUID = generate_uid()
        meta.TransferSyntaxUID = ExplicitVRLittleEndian
        ds = FileDataset(str(folder / f"s{k:03d}.dcm"), {}, file_meta=meta, preamble=b"\0" * 128)
        ds.SOPClassUID, ds.SOPInstanceUID = CTImageStorage, meta.MediaStorageSOPInstanceUID
        ds.Modality, ds.StudyInstanceUID, ds.SeriesInstanceUID = "CT", study, series
        ds.PatientName = "Doe^Jane"  # must never reach a log line
        ds.InstanceNumber = k + 1
        ds.ImagePositionPatient = [0.0, 0.0, 2.0 * k]
        ds.ImageOrientationPatient = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        ds.PixelSpacing = [1.0, 1.0]
        ds.SliceThickness = 2.0
        ds.Rows, ds.Columns = a.shape[1], a.shape[0]
        ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
        ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
        ds.RescaleSlope, ds.RescaleIntercept = 1.0, -1024.0
        ds.PixelData = (a[:, :, k].T.astype(np.int32) + 1024).astype(np.uint16).tobytes()
        ds.save_as(str(folder / f"s{k:03d}.dcm"), enforce_file_format=True)


def upload(client: httpx.Client, path: Path, name: str | None = None) -> httpx.Response:
    with open(path, "rb") as f:
        return client.post("/volumes", files={"file": (name or path.name, f)})


# --------------------------------------------------------------------------- tests
def test_demo_listed_and_renders(client):
    vols = client.get("/volumes").json()
    assert any(v["id"] == "demo" for v in vols)
    demo = client.get("/volumes/demo").json()
    assert demo["modality"] == "CT" and len(demo["shape"]) == 3
    r = client.get("/volumes/demo/render", params={**SMALL, "mode": "diffuse"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    step, total, conv = refinement(r)
    assert 1 <= step <= total and conv == (step == total), "a frame of diffuse is one of its averaged passes"
    timing = r.headers["server-timing"]
    for stage in ("queue", "illumination", "raycast", "encode"):
        assert f"{stage};dur=" in timing


def _pixels(png: bytes, tmp_path: Path) -> np.ndarray:
    from voxlight.encode import read_image

    f = tmp_path / "frame.png"
    f.write_bytes(png)
    return read_image(str(f)).astype(int)


def test_png_frames_say_what_they_show_and_render_again(client, tmp_path):
    """Every PNG frame carries its parameters as text chunks (voxlight/metadata.py); their
    voxlight:request is a POST body that renders the same picture."""
    from voxlight import metadata
    from voxlight.encode import read_text

    p = {"width": 48, "height": 40, "mode": "diffuse", "preset": "CT-Bone", "azimuth": 40, "elevation": 10,
         "zoom": 1.3, "light_azimuth": -20, "tf_shift": 150, "tf_scale": 0.8, "clip_min": "0,0,0.2",
         "converge": True}  # converged: a repeat renders the same picture (else it adds an averaged pass)
    r = client.get("/volumes/demo/render", params=p)
    assert r.status_code == 200, r.text
    (tmp_path / "frame.png").write_bytes(r.content)
    meta = metadata.parse(read_text(str(tmp_path / "frame.png")))
    assert meta["volume"] == {"id": "demo", "name": "demo"}
    assert (meta["mode"], meta["preset"]) == ("diffuse", "CT-Bone")
    assert meta["camera"] == {"azimuth": 40, "elevation": 10, "zoom": 1.3, "pan_x": 0, "pan_y": 0,
                              "projection": "perspective", "fit": "visible"}
    assert meta["light"] == {"light_azimuth": -20, "light_elevation": 35}  # the front ends' default elevation
    assert meta["window"] == {"tf_shift": 150, "tf_scale": 0.8}
    assert meta["crop"] == {"clip_min": [0, 0, 0.2], "clip_max": [1, 1, 1]}
    total = int(r.headers["x-refinement-total"])  # diffuse: its averaged passes alone
    assert meta["refinement"] == {"step": total, "total": total, "converged": True} and total >= 1
    again = client.post("/volumes/demo/render", json=meta["request"])
    assert again.status_code == 200, again.text
    assert np.array_equal(_pixels(again.content, tmp_path), _pixels(r.content, tmp_path))
    # a drag frame (JPEG) carries none
    assert b"voxlight:" not in client.get("/volumes/demo/render", params={**p, "format": "jpeg"}).content


def test_histogram_of_a_volume(client):
    demo = client.get("/volumes/demo").json()
    h = client.get("/volumes/demo/histogram", params={"bins": 64}).json()
    assert h["range"] == demo["range"] and h["bins"] == len(h["counts"]) == 64
    assert sum(h["counts"]) == np.prod(demo["shape"])
    assert client.get("/volumes/demo/histogram").json()["bins"] == 256
    assert_problem(client.get("/volumes/demo/histogram", params={"bins": 4}), 422, "bins")
    assert_problem(client.get("/volumes/nope/histogram"), 404, "nope")


def test_the_crop_box_hides_what_it_cuts_away(client, tmp_path):
    """Anterior view, superior up: keeping z in 0..0.5 (the inferior half) leaves the top of
    the picture empty; the GET query takes the box as x,y,z."""
    p = {"width": 64, "height": 64, "mode": "diffuse", "zoom": 1.0}
    whole = _pixels(client.get("/volumes/demo/render", params=p).content, tmp_path)[..., :3]
    cut = _pixels(client.get("/volumes/demo/render", params={**p, "clip_max": "1,1,0.5"}).content, tmp_path)[..., :3]
    top, bottom = slice(0, 24), slice(40, 64)
    assert whole[top].mean() > 5 and cut[top].max() == 0, "the superior half is cut away"
    assert np.abs(whole[bottom] - cut[bottom]).mean() < 0.25 * whole[bottom].mean()
    assert_problem(client.get("/volumes/demo/render", params={**p, "clip_min": "0,0,0.9", "clip_max": "1,1,0.1"}),
                   422, "clip_min", "below clip_max")
    assert_problem(client.get("/volumes/demo/render", params={**p, "clip_max": "1,1"}), 422, "clip_max")


def decoded(resp: httpx.Response, tmp_path: Path) -> np.ndarray:
    from voxlight.encode import read_image

    path = tmp_path / f"frame-{time.monotonic_ns()}.png"
    path.write_bytes(resp.content)
    return read_image(str(path)).astype(np.float64)


def test_exposure_and_fit_parameters(client, tmp_path):
    """exposure multiplies the rendered light; fit=volume frames the whole volume box (the
    head smaller), the default frames what the transfer function shows."""
    p = {"width": 64, "height": 64, "mode": "lao_diffuse", "converge": True}
    base = decoded(client.get("/volumes/demo/render", params=p), tmp_path)
    dim = decoded(client.get("/volumes/demo/render", params={**p, "exposure": 0.5}), tmp_path)
    post = client.post("/volumes/demo/render", json={**p, "exposure": 0.5})
    assert post.status_code == 200
    assert np.array_equal(decoded(post, tmp_path), dim)
    covered = base[..., :3].max(axis=2) > 40
    assert covered.sum() > 200
    assert dim[..., :3][covered].mean() < 0.65 * base[..., :3][covered].mean()
    whole = decoded(client.get("/volumes/demo/render", params={**p, "fit": "volume"}), tmp_path)
    assert (whole[..., :3].max(axis=2) > 40).sum() < 0.85 * covered.sum(), "fit=volume shows the head smaller"
    assert_problem(client.get("/volumes/demo/render", params={**p, "exposure": 0}), 422, "exposure")
    assert_problem(client.get("/volumes/demo/render", params={**p, "exposure": "inf"}), 422, "exposure")
    assert_problem(client.get("/volumes/demo/render", params={**p, "fit": "tight"}), 422, "fit")


@pytest.mark.parametrize("fmt,magic", [("jpeg", b"\xff\xd8"), ("webp", b"RIFF")])
def test_lossy_formats(client, fmt, magic):
    r = client.get("/volumes/demo/render", params={**SMALL, "format": fmt, "quality": 60})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == f"image/{fmt}" and r.content.startswith(magic)


def test_upload_every_format_and_render(client, server, tmp_path):
    files = make_files(tmp_path)
    ids = []
    for kind, path in files.items():
        r = upload(client, path)
        assert r.status_code == 201, (kind, r.text)
        rec = r.json()
        assert rec["shape"] == [20, 24, 28] and rec["id"], (kind, rec)
        assert client.get(f"/volumes/{rec['id']}").json()["shape"] == rec["shape"]
        img = client.get(f"/volumes/{rec['id']}/render", params={**SMALL, "mode": "diffuse"})
        assert img.status_code == 200, (kind, img.text)
        ids.append(rec["id"])
        assert (server.data_dir / rec["id"] / "meta.json").is_file()
    assert rec["modality"] == "CT"  # the DICOM series
    listed = {v["id"] for v in client.get("/volumes").json()}
    assert set(ids) <= listed
    # logs carry no patient data and no file names
    log = server.log_path.read_text(errors="replace")
    assert "Doe" not in log and "ball" not in log
    # delete removes from the list, the disk and the renderer
    victim = ids[0]
    assert client.delete(f"/volumes/{victim}").status_code == 204
    assert not (server.data_dir / victim).exists()
    assert_problem(client.get(f"/volumes/{victim}/render"), 404, victim)
    assert_problem(client.delete(f"/volumes/{victim}"), 404)


@pytest.mark.skipif(not (SHARED_DATA / "ct_head_cthead" / "cthead.nii.gz").is_file(),
                    reason="shared/data not present")
def test_upload_real_ct_head(client):
    r = upload(client, SHARED_DATA / "ct_head_cthead" / "cthead.nii.gz")
    assert r.status_code == 201, r.text
    assert r.json()["shape"] == [256, 256, 113]
    img = client.get(f"/volumes/{r.json()['id']}/render", params={"width": 64, "height": 64, "preset": "CT-Bone"})
    assert img.status_code == 200


def test_bad_requests_answer_json_4xx(client, tmp_path):
    p = {**SMALL}
    assert_problem(client.get("/volumes/nope/render", params=p), 404, "nope")
    assert_problem(client.get("/volumes/nope"), 404, "nope")
    assert_problem(client.get("/volumes/demo/render", params={**p, "width": 5000}), 422, "width")
    assert_problem(client.get("/volumes/demo/render", params={**p, "height": 8}), 422, "height")
    assert_problem(client.get("/volumes/demo/render", params={**p, "zoom": 0}), 422, "zoom")
    assert_problem(client.get("/volumes/demo/render", params={**p, "azimuth": "nan"}), 422, "azimuth")
    assert_problem(client.get("/volumes/demo/render", params={**p, "light_elevation": "inf"}), 422,
                   "light_elevation")
    assert_problem(client.get("/volumes/demo/render", params={**p, "quality": 0}), 422, "quality")
    assert_problem(client.get("/volumes/demo/render", params={**p, "format": "gif"}), 422, "format")
    assert_problem(client.get("/volumes/demo/render", params={**p, "mode": "xray"}), 422, "mode")
    assert_problem(client.get("/volumes/demo/render", params={**p, "widht": 40}), 422, "widht")
    assert_problem(client.get("/volumes/demo/render", params={**p, "preset": "CT-Nope"}), 422, "preset")
    assert_problem(client.get("/volumes/demo/render", params={**p, "shadow_size": 1000}), 422, "shadow_size")
    assert_problem(client.get("/volumes/demo/render", params={**p, "background": "red"}), 422, "background")
    assert_problem(client.post("/volumes/demo/render", json={**p, "tf": {"points": [[0, 1, 1]]}}), 422,
                   "transfer function")
    assert_problem(client.post("/volumes/demo/render", json={**p, "tf": {"pts": []}}), 422, "transfer function")
    assert_problem(client.post("/volumes/demo/render", content=b"{not json",
                               headers={"content-type": "application/json"}), 422)
    assert_problem(client.post("/volumes/demo/render", json={**p, "clip_min": [0, 0, 2]}), 422, "clip")
    # uploads
    (tmp_path / "notes.txt").write_text("hello")
    assert_problem(upload(client, tmp_path / "notes.txt"), 415, ".txt")
    (tmp_path / "x.nhdr").write_text("NRRD0004\n")
    assert_problem(upload(client, tmp_path / "x.nhdr"), 415, "zip")
    (tmp_path / "junk.nii.gz").write_bytes(gzip.compress(b"this is not nifti" * 10))
    assert_problem(upload(client, tmp_path / "junk.nii.gz"), 400, "nifti")
    (tmp_path / "junk.zip").write_bytes(b"PK\x03\x04 not really")
    assert_problem(upload(client, tmp_path / "junk.zip"), 400, "zip")
    big = tmp_path / "big.nii"
    big.write_bytes(b"\0" * (9 << 20))
    assert_problem(upload(client, big), 413, "limit")
    import nibabel as nib
    many = tmp_path / "many.nii.gz"
    nib.save(nib.Nifti1Image(np.zeros((220, 220, 200), np.int16), np.eye(4)), many)
    assert_problem(upload(client, many), 413, "voxels")
    assert_problem(client.post("/volumes", files={"other": ("a.nii", b"x")}), 422, "file")
    assert_problem(client.post("/volumes", content=b"x", headers={"content-type": "application/octet-stream"}),
                   415, "multipart")
    assert_problem(client.delete("/volumes/demo"), 409, "demo")
    # the service is still fine
    assert client.get("/volumes/demo/render", params=p).status_code == 200


def test_service_routes(client, server):
    presets = client.get("/presets").json()
    names = {p["name"] for p in presets}
    assert "CT-Bone" in names and "MR-Default" in names
    assert client.get("/presets/ct-bone").json()["points"]
    health = client.get("/healthz")
    replica = f"127.0.0.1:{client.base_url.port}"
    assert health.json() == {"status": "ok", "replica": replica, "pid": server.proc.pid, "version": __version__}
    assert health.headers["x-voxlight-replica"] == replica
    from voxlight.modes import MODE_NAMES
    assert [m["name"] for m in client.get("/modes").json()] == list(MODE_NAMES)
    from voxlight.io import formats
    assert client.get("/formats").json() == formats.describe()
    upload_doc = client.get("/openapi.json").json()["paths"]["/volumes"]["post"]["requestBody"]
    assert formats.summary() in json.dumps(upload_doc)
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    client.get("/volumes/demo/render", params=SMALL)
    m = client.get("/metrics")
    assert m.status_code == 200 and m.headers["content-type"].startswith("text/plain")
    for name in ("voxlight_stage_seconds_bucket", 'stage="raycast"', 'stage="encode"', "voxlight_queue_depth",
                 "voxlight_illumination_cache", "voxlight_gpu_bytes"):
        assert name in m.text, name
    assert client.get("/stats").json()["renderer"]["gpu_bytes"] > 0
    assert "/volumes/{volume_id}/render" in client.get("/openapi.json").json()["paths"]
    assert client.get("/docs").status_code == 200
    page = client.get("/")
    assert page.status_code == 200 and "viewer.js" in page.text
    assert client.get("/static/viewer.js").status_code == 200
    assert client.get("/static/../app.py").status_code == 404


def test_stream_ends_with_a_converged_frame(client):
    with client.stream("GET", "/volumes/demo/stream", params={**SMALL, "mode": "diffuse"}) as r:
        assert r.status_code == 200
        assert r.headers["content-type"].startswith("multipart/x-mixed-replace")
        body = r.read()
    parts = [p for p in body.split(b"--voxlightframe") if b"Content-Type: image/png" in p]
    assert len(parts) >= 1 and b"X-Converged: true" in parts[-1]


@needs_illumination
def test_refines_until_converged_and_stream(client):
    # enough directions that one frame's refinement budget (250 ms) cannot do them all on a quiet
    # machine either (8 could: the test then saw a single converged frame); on a loaded one a
    # direction can take the whole budget, and the averaged passes add a frame each
    p = {**SMALL, "mode": "lao", "lao_directions": 48, "lao_radius_mm": 11.0, "session": "refine"}
    steps, conv = [], False
    for _ in range(160):
        r = client.get("/volumes/demo/render", params=p)
        assert r.status_code == 200, r.text
        step, total, conv = refinement(r)
        steps.append(step)
        if conv:
            break
    assert conv, steps
    assert steps == sorted(steps) and steps[-1] > steps[0] and steps[-1] >= total > 0
    # a converged state stays converged
    assert refinement(client.get("/volumes/demo/render", params=p))[2]
    # the stream of a fresh state pushes several frames and ends converged (enough
    # directions that one frame's refinement budget cannot converge them all)
    q = {**p, "lao_radius_mm": 12.0, "lao_directions": 256, "session": "stream"}
    with client.stream("GET", "/volumes/demo/stream", params=q) as r:
        body = r.read()
    parts = [x for x in body.split(b"--voxlightframe") if b"Content-Type: image/png" in x]
    assert len(parts) >= 2 and b"X-Converged: true" in parts[-1] and b"X-Converged: false" in parts[0]


@needs_illumination
def test_camera_change_keeps_illumination(client):
    p = {**SMALL, "mode": "lao", "lao_directions": 16, "lao_radius_mm": 13.0}
    s1 = refinement(client.get("/volumes/demo/render", params=p))
    s2 = refinement(client.get("/volumes/demo/render", params=p))
    s3 = refinement(client.get("/volumes/demo/render", params={**p, "azimuth": 70, "elevation": 20, "zoom": 1.5}))
    light_total = s1[1] - RendererConfig().averaged_frames  # the illumination's part (a new view's average
    light = [min(s[0], light_total) for s in (s1, s2, s3)]  # starts again)
    assert s1[0] < s2[0] and light[1] <= light[2], (s1, s2, s3)  # the orbit did not reset the illumination


@needs_illumination
def test_light_change_restarts_scattering_and_return_is_a_cache_hit(client):
    # one LAO direction: the light-independent LAO is done with the first step, so the progress
    # after a light change is the light's own (shadow volume, scattering directions) starting again
    p = {**SMALL, "mode": "scattering", "scatter_directions": 8, "shadow_size": 32, "lao_directions": 1,
         "light_azimuth": 30, "light_elevation": 20}
    a = [refinement(client.get("/volumes/demo/render", params=p)) for _ in range(3)]
    assert a[0][0] < a[-1][0]
    b = refinement(client.get("/volumes/demo/render", params={**p, "light_azimuth": 120}))
    assert b[0] < a[-1][0], (a, b)  # a new light starts again
    hits = client.get("/stats").json()["renderer"]["cache"].get("hits", 0)
    back = refinement(client.get("/volumes/demo/render", params=p))
    assert back[0] >= a[-1][0], (a, back)  # the earlier light's state was kept
    assert client.get("/stats").json()["renderer"]["cache"].get("hits", 0) > hits


def test_websocket_frames(server):
    import websockets.sync.client as wsc

    with wsc.connect(server.url.replace("http", "ws") + "/volumes/demo/ws") as ws:
        assert ws.response.headers["X-Voxlight-Replica"] == f"127.0.0.1:{server.port}"  # the handshake too
        ws.send(json.dumps({**SMALL, "mode": "diffuse", "format": "jpeg", "interactive": True, "seq": 1}))
        status = json.loads(ws.recv(timeout=60))
        assert status["type"] == "frame" and status["seq"] == 1 and status["interactive"] is True
        assert ws.recv(timeout=60)[:2] == b"\xff\xd8"
        ws.send(json.dumps({"width": 5000}))
        err = json.loads(ws.recv(timeout=60))
        assert err["type"] == "error" and "width" in err["detail"]
        ws.send(json.dumps({**SMALL, "mode": "diffuse", "seq": 2}))
        steps = []
        while not steps or not status["converged"]:  # a still's frames follow until its average is done
            status = json.loads(ws.recv(timeout=60))
            assert status["seq"] == 2 and ws.recv(timeout=60)[:4] == b"\x89PNG"
            steps.append(status["step"])
            assert len(steps) <= status["total"]
        assert steps == list(range(steps[0], status["total"] + 1)), steps


def test_flooded_queue_answers_503_at_once(tmp_path):
    s = Server(tmp_path / "data", tmp_path / "server.log", queue_size=1, idle_refine="false").start()
    try:
        async def flood():
            async with httpx.AsyncClient(base_url=s.url, timeout=120) as c:
                reqs = [c.get("/volumes/demo/render",
                              params={"width": 384, "height": 384, "mode": "diffuse", "azimuth": i})
                        for i in range(12)]
                t0 = time.perf_counter()
                return await asyncio.gather(*reqs), time.perf_counter() - t0

        answers, _ = asyncio.run(flood())
        codes = [r.status_code for r in answers]
        assert 503 in codes and 200 in codes, codes
        rejected = next(r for r in answers if r.status_code == 503)
        assert rejected.headers["retry-after"] and "queue" in rejected.json()["detail"]

        async def sessions():
            async with httpx.AsyncClient(base_url=s.url, timeout=120) as c:
                # The blocker keeps the render thread busy while the two frames of
                # session v1 queue up; the newer is sent only once the server has
                # queued the older (the render thread holds the GIL during GL
                # calls, so arrival order alone would be a race).
                blocker = asyncio.create_task(c.get("/volumes/demo/render", params={
                    "width": 1024, "height": 1024, "mode": "diffuse", "samples_per_voxel": 2}))
                await asyncio.sleep(0.1)
                older = asyncio.create_task(c.get("/volumes/demo/render", params={**SMALL, "session": "v1"}))
                for _ in range(200):
                    if (await c.get("/stats")).json()["queue_depth"] >= 1:
                        break
                    await asyncio.sleep(0.01)
                newer = asyncio.create_task(
                    c.get("/volumes/demo/render", params={**SMALL, "session": "v1", "azimuth": 10}))
                return await blocker, await older, await newer

        blocker, older, newer = asyncio.run(sessions())
        assert blocker.status_code == 200 and newer.status_code == 200
        assert older.status_code == 409 and "superseded" in older.json()["detail"]
    finally:
        s.stop()


def test_api_key_and_cors(tmp_path):
    s = Server(tmp_path / "data", tmp_path / "server.log", api_key="s3cret", idle_refine="false",
               cors_origins="http://viewer.example", replica_header="false").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            assert c.get("/healthz").status_code == 200
            assert c.get("/readyz").status_code == 200  # probes carry no key
            assert "x-voxlight-replica" not in c.get("/healthz").headers  # turned off
            assert_problem(c.get("/volumes"), 401, "api key")
            assert_problem(c.get("/volumes", headers={"Authorization": "Bearer wrong"}), 401)
            assert_problem(c.get("/metrics"), 401)
            assert c.get("/").status_code == 200  # the page holds no data; it signs in itself
            assert c.get("/session").json() == {"key_required": True, "signed_in": False, "expires": None}
            ok = {"Authorization": "Bearer s3cret"}
            assert c.get("/volumes", headers=ok).status_code == 200
            r = c.get("/volumes/demo/render", params={**SMALL, "api_key": "s3cret"})
            assert r.status_code == 200
            # an old link with the key: exchanged for the session cookie, the key out of the address
            page = c.get("/", params={"api_key": "s3cret", "mode": "lao"})
            assert page.status_code == 303 and page.headers["location"] == "./?mode=lao"
            assert "voxlight_session=" in page.headers["set-cookie"] and "s3cret" not in page.headers["set-cookie"]
            pre = c.options("/volumes", headers={"Origin": "http://viewer.example",
                                                 "Access-Control-Request-Method": "GET",
                                                 "Access-Control-Request-Headers": "authorization"})
            assert pre.headers.get("access-control-allow-origin") == "http://viewer.example"
            r = c.get("/volumes", headers={**ok, "Origin": "http://evil.example"})
            assert "access-control-allow-origin" not in r.headers
        import websockets.sync.client as wsc
        from websockets.exceptions import ConnectionClosed, InvalidStatus

        with pytest.raises((ConnectionClosed, InvalidStatus)):
            with wsc.connect(s.url.replace("http", "ws") + "/volumes/demo/ws") as ws:
                ws.send(json.dumps(SMALL))
                ws.recv(timeout=30)
        with wsc.connect(s.url.replace("http", "ws") + "/volumes/demo/ws?api_key=s3cret") as ws:
            ws.send(json.dumps({**SMALL, "mode": "diffuse"}))
            assert json.loads(ws.recv(timeout=60))["type"] == "frame"
        assert "s3cret" not in s.log_path.read_text(errors="replace")
    finally:
        s.stop()


def test_browser_sessions_without_the_key_in_urls(tmp_path):
    """POST /session exchanges the key once for an HttpOnly, SameSite=Strict cookie with a
    lifetime; the cookie opens the API and the WebSocket from the service's own origin only."""
    s = Server(tmp_path / "data", tmp_path / "server.log", api_key="s3cret", idle_refine="false",
               session_lifetime_s=600).start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            t0 = time.monotonic()
            assert_problem(c.post("/session", json={"api_key": "wrong"}), 401, "wrong api key")
            assert time.monotonic() - t0 >= 0.4, "a wrong key is answered slowly (guessing)"
            assert "voxlight_session" not in c.cookies
            r = c.post("/session", json={"api_key": "s3cret"})
            assert r.status_code == 200 and abs(r.json()["expires"] - (time.time() + 600)) < 30
            cookie = r.headers["set-cookie"].lower()
            for flag in ("httponly", "samesite=strict", "max-age=600", "path=/"):
                assert flag in cookie, cookie
            assert "s3cret" not in cookie
            assert c.get("/session").json()["signed_in"] is True
            assert c.get("/volumes").status_code == 200  # the cookie alone
            own = {"Origin": s.url}
            assert c.post("/volumes/demo/render", json={**SMALL, "mode": "diffuse"}, headers=own).status_code == 200
            # another site cannot use the signed-in browser for what changes something
            evil = {"Origin": "http://evil.example"}
            assert_problem(c.post("/volumes/demo/render", json=SMALL, headers=evil), 403, "another site")
            assert_problem(c.delete("/volumes/nope", headers=evil), 403)
            assert c.get("/volumes", headers=evil).status_code == 200  # reading is not (CORS decides)
            token = c.cookies["voxlight_session"]
            expiry, session_id, mac = token.split(".")
            forged = f"{int(expiry) + 3600}.{session_id}.{mac}"
            assert_problem(httpx.get(s.url + "/volumes", cookies={"voxlight_session": forged}), 401)
            assert_problem(httpx.get(s.url + "/volumes", cookies={"voxlight_session": "1.ab"}), 401)
            # the form post of a browser without JavaScript works too
            form = httpx.post(s.url + "/session", data={"api_key": "s3cret"})
            assert form.status_code == 200 and "voxlight_session=" in form.headers["set-cookie"]
            assert c.delete("/session").status_code == 204
            assert "voxlight_session" not in c.cookies
            assert_problem(c.get("/volumes"), 401)
            assert_problem(httpx.get(s.url + "/volumes", cookies={"voxlight_session": token}), 401)  # revoked
            token = form.cookies["voxlight_session"]  # the form's session is still signed in
        import websockets.sync.client as wsc
        from websockets.exceptions import ConnectionClosed, InvalidStatus

        url = s.url.replace("http", "ws") + "/volumes/demo/ws"
        cookie = {"Cookie": f"voxlight_session={token}"}
        with wsc.connect(url, additional_headers={**cookie, "Origin": s.url}) as ws:
            ws.send(json.dumps({**SMALL, "mode": "diffuse"}))
            assert json.loads(ws.recv(timeout=60))["type"] == "frame"
        with pytest.raises((ConnectionClosed, InvalidStatus)):
            with wsc.connect(url, additional_headers={**cookie, "Origin": "http://evil.example"}) as ws:
                ws.send(json.dumps(SMALL))
                ws.recv(timeout=30)
    finally:
        s.stop()


def test_restart_keeps_uploads(tmp_path):
    files = make_files(tmp_path)
    data = tmp_path / "data"
    s = Server(data, tmp_path / "a.log", idle_refine="false").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            rec = upload(c, files["nrrd"]).json()
            img1 = c.get(f"/volumes/{rec['id']}/render", params={**SMALL, "mode": "diffuse"}).content
    finally:
        s.stop()
    s = Server(data, tmp_path / "b.log", idle_refine="true").start()
    try:
        with httpx.Client(base_url=s.url, timeout=60) as c:
            listed = {v["id"]: v for v in c.get("/volumes").json()}
            assert rec["id"] in listed and listed[rec["id"]]["shape"] == rec["shape"]
            assert listed[rec["id"]]["name"] == rec["name"] == "CT 20x24x28"  # modality and size, not the file name
            r = c.get(f"/volumes/{rec['id']}/render", params={**SMALL, "mode": "diffuse"})
            assert r.status_code == 200 and r.content == img1
            if ILLUMINATION:  # idle time refines the most recent state without requests
                p = {**SMALL, "mode": "lao", "lao_directions": 32}
                # steps=0: this frame does no refinement itself, so any progress is the idle worker's
                first = refinement(c.get(f"/volumes/{rec['id']}/render", params={**p, "steps": 0}))
                assert not first[2], first
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline:
                    time.sleep(0.3)
                    later = refinement(c.get(f"/volumes/{rec['id']}/render", params={**p, "steps": 0}))
                    if later[2]:
                        break
                assert later[2] and later[0] > first[0], (first, later)
    finally:
        s.stop()


def test_batch_client(server, tmp_path, capsys):
    from voxlight.cli import main as cli_main
    from voxlight.client import ServerError, render_via_server

    files = make_files(tmp_path)
    out = tmp_path / "out.png"
    assert render_via_server(server.url, str(files["nii.gz"]), str(out),
                             {**SMALL, "mode": "lao", "lao_directions": 4, "converge": True}) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["converged"] is True and line["volume"]
    # a folder (a DICOM series) goes up as a zip; a turntable writes numbered frames
    assert render_via_server(server.url, str(tmp_path / "dicom"), str(tmp_path / "t.webp"),
                             {**SMALL, "mode": "diffuse"}, turntable=3) == 0
    assert all((tmp_path / f"t_{i:03d}.webp").read_bytes()[:4] == b"RIFF" for i in range(3))
    with pytest.raises(ServerError, match="404"):
        render_via_server(server.url, "no-such-volume", str(tmp_path / "x.png"), SMALL)
    # through the CLI: voxlight render demo -o ... --server URL
    cli_out = tmp_path / "cli.jpg"
    assert cli_main(["render", "demo", "-o", str(cli_out), "--server", server.url, "--size", "32x32"]) == 0
    assert cli_out.read_bytes()[:2] == b"\xff\xd8"
