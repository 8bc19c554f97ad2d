"""Large volumes (issue 20): the default limits take a 512 x 512 x 2000 study; the textures of a
large volume stay within the GPU memory budget; its first frame comes from a coarse level.

The studies are made small for CI by scaling the limits down with them (SCALE)."""

from __future__ import annotations

import io

import nibabel as nib
import numpy as np
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from voxlight.service.app import create_app
from voxlight.service.settings import Settings

STUDY = (512, 512, 2000)  # x, y, z: a whole-body CT angiography, 1 GiB of int16
OLD_MAX_VOXELS = 512 * 512 * 1024  # the limit before issue 20: the poster's 512 x 512 x 1100 was refused
SCALE = 1 << 12  # a study made in a test has 1/SCALE of the voxels, under limits scaled alike


def test_the_default_limits_take_a_512x512x2000_int16_study():
    s = Settings()
    voxels = int(np.prod(STUDY))
    assert s.max_voxels >= voxels > OLD_MAX_VOXELS
    assert s.max_upload_bytes >= 2 * voxels + 352, "an uncompressed int16 NIfTI of it"
    assert s.max_extracted_bytes >= STUDY[2] * (2 * STUDY[0] * STUDY[1] + 8192), "its DICOM series, zipped"
    assert s.max_request_bytes > s.max_upload_bytes


def _nifti(shape_xyz) -> bytes:
    data = np.full(shape_xyz, -1000, np.int16)
    data[8:-8, 8:-8, 4:-4] = 40
    img = nib.Nifti1Image(data, np.diag([0.8, 0.8, 0.6, 1.0]))
    return img.to_bytes()


@pytest.fixture()
def scaled(tmp_path):
    """A service whose voxel and upload limits are the defaults' 1/SCALE."""
    fields = Settings.model_fields
    settings = Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False,
                        max_voxels=fields["max_voxels"].default // SCALE,
                        max_upload_bytes=fields["max_upload_bytes"].default // SCALE)
    with TestClient(create_app(settings, make_renderer=FakeRenderer), raise_server_exceptions=False) as c:
        yield c, settings


def _upload(client, body: bytes, name: str):
    return client.post("/volumes", files={"file": (name, io.BytesIO(body), "application/octet-stream")})


def test_a_study_above_the_old_limit_is_accepted_and_one_above_the_limit_is_413(scaled):
    client, settings = scaled
    study = (64, 40, 50)  # the 512 x 512 x 2000 study's voxels / SCALE
    assert np.prod(study) * SCALE == np.prod(STUDY) and np.prod(study) > OLD_MAX_VOXELS // SCALE
    r = _upload(client, _nifti(study), "body.nii")
    assert r.status_code == 201, r.text
    assert r.json()["shape"] == list(study)
    assert client.get(f"/volumes/{r.json()['id']}/render", params={"width": 32, "height": 32}).status_code == 200

    over = (64, 64, settings.max_voxels // (64 * 64) + 1)
    r = _upload(client, _nifti(over), "larger.nii")
    assert r.status_code == 413, r.text
    detail = r.json()["detail"]
    assert str(int(np.prod(over))) in detail and str(settings.max_voxels) in detail, detail
    assert client.get("/healthz").status_code == 200


def _levels_by_loop(table, tf, budget_voxels, spacing):
    """gpu.blocks.BlockTable.levels_of_detail as it was before issue 20 (a Python loop over the
    blocks with the neighbour check): the reference of the vectorised one."""
    from voxlight.gpu.blocks import LODS, axis_strides, dilated

    occ = table.occupancy(tf)
    lod = np.where(occ, 1, 0).astype(np.int32)
    cells = {lv: int(np.prod([table.block // s for s in axis_strides(lv, spacing)])) for lv in LODS}
    significance = tf.max_alpha_in(table.vmin.ravel(), table.vmax.ravel()).reshape(occ.shape)
    outer = occ & dilated(np.pad(~occ, 1, constant_values=True))[1:-1, 1:-1, 1:-1]
    idx = np.flatnonzero(occ.ravel())[np.lexsort((significance[occ], outer[occ]))]
    flat = lod.ravel()
    total = len(idx) * cells[1]
    z, y, x = np.meshgrid(*[np.arange(n) for n in occ.shape], indexing="ij")
    neighbours = []
    for axis, coord in enumerate((z, y, x)):
        for d in (-1, 1):
            moved = [z, y, x]
            moved[axis] = np.clip(coord + d, 0, occ.shape[axis] - 1)
            neighbours.append(np.ravel_multi_index(tuple(moved), occ.shape).ravel())
    neighbours = np.stack(neighbours, axis=1)
    for balanced in (True, False):
        for level in LODS[1:]:
            for i in idx:
                if total <= budget_voxels:
                    return flat.reshape(lod.shape)
                if flat[i] >= level:
                    continue
                if balanced:
                    near = flat[neighbours[i]]
                    if np.any((near > 0) & (near * 2 < level)):
                        continue
                total += cells[level] - cells[int(flat[i])]
                flat[i] = level
    return flat.reshape(lod.shape)


def test_levels_of_detail_are_the_loops_on_random_cases():
    from voxlight.gpu.blocks import BlockTable
    from voxlight.transfer import TransferFunction

    rng = np.random.default_rng(20)
    for case in range(40):
        grid = tuple(int(n) for n in rng.integers(1, 9, 3))
        lo = rng.uniform(-1000, 1500, grid).astype(np.float32)
        table = BlockTable(16, lo, lo + rng.uniform(0, 600, grid).astype(np.float32))
        start = float(rng.uniform(-800, 800))
        tf = TransferFunction([[-1024, 1, 1, 1, 0], [start, 1, 1, 1, 0],
                               [start + 200, 1, 0.8, 0.7, float(rng.uniform(0.01, 0.5))],
                               [start + 400, 1, 1, 1, float(rng.uniform(0, 0.5))], [3071, 1, 1, 1, 0]])
        spacing = [(1.0, 1.0, 1.0), (1.0, 1.0, 2.0), (0.5, 0.5, 5.0)][case % 3]
        occupied = int(table.occupancy(tf).sum())
        for budget in (0, 1, occupied * 16 ** 3 // int(rng.integers(1, 700)), occupied * 16 ** 3, None):
            fast = table.levels_of_detail(tf, budget, spacing=spacing)
            slow = table.occupancy(tf).astype(np.int32) if budget is None else \
                _levels_by_loop(table, tf, budget, spacing)
            assert np.array_equal(fast, slow), (case, grid, budget, spacing)


def test_levels_of_detail_are_many_times_faster_than_the_loop():
    """Timed against the loop in the same test (the machine is shared: absolute times vary 10x);
    131072 blocks took 2.5 s by the loop, 0.05 s vectorised."""
    import time

    from voxlight.gpu.blocks import BlockTable
    from voxlight.transfer import preset

    rng = np.random.default_rng(1)
    lo = rng.uniform(-1000, 1200, (16, 32, 32)).astype(np.float32)  # 16384 blocks
    table, tf = BlockTable(16, lo, lo + 300), preset("CT-Bone")
    budget = int(table.occupancy(tf).sum()) * 16 ** 3 // 100
    t = time.perf_counter()
    fast = table.levels_of_detail(tf, budget)
    t1 = time.perf_counter()
    slow = _levels_by_loop(table, tf, budget, None)
    t2 = time.perf_counter()
    assert np.array_equal(fast, slow) and 10 * (t1 - t) < t2 - t1, (t1 - t, t2 - t1)


# --- levels: a large volume's textures within the budget, its first frame from a coarse level ---

def test_the_stored_level_is_the_finest_within_the_budget_and_halves_the_finest_cells_first():
    from voxlight.gpu.levels import DENSE_BYTES_PER_VOXEL, level_shape, level_strides, stored_voxels

    budget = Settings.model_fields["gpu_memory_budget"].default
    allowed = stored_voxels(budget)
    assert allowed == budget // 2 // DENSE_BYTES_PER_VOXEL
    assert level_strides((256, 256, 113), (1.0, 1.0, 2.0), allowed) == (1, 1, 1)  # the CT head: as it is
    strides = level_strides(STUDY, (0.8, 0.8, 0.6), allowed)  # 0.6 mm slices: z first, then y
    assert strides == (1, 2, 2) and np.prod(level_shape(STUDY, strides)) <= allowed
    assert np.prod(level_shape(STUDY, (1, 1, 2))) > allowed  # the finest that fits
    assert level_strides((256, 256, 113), (1.0, 1.0, 2.0), 256 * 256 * 113 // 4) == (2, 2, 1)  # 2 mm cells


def test_box_filtered_levels_are_the_mean_of_their_cells():
    from voxlight.gpu.levels import _reduce_slab

    rng = np.random.default_rng(3)
    for _ in range(30):
        shape = tuple(int(n) for n in rng.integers(1, 20, 3))
        strides = tuple(int(s) for s in 2 ** rng.integers(0, 4, 3))
        a = rng.integers(-1000, 3000, shape).astype(np.int16)
        sx, sy, sz = strides
        padded = np.pad(a, ((0, -shape[0] % sz), (0, -shape[1] % sy), (0, -shape[2] % sx)), mode="edge")
        mean = padded.reshape(padded.shape[0] // sz, sz, padded.shape[1] // sy, sy, padded.shape[2] // sx,
                              sx).mean(axis=(1, 3, 5))
        assert np.allclose(_reduce_slab(a, strides), mean, atol=1e-3), (shape, strides)


def _request(**kw):
    from voxlight.camera import Camera
    from voxlight.request import RenderRequest
    from voxlight.transfer import preset

    kw.setdefault("mode", "diffuse")
    return RenderRequest(tf=preset("CT-Bone"), width=64, height=64, camera=Camera(azimuth=30, elevation=10), **kw)


@pytest.fixture(scope="module")
def phantom():
    from voxlight.volume import Volume

    n = 96
    c = (np.arange(n, dtype=np.float32) - (n - 1) / 2) / (n / 2)
    r = np.sqrt(c[:, None, None] ** 2 + (1.3 * c[None, :, None]) ** 2 + c[None, None, :] ** 2)
    data = np.where(r < 0.8, 40, -1000) + np.where(np.abs(r - 0.7) < 0.06, 1200, 0)  # a skull in soft tissue
    return Volume(data.astype(np.int16), (1.0, 1.0, 1.5), "CT")


def test_a_volume_over_a_small_budget_is_stored_at_a_coarser_level_within_it(renderer, phantom):
    from voxlight.gpu.renderer import Renderer

    full = Renderer(ctx=renderer.ctx)
    full.add_volume("v", phantom)
    want = full.render("v", _request(converge=True)).rgba
    assert full.gpu("v").shape == phantom.shape
    budget = 8 << 20  # its dense textures at full resolution: 96 x 96 x 96 x 8 bytes = 6.75 MiB > 4 MiB
    small = Renderer(ctx=renderer.ctx, memory_budget_bytes=budget)
    small.add_volume("v", phantom)
    got = small.render("v", _request(converge=True)).rgba
    assert small.gpu("v").shape == (96, 48, 96)  # one of the 1 mm axes halved: 1 x 2 x 1.5 mm cells
    assert small.gpu_bytes() <= budget
    assert np.abs(got.astype(int) - want).mean() < 3.0
    full.close()
    small.close()


def test_a_large_volume_opens_at_a_first_level_and_refines_to_the_stored_one(renderer, phantom, monkeypatch):
    """Its first frame is cast from a coarse level at once; each later still frame (and idle time)
    uploads a slab more of the stored level; the refinement counts the upload as one unit, so a
    stream goes on until the stored level is in; then frames are those of the stored level."""
    from voxlight.gpu import levels
    from voxlight.gpu.renderer import Renderer
    from voxlight.request import RefinePolicy

    at_once = Renderer(ctx=renderer.ctx)
    at_once.add_volume("v", phantom)
    want_first = at_once.render("v", _request())
    want = at_once.render("v", _request(converge=True))
    at_once.close()

    monkeypatch.setattr(levels, "FIRST_LEVEL_VOXELS", 48 ** 3)
    monkeypatch.setattr(levels, "UPLOAD_SLAB_VOXELS", 96 * 96 * 8)
    r = Renderer(ctx=renderer.ctx)
    r.add_volume("v", phantom)
    step = RefinePolicy(step_ms=0.0)  # the service's step budget: a slab of the upload a frame
    first = r.render("v", _request(), step)
    assert r.gpu("v").shape == (48, 48, 48)
    assert first.refinement.total == want.refinement.total + 1 and not first.refinement.converged
    assert np.abs(first.rgba.astype(int) - want_first.rgba).mean() < 12.0  # a coarser picture of the same
    frames = 0
    while r._volumes["v"].pending is not None:
        r.render("v", _request(), step)  # a slab a frame
        frames += 1
        assert frames < 20
    assert frames == 96 // 8 and r.gpu("v").shape == phantom.shape
    last = r.render("v", _request(converge=True))
    assert last.refinement.converged and last.refinement.total == want.refinement.total + 1
    assert np.array_equal(last.rgba, want.rgba)
    r.close()


def test_idle_time_uploads_the_stored_level(renderer, phantom, monkeypatch):
    from voxlight.gpu import levels
    from voxlight.gpu.renderer import Renderer

    monkeypatch.setattr(levels, "FIRST_LEVEL_VOXELS", 48 ** 3)
    r = Renderer(ctx=renderer.ctx)
    r.add_volume("v", phantom)
    r.render("v", _request())
    assert r.idle_pending() and r._volumes["v"].pending is not None
    while r._volumes["v"].pending is not None:
        assert r.refine_idle(50.0)
    assert r.gpu("v").shape == phantom.shape
    r.close()


def test_a_large_levels_exposure_probes_cast_at_a_coarser_step(renderer, phantom, monkeypatch):
    """The LAO gain's probes of a level over FIRST_LEVEL_VOXELS sample about as densely as a first
    level (they took 7.9 s on a 512x512x1100 CT); a small volume's are as before."""
    from voxlight.gpu import levels
    from voxlight.gpu.renderer import AMBIENT_PROBE_SIZE, Renderer

    def probe_samples(first_level_voxels):
        monkeypatch.setattr(levels, "FIRST_LEVEL_VOXELS", first_level_voxels)
        r = Renderer(ctx=renderer.ctx)
        r.add_volume("v", phantom)
        while r.gpu("v") is not None and r._volumes["v"].pending is not None:
            r.refine_idle(1000.0)
        seen = []
        run = r.raycaster.run
        monkeypatch.setattr(r.raycaster, "run", lambda vgpu, request, **kw: (
            seen.append(request.samples_per_voxel) if request.width == AMBIENT_PROBE_SIZE else None,
            run(vgpu, request, **kw))[1])
        r.render("v", _request(mode="lao_diffuse", refine_steps=1))
        r.close()
        assert seen
        return set(seen)

    assert probe_samples(1 << 23) == {1.0}  # 96^3 is small: probed at the frame's step
    assert probe_samples(48 ** 3) == {0.5}  # probed like its 48^3 first level


@pytest.mark.parametrize("preset_name", ["CT-Bone", "CT-AAA", "CT-Muscle"])
def test_the_extinction_volume_is_classified_where_the_tf_reaches_and_equals_the_whole_volume_pass(
        renderer, shared_data, monkeypatch, preset_name):
    """classify.comp runs on the skip blocks whose widened value range the TF gives extinction
    (a whole-volume pass took 5.8 s of a 512x512x275 level's first scattering frame); the
    texture is bit for bit what classifying every voxel gives."""
    from voxlight.gpu.illumination import passes
    from voxlight.gpu.volume_gpu import VolumeGPU
    from voxlight.io import load_volume
    from voxlight.transfer import preset

    head = load_volume(shared_data / "ct_head_cthead" / "cthead.nii.gz")
    tf = preset(preset_name)
    vgpu = VolumeGPU(renderer.ctx, head)
    try:
        some = passes.classified_blocks(vgpu, tf, passes.default_filter_mm(vgpu))
        got = np.frombuffer(passes.sigma_volume(renderer.programs, vgpu, tf).read(), np.float16)
        vgpu.drop_tf(tf.key)
        monkeypatch.setattr(passes, "classified_blocks", lambda v, t, w: np.ones(v.skip_blocks.vmin.shape, bool))
        every = np.frombuffer(passes.sigma_volume(renderer.programs, vgpu, tf).read(), np.float16)
    finally:
        vgpu.release()
    assert np.array_equal(got, every), np.abs(got.astype(np.float32) - every).max()
    assert every.max() > 0 and 0 < some.mean() < 1
    if preset_name == "CT-Bone":
        assert some.mean() < 0.5, some.mean()
