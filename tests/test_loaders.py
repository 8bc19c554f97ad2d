"""voxlight.io.load_volume: real files, format consistency, synthetic DICOM
(sorting, rescale, gantry tilt + irregular gaps, zip, mixed series, JPEG 2000),
LPS reorientation and bad-file handling."""
from __future__ import annotations

import gzip
import json
import os
import random
import tempfile
import zipfile
from pathlib import Path

import nibabel as nib
import nrrd
import numpy as np
import pydicom
import pytest
import SimpleITK as sitk
from pydicom.dataset import FileDataset, FileMetaDataset
from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian, JPEG2000Lossless, generate_uid

from voxlight.io import Volume, VolumeError, load_volume


def _shared_data() -> Path:
    env = os.environ.get("VOXLIGHT_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


DATA = _shared_data()
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])


def real(rel: str) -> Path:
    p = DATA / rel
    if not p.exists():
        pytest.skip(f"shared test data not available: {p}")
    return p


# --------------------------------------------------------------------- real data
REAL = [
    # path, LPS shape (nx, ny, nz), spacing, (min, max), modality, source orientation
    ("ct_head_cthead/cthead.nii.gz", (256, 256, 113), (1, 1, 2), (-1024, 2248), "CT", "LPI"),
    ("ct_abdomen_totalseg/example_ct.nii.gz", (122, 101, 112), (3, 3, 3), (-1207, 3382), "CT", "RAS"),
    ("ct_abdomen_totalseg/dicom", (512, 512, 20), (0.9765625, 0.9765625, 2), (-1024, 1839), "CT", "LPS"),
    ("ct_tooth_nrrd_raw/tooth.nhdr", (103, 94, 161), (1, 1, 1), (0, 1300), "OT", "LPS"),
    ("ct_tooth_nrrd_raw/tooth.json", (103, 94, 161), (1, 1, 1), (0, 1300), "CT", "LPS"),
    ("mr_head_seg3d/MR.nii.gz", (160, 232, 160), (1, 0.8984375, 0.8984375), (0, 512), "MR", "RAS"),
    ("mr_abdomen_totalseg/example_mr_sm.nii.gz", (117, 91, 20), (3, 3, 3), (-47, 833), "MR", "LPS"),
    ("mr_head_metaimage/HeadMRVolume.mhd", (48, 62, 42), (4, 4, 4), (0, 255), "MR", "LPS"),
]


@pytest.mark.parametrize("rel,shape,spacing,rng,modality,source", REAL, ids=[r[0].split("/")[-1] for r in REAL])
def test_real_files_load(rel, shape, spacing, rng, modality, source):
    v = load_volume(real(rel))
    assert isinstance(v, Volume)
    assert v.shape == shape
    assert v.data.shape == shape[::-1]
    assert np.allclose(v.spacing, spacing, atol=1e-4)
    lo, hi = v.value_range
    assert lo == pytest.approx(rng[0], abs=0.5) and hi == pytest.approx(rng[1], abs=0.5)
    assert v.modality == modality
    assert v.source_orientation == source
    assert v.data.dtype in (np.int16, np.float32)
    info = v.info()
    assert info["orientation"]["frame"] == "LPS" and info["shape"] == list(shape)


def test_real_dicom_is_hu_and_int16_and_sorted_by_position():
    v = load_volume(real("ct_abdomen_totalseg/dicom"))
    assert v.data.dtype == np.int16
    assert v.value_range == (-1024.0, 1839.0)
    files = sorted(real("ct_abdomen_totalseg/dicom").iterdir())
    dss = sorted((pydicom.dcmread(f) for f in files), key=lambda d: float(d.ImagePositionPatient[2]))
    assert str(dss[0].file_meta.TransferSyntaxUID) == "1.2.840.10008.1.2.4.90"  # JPEG 2000 lossless
    # LPS array z grows superior = growing ImagePositionPatient z; rows/cols already L/P.
    for k in (0, 7, 19):
        d = dss[k]
        hu = d.pixel_array * float(d.RescaleSlope) + float(d.RescaleIntercept)
        assert np.array_equal(v.data[k], hu)
    assert v.origin == pytest.approx(tuple(float(x) for x in dss[0].ImagePositionPatient))


def test_real_tooth_nhdr_equals_raw_json():
    a = load_volume(real("ct_tooth_nrrd_raw/tooth.nhdr"))
    b = load_volume(real("ct_tooth_nrrd_raw/tooth.json"))
    c = load_volume(real("ct_tooth_nrrd_raw/tooth.raw"))
    assert np.array_equal(a.data, b.data) and np.array_equal(b.data, c.data)
    raw = np.fromfile(real("ct_tooth_nrrd_raw/tooth.raw"), ">u2").reshape(161, 94, 103)
    assert np.array_equal(a.data, raw)


def test_real_ct_head_anterior_low_y_vertex_high_z():
    v = load_volume(real("ct_head_cthead/cthead.nii.gz"))
    d = v.data  # [z, y, x]
    tissue = d > -300
    per_z = tissue.sum(axis=(1, 2))
    # The vertex (README: slice 1) ends at the top: almost no tissue in the last slices.
    assert per_z[-1] < 0.05 * per_z.max() and per_z[0] > 0.2 * per_z.max()
    # README: row 0 is anterior -> y index 0 is anterior (face), LPS y grows posterior.
    nii = nib.load(real("ct_head_cthead/cthead.nii.gz"))
    raw = np.asanyarray(nii.dataobj)
    assert np.array_equal(d[:, :, :], raw[:, :, ::-1].transpose(2, 1, 0))
    # nose/face: at mid-height the front-most tissue is at low y, the back of the skull at high y
    mid = tissue[60:80]
    ys = np.nonzero(mid.any(axis=(0, 2)))[0]
    assert ys.min() < 40  # face reaches close to the front of the field


def test_real_series_zipped(tmp_path):
    src = real("ct_abdomen_totalseg/dicom")
    z = tmp_path / "series.zip"
    with zipfile.ZipFile(z, "w") as zf:
        for f in sorted(src.iterdir())[:6]:
            zf.write(f, f"patient/study/series/{f.name}")
    v = load_volume(z)
    assert v.shape == (512, 512, 6) and v.modality == "CT" and v.name == "series"


# ------------------------------------------------------- cross-format consistency
def test_consistency_nifti_nrrd_mha_rawjson(tmp_path):
    nii = real("ct_abdomen_totalseg/example_ct.nii.gz")
    img = nib.load(nii)
    arr = np.asanyarray(img.dataobj).astype(np.int16)  # [i, j, k], RAS
    aff_lps = RAS_TO_LPS @ img.affine
    lin, org = aff_lps[:3, :3], aff_lps[:3, 3]
    sp = np.linalg.norm(lin, axis=0)
    dirn = lin / sp

    ref = load_volume(nii)
    assert ref.source_orientation == "RAS"

    nrrd_lps = tmp_path / "ct.nrrd"
    nrrd.write(str(nrrd_lps), arr, {"space": "left-posterior-superior", "space directions": lin.T,
                                    "space origin": org}, index_order="F")
    nrrd_ras = tmp_path / "ct_ras.nrrd"
    nrrd.write(str(nrrd_ras), arr, {"space": "right-anterior-superior", "space directions": img.affine[:3, :3].T,
                                    "space origin": img.affine[:3, 3], "encoding": "gzip"}, index_order="F")

    mha = tmp_path / "ct.mha"
    im = sitk.GetImageFromArray(np.ascontiguousarray(arr.transpose(2, 1, 0)))
    im.SetSpacing(sp.tolist())
    im.SetOrigin(org.tolist())
    im.SetDirection(dirn.reshape(-1).tolist())
    sitk.WriteImage(im, str(mha))

    raw = tmp_path / "ct.raw"
    raw.write_bytes(np.ascontiguousarray(arr.transpose(2, 1, 0)).astype(">i2").tobytes())
    (tmp_path / "ct.json").write_text(json.dumps({
        "shape": list(arr.shape), "dtype": "int16", "byte_order": "big", "spacing": sp.tolist(),
        "origin": org.tolist(), "direction": dirn.tolist(),
    }))

    # an LPS-stored raw (the loaded array as is) with no direction key
    raw2 = tmp_path / "lps.raw"
    raw2.write_bytes(ref.data.astype("<i2").tobytes())
    (tmp_path / "lps.json").write_text(json.dumps({
        "shape": list(ref.shape), "dtype": "int16", "byte_order": "little", "spacing": list(ref.spacing),
        "origin": list(ref.origin), "modality": "CT"}))

    for p in (nrrd_lps, nrrd_ras, mha, tmp_path / "ct.json", raw2):
        v = load_volume(p)
        assert np.array_equal(v.data, ref.data), p.name
        assert np.allclose(v.spacing, ref.spacing), p.name
        assert np.allclose(v.origin, ref.origin, atol=1e-3), p.name
        assert v.modality == "CT", p.name
    for p in (nrrd_lps, nrrd_ras, mha, tmp_path / "ct.json"):
        v = load_volume(p)
        assert v.source_orientation == "RAS", p.name
        assert np.allclose(v.direction, ref.direction, atol=1e-6), p.name


# ----------------------------------------------------------------- orientation
def test_nifti_flipped_permuted_affine_loads_to_same_lps_array(tmp_path):
    rng = np.random.default_rng(0)
    nx, ny, nz = 5, 6, 7
    A = rng.integers(-1000, 1000, size=(nx, ny, nz)).astype(np.int16)
    aff_a = np.array([[2.0, 0, 0, 10], [0, 3.0, 0, -20], [0, 0, 4.0, 30], [0, 0, 0, 1]])  # RAS
    nib.save(nib.Nifti1Image(A, aff_a), tmp_path / "ras.nii")
    # B[a, b, c] = A[nx-1-b, c, a]
    B = np.ascontiguousarray(np.flip(A, 0).transpose(2, 0, 1))
    M = np.array([[0, -1, 0, nx - 1], [0, 0, 1, 0], [1, 0, 0, 0], [0, 0, 0, 1]], float)
    nib.save(nib.Nifti1Image(B, aff_a @ M), tmp_path / "perm.nii.gz")

    va, vb = load_volume(tmp_path / "ras.nii"), load_volume(tmp_path / "perm.nii.gz")
    expected = A[::-1, ::-1, :].transpose(2, 1, 0)  # RAS -> LPS: flip i, j; [z, y, x]
    assert np.array_equal(va.data, expected)
    assert np.array_equal(vb.data, expected)
    assert va.spacing == vb.spacing == (2.0, 3.0, 4.0)
    ras0 = aff_a @ [nx - 1, ny - 1, 0, 1]
    assert np.allclose(va.origin, (-ras0[0], -ras0[1], ras0[2]))
    assert np.allclose(vb.origin, va.origin)
    assert va.source_orientation == "RAS"
    assert vb.source_orientation == "".join(nib.aff2axcodes(aff_a @ M)) == "SLA"
    assert vb.source_orientation == "SLA"
    # direction keeps the file's own axes (LPS columns)
    assert np.allclose(vb.direction, (RAS_TO_LPS @ aff_a @ M)[:3, :3] / [4, 2, 3])


# ----------------------------------------------------------- synthetic DICOM
def _dicom_slice(path: Path, pixels: np.ndarray, ipp, *, series_uid: str, study_uid: str, instance: int,
                 iop=(1, 0, 0, 0, 1, 0), ps=(1.0, 1.0), slope=1.0, intercept=-1024.0, compress=False):
    """compress: False, True (JPEG 2000 lossless) or a (transfer syntax, encoding plugin) pair."""
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = CTImageStorage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID = CTImageStorage
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "CT"
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.InstanceNumber = instance
    ds.ImagePositionPatient = [float(x) for x in ipp]
    ds.ImageOrientationPatient = [float(x) for x in iop]
    ds.PixelSpacing = [float(ps[0]), float(ps[1])]
    ds.SliceThickness = 1.0
    ds.Rows, ds.Columns = pixels.shape
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 16
    ds.BitsStored = 16
    ds.HighBit = 15
    ds.PixelRepresentation = 0
    ds.RescaleSlope = slope
    ds.RescaleIntercept = intercept
    ds.PixelData = pixels.astype(np.uint16).tobytes()
    if compress:
        syntax, plugin = compress if isinstance(compress, tuple) else (JPEG2000Lossless, "pylibjpeg")
        ds.compress(syntax, encoding_plugin=plugin)
    ds.save_as(str(path), enforce_file_format=True)


def _plain_series(folder: Path, n=8, rows=10, cols=12, z0=-50.0, dz=2.5, slope=1.0, intercept=-1024.0,
                  series_uid=None, compress=False, seed=1):
    """Slice k has all pixels = 1000 + 10*k (+ a row/col pattern); written under shuffled names."""
    folder.mkdir(parents=True, exist_ok=True)
    series_uid = series_uid or generate_uid()
    study = generate_uid()
    rng = random.Random(seed)
    names = [f"img{rng.randrange(10**6):06d}_{i}" for i in range(n)]
    rng.shuffle(names)
    ks = list(range(n))
    rng.shuffle(ks)  # file order and instance numbers unrelated to position
    truth = np.zeros((n, rows, cols), np.float64)
    for idx, k in enumerate(ks):
        pix = 1000 + 10 * k + np.add.outer(np.arange(rows), 2 * np.arange(cols))
        truth[k] = pix * slope + intercept
        ext = ".dcm" if idx % 2 else ""
        _dicom_slice(folder / (names[idx] + ext), pix, (-30.0, -40.0, z0 + k * dz), series_uid=series_uid,
                     study_uid=study, instance=idx + 1, ps=(0.7, 0.6), slope=slope, intercept=intercept,
                     compress=compress)
    return truth


def test_dicom_sorting_by_position_and_rescale(tmp_path):
    truth = _plain_series(tmp_path / "s", slope=0.5, intercept=-1024.0)
    (tmp_path / "s" / "README.txt").write_text("not dicom")
    v = load_volume(tmp_path / "s")
    assert v.shape == (12, 10, 8)
    assert np.allclose(v.spacing, (0.6, 0.7, 2.5))
    assert np.allclose(v.origin, (-30.0, -40.0, -50.0))
    assert v.modality == "CT" and v.source_orientation == "LPS"
    assert v.data.dtype == np.float32  # slope 0.5 gives half-integers
    assert np.allclose(v.data, truth)


def test_dicom_sorted_along_normal_not_z(tmp_path):
    """Sagittal slices: the stack runs along x; z of every slice is the same."""
    folder = tmp_path / "sag"
    folder.mkdir()
    su, st = generate_uid(), generate_uid()
    order = [3, 0, 4, 1, 2]
    # rows along -z (superior->inferior), columns along +y (anterior->posterior): normal = (0,1,0)x(0,0,-1) = -x
    iop = (0, 1, 0, 0, 0, -1)
    for idx, k in enumerate(order):
        pix = np.full((6, 5), 100 + k, np.uint16)
        _dicom_slice(folder / f"f{idx}", pix, (10.0 - 2 * k, -5.0, 20.0), series_uid=su, study_uid=st,
                     instance=idx, iop=iop, intercept=0)
    v = load_volume(folder)
    # normal is -x (towards R): LPS x (Left) runs against slice index k -> data[..., x] = 100 + (4 - x)
    assert v.shape == (5, 5, 6)
    assert v.source_orientation == "PIR"
    assert np.array_equal(v.data[0, 0, :], 100 + np.arange(5)[::-1])
    assert np.allclose(v.origin, (10.0 - 8, -5.0, 20.0 - 5))


def _ramp(p):
    """Analytic phantom in LPS mm."""
    return 1000.0 + 2.0 * p[..., 0] + 3.0 * p[..., 1] + 5.0 * p[..., 2]


def test_dicom_gantry_tilt_and_irregular_spacing_resampled(tmp_path):
    """Axial slices, positions shifted in y by z*tan(15 deg), gaps 1 / 1.5 / 2.5 mm."""
    folder = tmp_path / "tilt"
    folder.mkdir()
    su, st = generate_uid(), generate_uid()
    rows, cols, ps = 24, 20, (0.9, 0.8)  # (row spacing along y, column spacing along x)
    tilt = np.deg2rad(15.0)
    gaps = [1.0, 1.5, 2.5, 1.0, 1.5, 2.5, 1.0, 1.5, 2.5]
    z = np.concatenate([[0.0], np.cumsum(gaps)]) - 60.0
    x0, y0 = -10.0, 5.0
    ipps = [(x0, y0 - (zk - z[0]) * np.tan(tilt), zk) for zk in z]
    idx = list(range(len(z)))
    random.Random(3).shuffle(idx)
    for n, k in enumerate(idx):
        px, py = x0 + np.arange(cols) * ps[1], ipps[k][1] + np.arange(rows) * ps[0]
        P = np.stack(np.broadcast_arrays(px[None, :], py[:, None], np.full((rows, cols), z[k])), axis=-1)
        pix = np.rint(_ramp(P)).astype(np.uint16)  # stored = HU + 1024 with intercept -1024
        _dicom_slice(folder / f"slice_{n:02d}.dcm", pix + 1024, ipps[k], series_uid=su, study_uid=st,
                     instance=n, ps=ps)
    v = load_volume(folder)

    dz = float(np.median(gaps))
    assert np.allclose(v.spacing, (0.8, 0.9, dz))
    shift = (z[-1] - z[0]) * np.tan(tilt)  # slices move towards anterior (-y) going up
    assert np.allclose(v.origin, (x0, y0 - shift, z[0]), atol=1e-6)
    nx, ny, nz = v.shape
    assert nx == cols
    assert ny == int(np.floor(((rows - 1) * ps[0] + shift) / ps[0] + 1e-6)) + 1
    assert nz == int(np.floor((z[-1] - z[0]) / dz + 1e-6)) + 1
    assert v.extent_mm[2] == pytest.approx(nz * dz)
    assert np.allclose(v.direction, np.eye(3))

    # voxel centres in LPS mm
    zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    P = np.stack([v.origin[0] + xx * v.spacing[0], v.origin[1] + yy * v.spacing[1],
                  v.origin[2] + zz * v.spacing[2]], axis=-1)
    # covered by every slice's footprint (conservative)
    y_lo = max(i[1] for i in ipps)
    y_hi = min(i[1] for i in ipps) + (rows - 1) * ps[0]
    covered = (P[..., 1] >= y_lo) & (P[..., 1] <= y_hi)
    assert covered.sum() > 0.3 * covered.size
    err = np.abs(v.data[covered] - _ramp(P[covered]))
    assert err.max() < 0.6  # only the integer rounding of the stored pixels
    # a voxel that no slice covers holds the fill value (series minimum):
    # the top-front corner lies in front of every slice below it
    assert v.data[0, 0, 0] == v.data.min()
    # ignoring the tilt would put the top slice off by 3 HU/mm * shift
    assert 3 * shift > 5


def test_dicom_tilted_orientation_resampled(tmp_path):
    """Gantry tilt expressed in the orientation: rows/cols tilted 12 deg about x,
    slices stacked straight along z (so positions are off the slice normal)."""
    folder = tmp_path / "tilt2"
    folder.mkdir()
    su, st = generate_uid(), generate_uid()
    t = np.deg2rad(12.0)
    r = np.array([1.0, 0, 0])
    c = np.array([0.0, np.cos(t), np.sin(t)])
    rows, cols, ps = 30, 16, (1.0, 1.0)
    z = np.array([0.0, 2.0, 3.0, 5.0, 7.5, 9.0, 11.0])
    for k, zk in enumerate(z):
        p0 = np.array([-8.0, -15.0, zk])
        P = p0 + np.arange(rows)[:, None, None] * c * ps[0] + np.arange(cols)[None, :, None] * r * ps[1]
        pix = np.rint(_ramp(P)).astype(np.uint16)
        _dicom_slice(folder / f"{k}", pix + 1024, p0, series_uid=su, study_uid=st, instance=k,
                     iop=(*r, *c), ps=ps)
    v = load_volume(folder)
    n = np.cross(r, c)
    assert np.allclose(v.direction, np.stack([r, c, n], axis=1))
    gaps_n = np.diff(z) * n[2]
    assert v.spacing == pytest.approx((1.0, 1.0, float(np.median(gaps_n))))
    nx, ny, nz = v.shape
    zz, yy, xx = np.meshgrid(np.arange(nz), np.arange(ny), np.arange(nx), indexing="ij")
    D = v.direction * np.asarray(v.spacing)[None, :]
    P = np.asarray(v.origin) + np.stack([xx, yy, zz], axis=-1) @ D.T  # file axes == LPS axes order here
    # points inside every slice's footprint: v within [max start, min end] along c
    starts = np.array([np.array([-8.0, -15.0, zk]) @ c for zk in z])
    vv = (P - 0) @ c
    covered = (vv >= starts.max()) & (vv <= starts.min() + (rows - 1) * ps[0])
    assert covered.sum() > 0.3 * covered.size
    assert np.abs(v.data[covered] - _ramp(P[covered])).max() < 0.6


def test_dicom_irregular_spacing_without_tilt(tmp_path):
    folder = tmp_path / "irr"
    folder.mkdir()
    su, st = generate_uid(), generate_uid()
    z = np.array([0.0, 1.0, 3.0, 4.0, 6.5, 7.5])
    for k, zk in enumerate(z):
        _dicom_slice(folder / f"s{k}", np.full((4, 4), int(100 + 10 * zk), np.uint16), (0, 0, zk),
                     series_uid=su, study_uid=st, instance=k, intercept=0)
    v = load_volume(folder)
    assert v.spacing[2] == pytest.approx(1.0)  # median of the gaps 1, 2, 1, 2.5, 1
    assert v.shape == (4, 4, 8)  # 0 .. 7 mm of the 0 .. 7.5 mm stack
    assert v.origin == pytest.approx((0.0, 0.0, 0.0))
    assert np.allclose(v.data[:, 0, 0], 100 + 10 * np.arange(8))  # linear in z: exact


def test_dicom_zipped_series(tmp_path):
    truth = _plain_series(tmp_path / "s", n=5)
    z = tmp_path / "study.zip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        for f in (tmp_path / "s").iterdir():
            zf.write(f, f"a/b/c/{f.name}")
    v = load_volume(z)
    assert v.data.dtype == np.int16
    assert np.array_equal(v.data, truth)


def test_dicom_jpeg2000_synthetic(tmp_path):
    truth = _plain_series(tmp_path / "j2k", n=3, rows=40, cols=36, compress=True)
    f = next((tmp_path / "j2k").iterdir())
    assert pydicom.dcmread(f).file_meta.TransferSyntaxUID == JPEG2000Lossless
    v = load_volume(tmp_path / "j2k")
    assert np.array_equal(v.data, truth)


def test_dicom_jpeg_ls_synthetic(tmp_path):
    """JPEG-LS lossless, as clinical archives store it: encoded with CharLS
    (pyjpegls), decoded by the loader through pydicom's pixel plugins."""
    pytest.importorskip("jpeg_ls")
    from pydicom.uid import JPEGLSLossless

    truth = _plain_series(tmp_path / "jls", n=3, rows=40, cols=36, compress=(JPEGLSLossless, "pyjpegls"))
    f = next((tmp_path / "jls").iterdir())
    assert pydicom.dcmread(f).file_meta.TransferSyntaxUID == JPEGLSLossless
    v = load_volume(tmp_path / "jls")
    assert np.array_equal(v.data, truth)


def test_dicom_mixed_series_rejected(tmp_path):
    _plain_series(tmp_path / "m", n=3, seed=1)
    _plain_series(tmp_path / "m", n=3, z0=0.0, seed=2)
    with pytest.raises(VolumeError, match="mixed series"):
        load_volume(tmp_path / "m")


def test_dicom_mixed_sizes_and_orientation_rejected(tmp_path):
    su, st = generate_uid(), generate_uid()
    a = tmp_path / "sizes"
    a.mkdir()
    _dicom_slice(a / "1", np.zeros((4, 4)), (0, 0, 0), series_uid=su, study_uid=st, instance=1)
    _dicom_slice(a / "2", np.zeros((4, 5)), (0, 0, 1), series_uid=su, study_uid=st, instance=2)
    with pytest.raises(VolumeError, match="rows/columns"):
        load_volume(a)
    b = tmp_path / "orient"
    b.mkdir()
    _dicom_slice(b / "1", np.zeros((4, 4)), (0, 0, 0), series_uid=su, study_uid=st, instance=1)
    _dicom_slice(b / "2", np.zeros((4, 4)), (0, 0, 1), series_uid=su, study_uid=st, instance=2,
                 iop=(1, 0, 0, 0, 0, -1))
    with pytest.raises(VolumeError, match="orientations"):
        load_volume(b)


# ------------------------------------------------------------------ zips
def test_zip_of_mhd_raw_json_and_nifti(tmp_path, monkeypatch):
    arr = np.arange(4 * 5 * 6, dtype=np.int16).reshape(6, 5, 4)  # [z, y, x]
    im = sitk.GetImageFromArray(arr)
    im.SetSpacing((1.5, 2.0, 2.5))
    sitk.WriteImage(im, str(tmp_path / "vol.mhd"))
    (tmp_path / "r.raw").write_bytes(arr.tobytes())
    (tmp_path / "r.json").write_text(json.dumps({"shape": [4, 5, 6], "dtype": "int16", "byte_order": "little",
                                                  "spacing": [1.5, 2.0, 2.5]}))
    nib.save(nib.Nifti1Image(arr.transpose(2, 1, 0), np.diag([-1.5, -2.0, 2.5, 1])), tmp_path / "n.nii.gz")
    zips = {}
    for key, members in {"mhd": ["vol.mhd", "vol.raw"], "raw": ["r.raw", "r.json"], "nii": ["n.nii.gz"]}.items():
        zips[key] = tmp_path / f"{key}.zip"
        with zipfile.ZipFile(zips[key], "w") as zf:
            for m in members:
                zf.write(tmp_path / m, f"inner/{m}")
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    for key, z in zips.items():
        v = load_volume(z)
        assert np.array_equal(v.data, arr), key
        assert v.spacing == (1.5, 2.0, 2.5), key
        assert list(scratch.iterdir()) == [], "extracted files must be cleaned up"


# --------------------------------------------------------------- bad files
def _nifti(tmp_path, name="v.nii.gz", shape=(40, 40, 40), dtype=np.int16):
    data = np.random.default_rng(0).integers(0, 1000, size=shape).astype(dtype)
    p = tmp_path / name
    nib.save(nib.Nifti1Image(data, np.eye(4)), p)
    return p


def test_bad_truncated_nifti_gz(tmp_path):
    p = _nifti(tmp_path)
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(p)


def test_bad_truncated_nifti(tmp_path):
    p = _nifti(tmp_path, "v.nii")
    b = p.read_bytes()
    p.write_bytes(b[: len(b) // 2])
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(p)


def test_bad_truncated_raw(tmp_path):
    (tmp_path / "t.raw").write_bytes(b"\0" * (10 * 10 * 9 * 2))
    (tmp_path / "t.json").write_text(json.dumps({"shape": [10, 10, 10], "dtype": "uint16", "byte_order": "big",
                                                  "spacing": [1, 1, 1]}))
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "t.json")
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "t.raw")


def test_bad_truncated_mhd_and_nrrd(tmp_path):
    im = sitk.GetImageFromArray(np.zeros((10, 10, 10), np.int16))
    sitk.WriteImage(im, str(tmp_path / "m.mhd"))
    (tmp_path / "m.raw").write_bytes((tmp_path / "m.raw").read_bytes()[:500])
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "m.mhd")
    nrrd.write(str(tmp_path / "n.nrrd"), np.zeros((10, 10, 10), np.int16), {"encoding": "raw"})
    b = (tmp_path / "n.nrrd").read_bytes()
    (tmp_path / "n.nrrd").write_bytes(b[:-1000])
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "n.nrrd")


@pytest.mark.parametrize("name", ["g.nii", "g.nii.gz", "g.nrrd", "g.nhdr", "g.mhd", "g.mha", "g.zip", "g.json"])
def test_bad_garbage_headers(tmp_path, name):
    p = tmp_path / name
    p.write_bytes(bytes(np.random.default_rng(1).integers(0, 256, 3000, dtype=np.uint8)))
    with pytest.raises(VolumeError, match="header|not a valid"):
        load_volume(p)


def test_bad_unsupported_dtypes(tmp_path):
    c = tmp_path / "c.nii"
    nib.save(nib.Nifti1Image(np.zeros((4, 4, 4), np.complex64), np.eye(4)), c)
    with pytest.raises(VolumeError, match="unsupported data type"):
        load_volume(c)
    rgb = tmp_path / "rgb.nii"
    rgb_arr = np.zeros((4, 4, 4), dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    nib.save(nib.Nifti1Image(rgb_arr, np.eye(4)), rgb)
    with pytest.raises(VolumeError, match="unsupported data type"):
        load_volume(rgb)
    vec = sitk.GetImageFromArray(np.zeros((4, 4, 4, 3), np.float32), isVector=True)
    sitk.WriteImage(vec, str(tmp_path / "vec.mha"))
    with pytest.raises(VolumeError, match="unsupported data type"):
        load_volume(tmp_path / "vec.mha")
    nrrd.write(str(tmp_path / "vec.nrrd"), np.zeros((3, 4, 4, 4), np.float32))
    with pytest.raises(VolumeError, match="vector"):
        load_volume(tmp_path / "vec.nrrd")
    (tmp_path / "d.raw").write_bytes(b"\0" * 64 * 16)
    for bad in ("float128", "bogus", "complex64"):
        (tmp_path / "d.json").write_text(json.dumps({"shape": [4, 4, 4], "dtype": bad, "spacing": [1, 1, 1]}))
        with pytest.raises(VolumeError, match="unsupported dtype"):
            load_volume(tmp_path / "d.json")


@pytest.mark.parametrize("shape", [[100000, 100000, 100000], [2048, 2048, 4000], [0, 5, 5], [-3, 5, 5],
                                   [5, 5], [1.5, 2, 2]])
def test_bad_absurd_dimensions_json(tmp_path, shape):
    (tmp_path / "a.raw").write_bytes(b"\0" * 100)
    (tmp_path / "a.json").write_text(json.dumps({"shape": shape, "dtype": "uint8", "spacing": [1, 1, 1]}))
    with pytest.raises(VolumeError, match="dimensions"):
        load_volume(tmp_path / "a.json")


def test_bad_absurd_dimensions_headers_not_allocated(tmp_path):
    hdr = nib.Nifti1Header()
    hdr.set_data_shape((4000, 4000, 4000))
    hdr.set_data_dtype(np.int16)
    hdr["vox_offset"] = 352
    p = tmp_path / "huge.nii"
    p.write_bytes(hdr.binaryblock + b"\0" * 4 + b"\0" * 1000)
    with pytest.raises(VolumeError, match="absurd dimensions"):
        load_volume(p)
    hdr.set_data_shape((2000, 2000, 2000))  # under the voxel limit, but not in a tiny gz file
    with gzip.open(tmp_path / "big.nii.gz", "wb") as fh:
        fh.write(hdr.binaryblock + b"\0" * 4 + b"\0" * 1000)
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "big.nii.gz")
    (tmp_path / "h.nhdr").write_text("NRRD0004\ntype: short\ndimension: 3\nsizes: 3000 3000 3000\n"
                                      "encoding: raw\ndata file: h.raw\n")
    (tmp_path / "h.raw").write_bytes(b"\0" * 100)
    with pytest.raises(VolumeError, match="absurd dimensions"):
        load_volume(tmp_path / "h.nhdr")
    (tmp_path / "h.mhd").write_text("NDims = 3\nDimSize = 2000 2000 1000\nElementType = MET_SHORT\n"
                                     "ElementDataFile = h.raw\n")
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "h.mhd")


def test_bad_empty_inputs_unknown_extension_missing(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(VolumeError, match="empty"):
        load_volume(tmp_path / "empty")
    with zipfile.ZipFile(tmp_path / "empty.zip", "w"):
        pass
    with pytest.raises(VolumeError, match="empty"):
        load_volume(tmp_path / "empty.zip")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("hello")
    with pytest.raises(VolumeError, match="no DICOM"):
        load_volume(tmp_path / "notes")
    (tmp_path / "x.xyz").write_text("hello")
    with pytest.raises(VolumeError, match="unknown file type"):
        load_volume(tmp_path / "x.xyz")
    with pytest.raises(VolumeError, match="no such"):
        load_volume(tmp_path / "missing.nii")
    (tmp_path / "lonely.raw").write_bytes(b"\0" * 8)
    with pytest.raises(VolumeError, match="sidecar"):
        load_volume(tmp_path / "lonely.raw")


def test_bad_zip_path_traversal(tmp_path):
    z = tmp_path / "evil.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.writestr("ok/a.nii", b"x")
        zf.writestr("../../escape.txt", b"x")
    with pytest.raises(VolumeError, match="traversal"):
        load_volume(z)
    assert not (tmp_path.parent / "escape.txt").exists()


def test_bad_zip_several_volumes(tmp_path):
    a = _nifti(tmp_path, "a.nii.gz", shape=(3, 3, 3))
    b = _nifti(tmp_path, "b.nii.gz", shape=(3, 3, 3))
    z = tmp_path / "two.zip"
    with zipfile.ZipFile(z, "w") as zf:
        zf.write(a, a.name)
        zf.write(b, b.name)
    with pytest.raises(VolumeError, match="several volumes"):
        load_volume(z)


def test_bad_truncated_dicom(tmp_path):
    _plain_series(tmp_path / "s", n=3, rows=40, cols=36)
    f = sorted((tmp_path / "s").iterdir())[0]
    f.write_bytes(f.read_bytes()[:-500])
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "s")
    f.write_bytes(f.read_bytes()[:400])  # cut inside the header: an error, not a silently missing slice
    with pytest.raises(VolumeError, match="truncated"):
        load_volume(tmp_path / "s")


def test_volume_error_is_value_error():
    assert issubclass(VolumeError, ValueError)
