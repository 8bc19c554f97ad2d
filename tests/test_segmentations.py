"""Segmentations (issue 23 item 8): a label map attached to a volume over HTTP, validated, listed,
kept across a restart, deleted with its volume; drawn as lit coloured surfaces with or without the
CT, in the ray caster and its illumination.

You should see: 201 with the labels (value, name, voxel count, colour) for a label map on the
volume's grid; 422 saying which grid differs, 422 for fractional values, 413 over the upload limit,
404 for an unknown volume; a frame of a labelled sphere whose covered pixels and shading match a
numpy ray-sphere reference; with the CT hidden only the label; a label that shadows the CT in
`global`.
"""

from __future__ import annotations

import gzip
import io
import json

import httpx
import nibabel as nib
import numpy as np
import pytest

from service_process import ServiceProcess
from voxlight.camera import Camera, Light
from voxlight.request import RenderRequest
from voxlight.segmentation import LabelView, labels_key, parse_label_styles
from voxlight.transfer import preset
from voxlight.volume import Volume

N = 32  # the phantoms' edge (voxels of 1 mm)


def _nifti(array_xyz: np.ndarray, spacing=(1.0, 1.0, 1.0)) -> bytes:
    img = nib.Nifti1Image(array_xyz, np.diag([*spacing, 1.0]))
    return gzip.compress(img.to_bytes())


def _ball(radius: float, n: int = N) -> np.ndarray:
    x, y, z = np.meshgrid(*(np.arange(n) - (n - 1) / 2,) * 3, indexing="ij")
    return np.sqrt(x * x + y * y + z * z) < radius


def _ct() -> np.ndarray:
    return np.where(_ball(6), 1000, -1000).astype(np.int16)  # [x, y, z]: a bone ball in air


def _labels() -> np.ndarray:
    lab = np.zeros((N, N, N), np.uint8)
    lab[_ball(12)] = 2
    lab[:4, :4, :4] = 5
    return lab


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("segmentations")
    s = ServiceProcess(d / "data", d / "server.log", idle_refine="false", max_upload_bytes=1 << 20,
                       render_process="false").start()
    yield s
    s.stop()


def _upload_volume(client) -> str:
    r = client.post("/volumes", files={"file": ("ct.nii.gz", _nifti(_ct()))})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _attach(client, vid: str, labels: bytes, filename="labels.nii.gz", **extra):
    files = {"file": (filename, labels)}
    if "table" in extra:
        files["labels"] = ("labels.json", extra.pop("table"))
    return client.post(f"/volumes/{vid}/segmentations", files=files, data=extra)


def test_a_label_map_is_attached_listed_kept_across_a_restart_and_deleted_with_its_volume(server, client):
    vid = _upload_volume(client)
    r = _attach(client, vid, _nifti(_labels()), table=json.dumps({"2": {"name": "liver", "color": "#c04020"}}),
                name="organs")
    assert r.status_code == 201, r.text
    seg = r.json()
    assert seg["name"] == "organs" and seg["shape"] == [N, N, N]
    by_value = {lab["value"]: lab for lab in seg["labels"]}
    assert sorted(by_value) == [2, 5]
    assert by_value[2] == {"value": 2, "name": "liver", "voxels": int(_ball(12).sum()) - 0, "color": "#c04020"}
    assert by_value[5]["name"] == "label 5" and by_value[5]["voxels"] == 64
    assert by_value[5]["color"].startswith("#") and len(by_value[5]["color"]) == 7
    assert client.get(f"/volumes/{vid}/segmentations").json() == [seg]
    assert client.get(f"/volumes/{vid}/segmentations/{seg['id']}").json() == seg

    # a frame draws it: the label's colour where the label is, the background around it
    q = {"mode": "diffuse", "width": 48, "height": 48, "segmentation": seg["id"], "labels": "2:#ff0000",
         "show_volume": "false"}
    r = client.get(f"/volumes/{vid}/render", params=q)
    assert r.status_code == 200, r.text
    from PIL import Image
    rgba = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGBA")).astype(int)
    centre, corner = rgba[24, 24], rgba[2, 2]
    assert centre[0] > 100 and centre[1] < 40 and centre[2] < 40, centre
    assert corner[:3].max() < 10, corner
    assert client.get(f"/volumes/{vid}/render", params={**q, "segmentation": "nosuchseg"}).status_code == 404

    server.stop()  # the segmentation is on disk beside its volume
    server.start()
    with httpx.Client(base_url=server.url, timeout=120) as again:
        assert again.get(f"/volumes/{vid}/segmentations").json() == [seg]
        r = again.delete(f"/volumes/{vid}/segmentations/{seg['id']}")
        assert r.status_code == 204
        assert again.get(f"/volumes/{vid}/segmentations/{seg['id']}").status_code == 404
        assert again.delete(f"/volumes/{vid}/segmentations/{seg['id']}").status_code == 404
        second = _attach(again, vid, _nifti(_labels())).json()
        assert again.delete(f"/volumes/{vid}").status_code == 204
        assert again.get(f"/volumes/{vid}/segmentations").status_code == 404
        assert not (server.data_dir / vid).exists() and second["id"]


def test_bad_label_maps_are_refused_saying_what_is_wrong(client):
    vid = _upload_volume(client)

    def problem(r, status, *words):
        assert r.status_code == status, (r.status_code, r.text)
        detail = r.json()["detail"]
        for w in words:
            assert w in detail, detail
        assert "/tmp" not in detail and "labels.nii" not in detail, detail

    problem(_attach(client, vid, _nifti(np.zeros((N, N, N - 2), np.uint8) + 1)), 422,
            f"{N}x{N}x{N - 2}", f"{N}x{N}x{N}")
    problem(_attach(client, vid, _nifti(_labels(), spacing=(1.0, 1.0, 2.0))), 422, "spacing")
    problem(_attach(client, vid, _nifti(_labels().astype(np.float32) * 0.5)), 422, "whole numbers")
    problem(_attach(client, vid, _nifti(np.zeros((N, N, N), np.uint8))), 422, "no label")
    problem(_attach(client, vid, _nifti(-_labels().astype(np.int16))), 422, "0..")
    noise = np.random.default_rng(1).integers(-30000, 30000, (N, N, N * 20), dtype=np.int16).tobytes()
    problem(_attach(client, vid, gzip.compress(noise, 0)), 413, "limit")
    problem(_attach(client, vid, b"not a volume"), 400, "cannot read")
    problem(_attach(client, vid, b"x", filename="labels.docx"), 415, "unsupported")
    problem(_attach(client, vid, _nifti(_labels()), table="{not json"), 422, "JSON")
    problem(client.post("/volumes/nosuchvolume/segmentations", files={"file": ("l.nii.gz", _nifti(_labels()))}),
            404, "unknown volume")
    problem(client.post(f"/volumes/{vid}/segmentations", files={"name": (None, "x")}), 422, "'file'")
    assert client.get(f"/volumes/{vid}/segmentations").json() == []
    assert client.get("/healthz").status_code == 200


# --------------------------------------------------------------------------- the GPU
SIZE = 64


def _frame(renderer, key, labels: LabelView, mode="diffuse", ct=None, lab=None, **kw):
    if not renderer.has_volume(key):
        renderer.add_volume(key, Volume(np.ascontiguousarray(ct.transpose(2, 1, 0)), (1.0, 1.0, 1.0), "CT"))
        renderer.add_volume(labels_key(key, "s"), Volume(np.ascontiguousarray(lab.transpose(2, 1, 0))
                                                         .astype(np.int16), (1.0, 1.0, 1.0), "OT"))
    camera = kw.pop("camera", Camera(fit="volume"))
    request = RenderRequest(tf=preset("CT-Bone"), mode=mode, width=SIZE, height=SIZE, camera=camera,
                            labels=labels, converge=True, **kw)
    return renderer.render(key, request).rgba.astype(float)


def _sphere_reference(radius_mm: float, light):
    """Per pixel: whether the ray hits the sphere about the volume's centre, and the diffuse term
    |n . l| at the hit point (numpy ray-sphere intersection with the renderer's camera rays)."""
    rays = Camera(fit="volume").rays(np.array([N, N, N], float), SIZE, SIZE)
    ys, xs = np.mgrid[:SIZE, :SIZE]
    ndc_x = (xs + 0.5) / SIZE * 2 - 1
    ndc_y = 1 - (ys + 0.5) / SIZE * 2  # row 0 is the top
    d = rays["forward"] + ndc_x[..., None] * rays["half_w"] * rays["right"] + ndc_y[..., None] * rays["half_h"] * rays["up"]
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.asarray(rays["eye"], float)
    b = d @ o
    disc = b * b - (o @ o - radius_mm ** 2)
    hit = disc > 0
    t = -b - np.sqrt(np.maximum(disc, 0))
    n = o + t[..., None] * d
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return hit, np.abs(n @ light)


def test_a_labelled_sphere_is_drawn_in_its_colour_where_the_label_is_and_lit(renderer):
    from voxlight.camera import direction_from_angles

    view = LabelView("s", parse_label_styles("2:#ff0000"), show_volume=False)
    rgba = _frame(renderer, "sphere", view, ct=_ct(), lab=_labels() * (_labels() == 2))
    light = direction_from_angles(30.0, 30.0)
    hit, lambert = _sphere_reference(12.0, light)
    drawn = rgba[..., 0] > 30
    near = [np.roll(np.roll(hit, dy, 0), dx, 1) for dy in (-2, -1, 0, 1, 2) for dx in (-2, -1, 0, 1, 2)]
    inner, grown = np.logical_and.reduce(near), np.logical_or.reduce(near)  # 2 px inside / outside the rim
    # the covered pixels are the sphere's, within its rim of a pixel or two
    assert (drawn == hit).mean() > 0.97, (drawn != hit).sum()
    assert drawn[inner].all() and not drawn[~grown].any()
    # in the label's colour (red, only the white specular added), shaded like a surface lit from `light`
    red, green = rgba[..., 0][inner], rgba[..., 1][inner]
    assert np.median(green) < 0.1 * np.median(red)
    assert np.corrcoef(red, lambert[inner])[0, 1] > 0.9
    assert red.max() - red.min() > 60  # lit, not flat


def test_with_the_ct_hidden_only_the_label_is_drawn_and_with_it_shown_the_ct_inside(renderer):
    lab = _labels() * (_labels() == 2)
    seen = _frame(renderer, "both", LabelView("s", parse_label_styles("2:#ff0000:0.4"), show_volume=True),
                  ct=_ct(), lab=lab)
    alone = _frame(renderer, "both", LabelView("s", parse_label_styles("2:#ff0000:0.4"), show_volume=False))
    nothing = _frame(renderer, "both", LabelView("s", parse_label_styles("2:off"), show_volume=False))
    c = SIZE // 2
    assert seen[c, c, 1] > 80  # the bone ball shows through the translucent label (CT-Bone: whitish)
    assert alone[c, c, 0] > 40 and alone[c, c, 1] < 15  # only the label: red
    assert nothing[..., :3].max() == 0  # neither


def _grown(mask: np.ndarray, px: int) -> np.ndarray:
    for _ in range(px):
        mask = mask | np.roll(mask, 1, 0) | np.roll(mask, -1, 0) | np.roll(mask, 1, 1) | np.roll(mask, -1, 1)
    return mask


def _ball_on_a_floor():
    ct = np.full((N, N, N), -1000, np.int16)
    ct[:, :, :6] = 1000  # a bone floor (z inferior)
    lab = np.zeros((N, N, N), np.uint8)
    x, y, z = np.meshgrid(*(np.arange(N) - (N - 1) / 2,) * 3, indexing="ij")
    lab[np.sqrt(x * x + y * y + (z - 4) ** 2) < 7] = 1
    return ct, lab


def test_a_label_occludes_the_ambient_light_of_the_ct_around_it(renderer):
    """lao_diffuse: the bone floor next to a label ball resting on it is darker with the label shown
    (the LAO integrates the label's extinction), the floor far from it as it was."""
    ct, lab = _ball_on_a_floor()
    kw = dict(light=Light(azimuth=0.0, elevation=45.0), camera=Camera(azimuth=180.0, elevation=60.0, fit="volume"))
    shown = _frame(renderer, "lao", LabelView("s", parse_label_styles("1:#00ff00")), "lao_diffuse", ct=ct, lab=lab, **kw)
    hidden = _frame(renderer, "lao", LabelView("s", parse_label_styles("1:off")), "lao_diffuse", **kw)
    ball = shown[..., 1] > shown[..., 0] + 20
    floor = hidden[..., 0] > 50
    near, far = floor & _grown(ball, 4) & ~_grown(ball, 1), floor & ~_grown(ball, 12)
    darker = hidden[..., 0] - shown[..., 0]
    assert near.sum() > 50 and far.sum() > 100
    assert darker[near].mean() > 6 and abs(darker[far].mean()) < 2, (darker[near].mean(), darker[far].mean())


def test_a_label_casts_its_shadow_on_the_ct_in_global(renderer):
    """A label ball over a bone floor, the light from above and in front: the floor behind the ball is darker when
    the label is shown (the shadow volume integrates the label's extinction)."""
    ct, lab = _ball_on_a_floor()
    kw = dict(light=Light(azimuth=0.0, elevation=45.0), camera=Camera(azimuth=180.0, elevation=60.0, fit="volume"))
    shown = _frame(renderer, "shadow", LabelView("s", parse_label_styles("1:#00ff00")), "global", ct=ct, lab=lab, **kw)
    hidden = _frame(renderer, "shadow", LabelView("s", parse_label_styles("1:off")), "global", **kw)
    ball = shown[..., 1] > shown[..., 0] + 20  # the green ball, where it hides the floor
    floor = (hidden[..., 0] > 100) & ~_grown(ball, 1)
    darker = (hidden[..., 0] - shown[..., 0])[floor]
    assert (darker > 40).sum() > 40, ((darker > 40).sum(), darker.max())  # the shadow, beside the ball


def test_a_recoloured_label_keeps_the_converged_illumination(renderer):
    """A label's colour is the frame's alone: the illumination state (and its refinement) stays, the
    picture takes the new colour; its opacity is the medium's, a new state."""
    ct, lab = _ball_on_a_floor()
    green = _frame(renderer, "recolour", LabelView("s", parse_label_styles("1:#00ff00")), "lao", ct=ct, lab=lab)
    stats = renderer.stats()["cache"]
    request = RenderRequest(tf=preset("CT-Bone"), mode="lao", width=SIZE, height=SIZE, camera=Camera(fit="volume"),
                            labels=LabelView("s", parse_label_styles("1:#0000ff")), refine_steps=0)
    blue = renderer.render("recolour", request)
    assert blue.refinement.illumination_converged  # no step asked for, none needed: the same state
    assert renderer.stats()["cache"].get("misses") == stats.get("misses")
    ball = green[..., 1] > green[..., 0] + 60  # the green ball
    assert blue.rgba[..., 2][ball].mean() > 100 and blue.rgba[..., 1][ball].mean() < 30
    half = renderer.render("recolour", RenderRequest(
        tf=preset("CT-Bone"), mode="lao", width=SIZE, height=SIZE, camera=Camera(fit="volume"),
        labels=LabelView("s", parse_label_styles("1:#0000ff:0.5")), refine_steps=0))
    assert not half.refinement.illumination_converged  # another medium: its light is to be computed


def test_the_smoothed_field_and_the_label_blocks_taken_in_boxes_equal_the_whole_volume_s(renderer):
    """coverage_field and LabelGPU.occupied work in the labels' box, a slab at a time (a 512^2 x 300
    CT's 3 labels: 3.6 s -> 0.75 s); the same numbers as the whole volume's filter and block table,
    at the volume's faces too."""
    from voxlight.gpu.blocks import _block_reduce
    from voxlight.gpu.labels import LabelGPU
    from voxlight.segmentation import coverage_field

    def whole(ids, visible):   # the filter over the whole volume, the mask's faces replicated
        mask = visible[ids].astype(np.float32)
        field = np.pad(mask, 2, mode="edge")
        for axis in (0, 1, 2, 0, 1, 2):
            a = np.moveaxis(field, axis, 0)
            field = np.moveaxis(0.25 * a[:-2] + 0.5 * a[1:-1] + 0.25 * a[2:], 0, axis)
        return np.clip(np.rint(np.maximum(field, 0.52 * mask) * 255.0), 0, 255).astype(np.uint8)

    rng = np.random.default_rng(3)
    for _ in range(6):
        shape = tuple(int(v) for v in rng.integers(9, 40, 3))
        zz, yy, xx = np.ogrid[:shape[0], :shape[1], :shape[2]]
        c, r = [int(rng.integers(0, s)) for s in shape], int(rng.integers(1, 6))
        data = ((zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2 < r * r).astype(np.uint8) * 3
        data[c[0], c[1], c[2]] = 3
        data[0, 0, :3] = 1  # at a face
        visible = np.zeros(256, bool)
        visible[[1, 2]] = True  # label 3's index is 2
        assert np.array_equal(coverage_field(data.clip(0, 2), visible), whole(data.clip(0, 2), visible))
        lab = LabelGPU(renderer.ctx, data, shape[::-1], (1.0, 1.0, 1.0))
        try:
            field = lab.visible(LabelView("s")).field
            for block in (2, 4, 8, 16):
                want = _block_reduce((field > 0).view(np.uint8), block, np.max, np.maximum) > 0
                assert np.array_equal(lab.occupied(LabelView("s"), block), want), (shape, block)
        finally:
            lab.release()


# --------------------------------------------------------------------------- the command line
def _cli(*args):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "voxlight.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=600)


def test_the_cli_draws_a_label_map_locally_and_through_the_service(tmp_path, server):
    from PIL import Image

    (tmp_path / "ct.nii.gz").write_bytes(_nifti(_ct()))
    (tmp_path / "labels.nii.gz").write_bytes(_nifti(_labels()))
    (tmp_path / "other.nii.gz").write_bytes(_nifti(_labels()[:, :, :-3]))
    common = ["--mode", "diffuse", "--size", "48x48", "--labels", "2:#ff0000", "--no-show-volume"]
    before = httpx.get(f"{server.url}/volumes").json()
    for where, extra in (("local", []), ("service", ["--server", server.url])):
        out = tmp_path / f"{where}.png"
        proc = _cli("render", tmp_path / "ct.nii.gz", "-o", out, "--label-map", tmp_path / "labels.nii.gz",
                    *common, *extra)
        assert proc.returncode == 0, proc.stderr
        rgba = np.asarray(Image.open(out).convert("RGBA")).astype(int)
        assert rgba[24, 24, 0] > 100 and rgba[24, 24, 1] < 40, (where, rgba[24, 24])
    assert httpx.get(f"{server.url}/volumes").json() == before  # the uploaded copy went after use
    with httpx.Client(base_url=server.url, timeout=120) as c:  # a volume the service holds keeps no segmentation
        vid = _upload_volume(c)
        proc = _cli("render", vid, "-o", tmp_path / "held.png", "--label-map", tmp_path / "labels.nii.gz",
                    "--server", server.url, *common)
        assert proc.returncode == 0, proc.stderr
        assert c.get(f"/volumes/{vid}/segmentations").json() == []
    bad = _cli("render", tmp_path / "ct.nii.gz", "-o", tmp_path / "x.png", "--label-map", tmp_path / "other.nii.gz")
    assert bad.returncode == 2 and f"{N}x{N}x{N - 3}" in bad.stderr, bad.stderr
    alone = _cli("render", tmp_path / "ct.nii.gz", "-o", tmp_path / "y.png", "--segmentation", "abc")
    assert alone.returncode == 2 and "--label-map" in alone.stderr, alone.stderr


def test_a_segmentation_deleted_by_another_replica_is_not_drawn_from_memory(tmp_path):
    """Two stores over one data directory (two replicas): a label map the first holds in memory is
    not served once the second deleted its segmentation."""
    from voxlight.service.segmentations import SegmentationStore
    from voxlight.service.store import VolumeStore

    volumes = VolumeStore(tmp_path, max_voxels=1 << 24, max_extracted_bytes=1 << 26)
    volumes.load_all()
    ws = volumes.workspace()
    (ws / "ct.nii.gz").write_bytes(_nifti(_ct()))
    record = volumes.ingest(ws / "ct.nii.gz", "ct.nii.gz")
    one, other = (SegmentationStore(tmp_path, max_voxels=1 << 24) for _ in range(2))
    ws = volumes.workspace()
    try:
        (ws / "upload.bin").write_bytes(_nifti(_labels()))
        seg = one.add(record, ws / "upload.bin", "labels.nii.gz")
    finally:
        volumes.release_workspace(ws)
    assert one.label_map(record, seg["id"]) is not None  # now in the first one's memory
    assert other.delete(record.id, seg["id"])
    assert one.label_map(record, seg["id"]) is None


def test_a_slicer_segmentation_brings_its_names_and_colours(client):
    """A .seg.nrrd from 3D Slicer (one layer: a label map) names its segments and colours them in its
    header (SegmentN_Name, _LabelValue, _Color); the list says them, a sent table overrides one."""
    import tempfile

    import nrrd

    vid = _upload_volume(client)
    # the CT's grid (_nifti: RAS axes, the origin at 0) as an LPS NRRD says it
    header = {"space": "left-posterior-superior", "space directions": np.diag([-1.0, -1.0, 1.0]),
              "space origin": [0.0, 0.0, 0.0],
              "Segment0_Name": "liver", "Segment0_LabelValue": "2", "Segment0_Color": "0.8 0.2 0.1",
              "Segment1_Name": "spleen", "Segment1_LabelValue": "5", "Segment1_Color": "0.1 0.3 0.9"}
    with tempfile.TemporaryDirectory() as d:
        nrrd.write(f"{d}/organs.seg.nrrd", _labels(), header)
        data = open(f"{d}/organs.seg.nrrd", "rb").read()
    seg = _attach(client, vid, data, filename="organs.seg.nrrd", table=json.dumps({"5": "spleen (sent)"}))
    assert seg.status_code == 201, seg.text
    labels = {lab["value"]: lab for lab in seg.json()["labels"]}
    assert labels[2]["name"] == "liver" and labels[2]["color"] == "#cc331a"
    assert labels[5]["name"] == "spleen (sent)"


def test_a_slice_draws_the_labels_over_the_grey(client):
    """GET /slice with segmentation=: the label filled and outlined in its colour where it is on the
    plane, the grey elsewhere; a hidden label is not drawn; an unknown segmentation is a 404."""
    from PIL import Image

    vid = _upload_volume(client)
    sid = _attach(client, vid, _nifti(_labels())).json()["id"]
    q = {"plane": "axial", "position": "0,0,0", "level": 0, "width": 2000}
    plain = np.asarray(Image.open(io.BytesIO(client.get(f"/volumes/{vid}/slice", params=q).content)).convert("RGB"))
    r = client.get(f"/volumes/{vid}/slice", params={**q, "segmentation": sid, "labels": "2:#ff0000"})
    assert r.status_code == 200, r.text
    drawn = np.asarray(Image.open(io.BytesIO(r.content)).convert("RGB")).astype(int)
    assert drawn.shape == plain.shape
    inside = _ball(12)[:, :, N // 2].T  # the axial plane through the centre: [y, x] as the slice's rows
    ring = inside & ~_ball(10)[:, :, N // 2].T
    core = _ball(8)[:, :, N // 2].T & ~_ball(6.5)[:, :, N // 2].T  # label, not bone, away from the outline
    red = drawn[..., 0] - drawn[..., 1]
    assert red[core].min() > 40 and red[core].max() < 140  # filled, the grey showing through
    assert (red[ring] > 150).any()  # the outline at full opacity
    assert np.array_equal(drawn[~_ball(13)[:, :, N // 2].T], plain[~_ball(13)[:, :, N // 2].T].astype(int))
    hidden = client.get(f"/volumes/{vid}/slice", params={**q, "segmentation": sid, "labels": "2:off,5:off"})
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(hidden.content)).convert("RGB")), plain)
    assert client.get(f"/volumes/{vid}/slice", params={**q, "segmentation": "nosuch"}).status_code == 404


def test_a_labelled_frame_after_its_volume_is_registered_again_still_draws_the_labels():
    """A job can bring a new Volume of the same id (a DICOMweb fetch's previews and then its complete
    series are each another Volume of the one id: service/dicomweb/fetch.py preview_record); the
    worker then adds it to the renderer again, which drops the label maps beside it, so the next
    labelled frame must add its label map again (it raised KeyError 'segmentation ... was not added')."""
    from voxlight.gpu.renderer import Renderer
    from voxlight.service.worker import RenderJob, RenderWorker

    def volume():
        return Volume(np.ascontiguousarray(_ct().transpose(2, 1, 0)), (1.0, 1.0, 1.0), "CT")

    labels = Volume(np.ascontiguousarray(_labels().transpose(2, 1, 0)).astype(np.int16), (1.0, 1.0, 1.0), "SEG")
    request = RenderRequest(tf=preset("CT-Bone"), mode="diffuse", width=16, height=16,
                            labels=LabelView(segmentation="s"))
    worker = RenderWorker(lambda: Renderer(memory_budget_bytes=1 << 28), idle_refine=False)
    worker.start()
    try:
        for _ in range(2):  # the second job's Volume is another object of the same id
            frame = worker.submit(RenderJob("v", volume(), request, labels=labels)).result(60).frame
            assert frame.rgba.shape[:2] == (16, 16)
    finally:
        worker.stop()
