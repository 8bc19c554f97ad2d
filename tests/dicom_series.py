"""DICOM series for the DICOMweb tests and benchmark, written with pydicom.

* `series_from_nifti`: a CT series from a NIfTI volume (the CT head), one
  uncompressed slice per file, with a patient name, ID and birth date that
  must never reach a log, a metric or an error message (`PHI`).
* `totalseg_series`: the TotalSegmentator CT slices (JPEG 2000, kept
  compressed) with the Study/Series/SOP Instance UIDs that their anonymised
  headers lack (Orthanc refuses instances without them).
* `synthetic_series`: an nx x ny x nz CT phantom (the benchmark's 512x512x400).
* `single_xray`, `with_localizer`: series that are not volumes, or hold one
  image that does not belong to the stack.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

PHI = {"PatientName": "Doe^Jane^Q", "PatientID": "PHI-7781234", "PatientBirthDate": "19450317"}
"""Identifying header values of the CT head series (the leak checks search for these)."""


def _uid(seed: str) -> str:
    from pydicom.uid import generate_uid

    return generate_uid(entropy_srcs=[seed])


def _slice(meta_uid: str, *, study: str, series: str, k: int, rows: int, cols: int, pixels: np.ndarray,
           position, orientation, spacing, thickness: float, modality: str = "CT",
           sop_class: str | None = None, image_type=("ORIGINAL", "PRIMARY", "AXIAL"),
           patient: dict | None = None, description: str = "", series_number: int = 1):
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import CTImageStorage, ExplicitVRLittleEndian

    sop_class = sop_class or CTImageStorage
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = meta_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset("", {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID = sop_class, meta_uid
    ds.StudyInstanceUID, ds.SeriesInstanceUID = study, series
    ds.Modality, ds.SeriesNumber, ds.InstanceNumber = modality, series_number, k + 1
    ds.SeriesDescription, ds.StudyDescription = description, "voxlight test study"
    ds.StudyDate, ds.StudyTime, ds.StudyID, ds.AccessionNumber = "20240102", "101500", "1", "ACC1"
    for key, value in (patient or {"PatientName": "", "PatientID": ""}).items():
        setattr(ds, key, value)
    ds.ImageType = list(image_type)
    if position is not None:
        ds.ImagePositionPatient = [float(v) for v in position]
        ds.ImageOrientationPatient = [float(v) for v in orientation]
    ds.PixelSpacing = [float(spacing[0]), float(spacing[1])]
    ds.SliceThickness = float(thickness)
    ds.Rows, ds.Columns = rows, cols
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 1
    ds.RescaleSlope, ds.RescaleIntercept, ds.RescaleType = 1.0, 0.0, "HU"
    ds.PixelData = np.ascontiguousarray(pixels, dtype="<i2").tobytes()
    return ds


def _save(ds, path: Path) -> Path:
    ds.save_as(str(path), enforce_file_format=True)
    return path


def series_from_nifti(nifti: Path, out: Path, *, patient: dict | None = None, seed: str = "cthead") -> dict:
    """One CT slice file per NIfTI k-plane, geometry from the NIfTI affine (RAS -> LPS).

    Returns {"study", "series", "files"}.  Column index = NIfTI i, row index = j.
    """
    import nibabel as nib

    img = nib.load(str(nifti))
    data = np.asarray(img.dataobj)
    aff = np.diag([-1.0, -1.0, 1.0, 1.0]) @ img.affine  # LPS
    ni, nj, nk = data.shape
    di, dj, dk = (float(np.linalg.norm(aff[:3, a])) for a in range(3))
    orientation = np.concatenate([aff[:3, 0] / di, aff[:3, 1] / dj])
    study, series = _uid(seed + "-study"), _uid(seed + "-series")
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for k in range(nk):
        ds = _slice(_uid(f"{seed}-{k}"), study=study, series=series, k=k, rows=nj, cols=ni,
                    pixels=data[:, :, k].T, position=(aff @ [0, 0, k, 1])[:3], orientation=orientation,
                    spacing=(dj, di), thickness=dk, patient=PHI if patient is None else patient,
                    description="Head 2.0")
        files.append(_save(ds, out / f"IM{k:04d}.dcm"))
    return {"study": study, "series": series, "files": files}


def totalseg_series(src: Path, out: Path, seed: str = "totalseg") -> dict:
    """Copies of the TotalSegmentator slices with UIDs set; pixel data stays JPEG 2000."""
    import pydicom

    study, series = _uid(seed + "-study"), _uid(seed + "-series")
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for f in sorted(src.iterdir()):
        ds = pydicom.dcmread(str(f))
        ds.StudyInstanceUID, ds.SeriesInstanceUID = study, series
        ds.SOPInstanceUID = ds.file_meta.MediaStorageSOPInstanceUID
        files.append(_save(ds, out / f.name))
    return {"study": study, "series": series, "files": files}


def synthetic_series(out: Path, nx: int = 512, ny: int = 512, nz: int = 400, seed: str = "synthetic",
                     spacing=(0.7, 0.7), gap: float = 1.0) -> dict:
    """A CT-like phantom: an ellipsoid of soft tissue in air with a bone shell and a dense core."""
    study, series = _uid(seed + "-study"), _uid(seed + "-series")
    out.mkdir(parents=True, exist_ok=True)
    y, x = np.mgrid[0:ny, 0:nx].astype(np.float32)
    x, y = (x - nx / 2) / (0.45 * nx), (y - ny / 2) / (0.4 * ny)
    files = []
    for k in range(nz):
        z = (k - nz / 2) / (0.48 * nz)
        r = np.sqrt(x * x + y * y + z * z)
        img = np.full((ny, nx), -1000, np.int16)
        img[r < 1.0] = 1200
        img[r < 0.92] = 40
        img[r < 0.3] = 700
        files.append(_save(_slice(_uid(f"{seed}-{k}"), study=study, series=series, k=k, rows=ny, cols=nx,
                                  pixels=img, position=(0.0, 0.0, gap * k), orientation=(1, 0, 0, 0, 1, 0),
                                  spacing=spacing, thickness=gap, description="synthetic"),
                           out / f"IM{k:04d}.dcm"))
    return {"study": study, "series": series, "files": files}


def single_xray(out: Path, seed: str = "xray") -> dict:
    """One digital X-ray (DX) image: a series that is not a volume."""
    from pydicom.uid import DigitalXRayImageStorageForPresentation

    study, series = _uid(seed + "-study"), _uid(seed + "-series")
    out.mkdir(parents=True, exist_ok=True)
    px = (np.arange(64 * 64, dtype=np.int16).reshape(64, 64) % 400)
    ds = _slice(_uid(seed + "-0"), study=study, series=series, k=0, rows=64, cols=64, pixels=px,
                position=None, orientation=None, spacing=(0.2, 0.2), thickness=1.0, modality="DX",
                sop_class=DigitalXRayImageStorageForPresentation, image_type=("ORIGINAL", "PRIMARY"),
                description="chest PA")
    return {"study": study, "series": series, "files": [_save(ds, out / "DX0.dcm")]}


def small_stack(out: Path, *, seed: str, n: int = 12, extra: str | None = None, tilt_deg: float = 0.0,
                gaps_mm=None) -> dict:
    """A 48x48xn CT stack, 2 mm apart; `extra` adds one image that does not belong to it:
    "localizer" (ImageType LOCALIZER, coronal) or "oblique" (a coronal slice with no flag).
    `tilt_deg`: a gantry tilt (each slice shifted along the column direction by gap x tan(tilt));
    `gaps_mm`: the n-1 gaps between slices instead of 2 mm each."""
    study, series = _uid(seed + "-study"), _uid(seed + "-series")
    out.mkdir(parents=True, exist_ok=True)
    z = np.concatenate([[0.0], np.cumsum(gaps_mm)]) if gaps_mm is not None else 2.0 * np.arange(n)
    files = []
    for k in range(n):
        px = np.full((48, 48), -1000, np.int16)
        px[10:38, 10:38] = 100 + 20 * k
        position = (0, z[k] * np.tan(np.radians(tilt_deg)), z[k])
        files.append(_save(_slice(_uid(f"{seed}-{k}"), study=study, series=series, k=k, rows=48, cols=48,
                                  pixels=px, position=position, orientation=(1, 0, 0, 0, 1, 0),
                                  spacing=(1.0, 1.0), thickness=2.0), out / f"IM{k:04d}.dcm"))
    if extra:
        kind = ("ORIGINAL", "PRIMARY", "LOCALIZER") if extra == "localizer" else ("ORIGINAL", "PRIMARY", "AXIAL")
        px = np.full((48, 48), 50, np.int16)
        files.append(_save(_slice(_uid(seed + "-extra"), study=study, series=series, k=n, rows=48, cols=48,
                                  pixels=px, position=(0, 0, 0), orientation=(1, 0, 0, 0, 0, -1),
                                  spacing=(1.0, 1.0), thickness=2.0, image_type=kind),
                           out / "EXTRA.dcm"))
    return {"study": study, "series": series, "files": files}
