"""DICOM series (a folder of single-frame slices, any nesting, any file names)
via pydicom; compressed transfer syntaxes are decoded by the pylibjpeg
plugins (JPEG 2000, JPEG-LS, JPEG).

* Slices are sorted by their position along the slice normal
  (ImagePositionPatient . (row x col)), never by name or z.
* RescaleSlope/Intercept are applied per slice (CT -> HU).
* One series only: different SeriesInstanceUID, matrix size, orientation or
  pixel spacing is rejected.
* A regular stack (equal gaps, positions along the normal) keeps its grid.
  Gantry tilt (positions offset in the slice plane) or non-uniform gaps are
  resampled -- linear in the slice plane between neighbouring slices and
  linear across slices, i.e. trilinear on the acquired (sheared) grid -- onto
  a regular grid with axes row, col, normal, in-plane spacing and the median
  gap, covering the union of the slices.  Voxels that no slice covers get the
  series' minimum value.

`load_dicom` is three steps that the DICOMweb fetch (voxlight.service.dicomweb)
shares: `plan_series` checks and sorts the headers, `decode_slice` decodes each
slice into a `SliceStack` (rescaled, int16 where that is exact), `build_volume` makes the LPS volume (resampling if needed).
"""
from __future__ import annotations

import hashlib

import os
import threading
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pydicom
from pydicom.errors import InvalidDicomError

from ..volume import MAX_DIM, MAX_VOXELS, Volume, VolumeError
from ._common import check_dims, check_time, finish, name_of, reason, value_of, volume_name

# Geometry tolerances, as fractions of a voxel.
POS_TOL = 0.02
DIR_TOL = 1e-4
_DICOMDIR_UID = "1.2.840.10008.1.3.10"


def looks_like_dicom(head: bytes) -> bool:
    """Whether a file's first 132 bytes can start DICOM: the preamble and 'DICM', or (old
    files without it) a data set opening with a group 0002 or 0008 element, little endian."""
    if len(head) >= 132 and head[128:132] == b"DICM":
        return True
    if len(head) < 8 or head[0:2] not in (b"\x02\x00", b"\x08\x00"):
        return False
    vr = head[4:6]
    explicit = vr.isalpha() and vr.isupper()
    return explicit or int.from_bytes(head[4:8], "little") < (1 << 16)  # implicit VR: a short length


def _read_header(path: Path):
    """A dataset without pixel data, or None when the file is not DICOM (told from its first
    bytes: pydicom would walk a large non-DICOM file for minutes).
    A file with the DICM preamble that does not parse is an error, not a skip."""
    check_time()
    try:
        with open(path, "rb") as fh:
            if not looks_like_dicom(fh.read(132)):
                return None
    except OSError:
        return None
    try:
        return pydicom.dcmread(str(path), stop_before_pixels=True)
    except InvalidDicomError:
        pass  # no preamble: maybe a raw data set
    except Exception as e:
        if is_dicom_file(path):
            raise VolumeError(f"{name_of(path)}: corrupt or truncated DICOM file (bad header): {reason(e)}") from None
        return None
    try:
        ds = pydicom.dcmread(str(path), stop_before_pixels=True, force=True)
        # A forced read of a random file yields junk: require image attributes.
        if "Rows" in ds and "Columns" in ds and ("SOPClassUID" in ds or "ImagePositionPatient" in ds):
            return ds
    except Exception:
        pass
    return None


def _walk(folder: Path) -> list[Path]:
    files = []
    for root, dirs, names in os.walk(folder):
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and d != "__MACOSX")
        for n in sorted(names):
            if n.startswith("."):
                continue
            p = Path(root) / n
            if p.is_file() and not p.is_symlink():
                files.append(p)
    return files


def _floats(value, n: int, what: str, where: str) -> np.ndarray:
    try:
        arr = np.asarray([float(v) for v in value], float)
    except (TypeError, ValueError):
        raise VolumeError(f"{name_of(where)}: invalid {what} {value_of(value)}") from None
    if arr.size != n or not np.all(np.isfinite(arr)):
        raise VolumeError(f"{name_of(where)}: invalid {what} {value_of(value)}")
    return arr


def is_dicom_file(path: Path) -> bool:
    try:
        with open(path, "rb") as fh:
            head = fh.read(132)
        return len(head) == 132 and head[128:132] == b"DICM"
    except OSError:
        return False


def load_dicom_file(path: Path, name: str) -> Volume:
    """One DICOM file (a single-slice series or a multi-frame image)."""
    return load_dicom([path], name)


def load_dicom(paths: list[Path] | Path, name: str) -> Volume:
    if isinstance(paths, Path):
        where = paths.name or str(paths)
        files = _walk(paths) if paths.is_dir() else [paths]
    else:
        files = list(paths)
        where = name
    if not files:
        raise VolumeError(f"{name_of(where)}: empty folder, no DICOM files")

    headers = []
    skipped: list[tuple[Path, str]] = []
    for f in files:
        ds = _read_header(f)
        if ds is None:
            continue
        msc = str(getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", "") or "")
        if msc == _DICOMDIR_UID or "Rows" not in ds or "Columns" not in ds:
            skipped.append((f, msc))  # DICOMDIR, structured reports, presentation states, ... or cut files
            continue
        headers.append((f, ds))
    if not headers:
        raise VolumeError(f"{name_of(where)}: no DICOM image files found ({len(files)} files, none readable as DICOM images)")
    image_classes = {str(getattr(getattr(ds, "file_meta", None), "MediaStorageSOPClassUID", "") or "")
                     for _, ds in headers} - {""}
    for f, msc in skipped:
        if msc in image_classes:
            raise VolumeError(f"{name_of(f)}: corrupt or truncated DICOM file (image without Rows/Columns)")

    plan = plan_series([(f.name, ds) for f, ds in headers], where)
    paths_by_label = {f.name: f for f, _ in headers}
    stack = SliceStack(plan.n, plan.rows, plan.cols)
    for k, (label, hdr) in enumerate(plan.items):
        check_time()
        try:
            ds = pydicom.dcmread(str(paths_by_label[label]), force=True)
        except MemoryError:
            raise VolumeError(f"{name_of(where)}: volume too large for memory") from None
        except Exception as e:
            raise VolumeError(f"{name_of(label)}: cannot read the DICOM file: {reason(e)} (truncated file)") from None
        stack.put(k, *decode_slice(ds, label, plan.rows, plan.cols, transfer_syntax=_transfer_syntax(hdr)))
    return build_volume(plan, stack.data, name)


def _transfer_syntax(ds):
    return getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None)


def is_localizer(ds) -> bool:
    """ImageType says LOCALIZER: a scout that sometimes shares a series with the axial stack."""
    it = ds.get("ImageType", [])
    it = [str(x).upper() for x in (it if isinstance(it, (list, tuple, pydicom.multival.MultiValue)) else [it])]
    return "LOCALIZER" in it


@dataclass
class SeriesPlan:
    """The slices of one series, checked and sorted along the slice normal, before any pixel is decoded.

    `items` are (label, header) in stack order; `localizers` counts the scouts left out.
    """

    where: str
    items: list
    rows: int
    cols: int
    r: np.ndarray
    c: np.ndarray
    normal: np.ndarray
    di: float
    dj: float
    pos: np.ndarray
    s: np.ndarray
    modality: str | None
    localizers: int = 0

    @property
    def n(self) -> int:
        return len(self.items)

    @property
    def voxels(self) -> int:
        return self.n * self.rows * self.cols


def plan_series(headers: list, where: str) -> SeriesPlan:
    """Check that (label, dataset) headers form one stack of slices and sort them; raises VolumeError.

    The datasets need only their header attributes (no pixel data): uploads read
    them from the files, DICOMweb from the series' WADO-RS metadata.
    """
    if not headers:
        raise VolumeError(f"{name_of(where)}: no DICOM image found")
    non_loc = [(f, ds) for f, ds in headers if not is_localizer(ds)]
    localizers = len(headers) - len(non_loc) if non_loc else 0
    if non_loc:
        headers = non_loc

    series = {str(ds.get("SeriesInstanceUID", "")) for _, ds in headers}
    if len(series) > 1:
        raise VolumeError(
            f"{name_of(where)}: mixed series: {len(series)} different SeriesInstanceUIDs in one input; "
            f"give one series per folder/zip"
        )
    sizes = {(int(ds.Rows), int(ds.Columns)) for _, ds in headers}
    if len(sizes) > 1:
        raise VolumeError(f"{name_of(where)}: mixed series: slices have different rows/columns {sorted(sizes)}")
    rows, cols = sizes.pop()
    spp = {int(ds.get("SamplesPerPixel", 1)) for _, ds in headers}
    if spp != {1}:
        raise VolumeError(f"{name_of(where)}: unsupported data type: colour/RGB DICOM (SamplesPerPixel {sorted(spp)})")
    frames = {int(ds.get("NumberOfFrames", 1) or 1) for _, ds in headers}
    if frames != {1}:
        raise VolumeError(f"{name_of(where)}: multi-frame DICOM (NumberOfFrames {sorted(frames)}) is not supported; "
                          f"use single-frame slices")
    n = len(headers)
    check_dims((cols, rows, n), where)

    # --- geometry ---------------------------------------------------------
    first = headers[0][1]
    have_geom = all("ImagePositionPatient" in ds and "ImageOrientationPatient" in ds for _, ds in headers)
    ps = first.get("PixelSpacing") or first.get("ImagerPixelSpacing") or [1.0, 1.0]
    ps = _floats(ps, 2, "PixelSpacing", where)
    if np.any(ps <= 0):
        raise VolumeError(f"{name_of(where)}: invalid PixelSpacing {ps.tolist()}")
    for f, ds in headers[1:]:
        other = ds.get("PixelSpacing") or ds.get("ImagerPixelSpacing") or [1.0, 1.0]
        if not np.allclose(_floats(other, 2, "PixelSpacing", f), ps, rtol=1e-4, atol=1e-5):
            raise VolumeError(f"{name_of(where)}: mixed series: slices have different PixelSpacing")
    dj, di = float(ps[0]), float(ps[1])  # row spacing (between rows), column spacing

    if have_geom:
        iop = _floats(first.ImageOrientationPatient, 6, "ImageOrientationPatient", where)
        r, c = iop[:3], iop[3:]
        if np.linalg.norm(r) < 1e-6 or np.linalg.norm(c) < 1e-6:
            raise VolumeError(f"{name_of(where)}: invalid ImageOrientationPatient {iop.tolist()}")
        r = r / np.linalg.norm(r)
        c = c - r * float(r @ c)
        c = c / np.linalg.norm(c)
        for f, ds in headers[1:]:
            o = _floats(ds.ImageOrientationPatient, 6, "ImageOrientationPatient", f)
            o = np.concatenate([o[:3] / np.linalg.norm(o[:3]), o[3:] / np.linalg.norm(o[3:])])
            if np.max(np.abs(o - np.concatenate([r, c]))) > 1e-3:
                raise VolumeError(f"{name_of(where)}: mixed series: slices have different orientations (ImageOrientationPatient)")
        normal = np.cross(r, c)
        pos = np.stack([_floats(ds.ImagePositionPatient, 3, "ImagePositionPatient", f) for f, ds in headers])
        s = pos @ normal
        order = np.argsort(s, kind="stable")
    else:
        # No patient geometry: instance order, nominal gap, axial LPS axes.
        r, c, normal = np.eye(3)
        order = np.argsort([int(ds.get("InstanceNumber", i) or i) for i, (_, ds) in enumerate(headers)], kind="stable")
        gap = float(first.get("SpacingBetweenSlices") or first.get("SliceThickness") or 1.0)
        gap = gap if gap > 0 else 1.0
        pos = np.stack([normal * k * gap for k in range(n)])[np.argsort(order)]
        s = pos @ normal

    headers = [headers[i] for i in order]
    pos = pos[order]
    s = s[order]
    if n > 1:
        gaps = np.diff(s)
        dz_min = max(di, dj) * 1e-3
        if np.any(gaps < dz_min):
            raise VolumeError(
                f"{name_of(where)}: mixed series: two slices at the same position (duplicate or multiple acquisitions)"
            )
    modality = str(first.get("Modality", "") or "").strip().upper() or None
    return SeriesPlan(where, headers, rows, cols, r, c, normal, di, dj, pos, s, modality, localizers)


def decode_slice(ds, label: str, rows: int, cols: int, transfer_syntax=None):
    """One slice's stored pixels, decoded (any transfer syntax pydicom's plugins read), with its
    RescaleSlope and RescaleIntercept; raises VolumeError."""
    ts = transfer_syntax or _transfer_syntax(ds)
    try:
        px = ds.pixel_array
    except MemoryError:
        raise VolumeError(f"{name_of(label)}: volume too large for memory") from None
    except Exception as e:
        tsname = f"{ts.name} " if ts is not None and hasattr(ts, "name") else ""
        raise VolumeError(
            f"{name_of(label)}: cannot decode DICOM pixel data ({tsname}{ts}): {reason(e)} "
            f"(truncated file or missing decoder)"
        ) from None
    if px.shape != (rows, cols):
        raise VolumeError(f"{name_of(label)}: pixel data shape {px.shape} does not match Rows/Columns {(rows, cols)}")
    return px, float(ds.get("RescaleSlope", 1) or 1), float(ds.get("RescaleIntercept", 0) or 0)


class SliceStack:
    """The rescaled slices (CT -> HU) of a series, (n, rows, cols).

    int16 while every slice is integer pixels with an integer rescale that fits
    int16 (most CT), so no float32 copy is made and nothing is converted later;
    the first slice that does not fit turns the stack into float32.  `put` may
    be called from several threads.  `empty` makes the int16 array (a DICOMweb fetch's is in
    shared memory, voxlight.shared_array, so the volume reaches the render process uncopied).
    """

    def __init__(self, n: int, rows: int, cols: int, empty=np.empty) -> None:
        self.data = empty((n, rows, cols), np.int16)
        self._lock = threading.Lock()

    def put(self, k: int, px: np.ndarray, slope: float, inter: float) -> None:
        with self._lock:
            if self.data.dtype == np.int16 and px.dtype.kind in "iu" and slope.is_integer() and inter.is_integer():
                ends = (float(px.min()) * slope + inter, float(px.max()) * slope + inter)
                if -32768 <= min(ends) and max(ends) <= 32767:
                    v = px.astype(np.int32) if slope != 1 else px
                    np.add(v if slope == 1 else v * int(slope), np.int32(inter), out=self.data[k],
                           dtype=np.int32, casting="unsafe")
                    return
            if self.data.dtype == np.int16:
                self.data = self.data.astype(np.float32)
            self.data[k] = px.astype(np.float32) * np.float32(slope) + np.float32(inter)


def series_header(ds) -> dict[str, str]:
    """The labels of a series that identify no patient (`Volume.header`): its description and UIDs."""
    return {"description": ds.get("SeriesDescription", ""), "study_description": ds.get("StudyDescription", ""),
            "study_instance_uid": ds.get("StudyInstanceUID", ""), "series_instance_uid": ds.get("SeriesInstanceUID", "")}


def series_key(plan: "SeriesPlan") -> str | None:
    """What makes two copies of a series one volume: a hash of its Series Instance UID and the SOP
    Instance UIDs of the slices the volume is built from (an upload of the series' files and its
    DICOMweb fetch plan the same slices); None without the UIDs."""
    uid = str(plan.items[0][1].get("SeriesInstanceUID", "")) if plan.items else ""
    sops = sorted(str(ds.get("SOPInstanceUID", "")) for _, ds in plan.items)
    if not uid or not all(sops):
        return None
    return hashlib.sha256("\n".join([uid, *sops]).encode()).hexdigest()


def build_volume(plan: SeriesPlan, stack: np.ndarray, name: str) -> Volume:
    """The planned slices' pixels (n, rows, cols) in plan order -> the Volume in LPS (labelled by
    `series_header`): a regular stack keeps its grid; gantry tilt or irregular gaps are resampled."""
    header = series_header(plan.items[0][1])
    key = series_key(plan)
    if key is not None:
        header["series_key"] = key
    return replace(_build_grid(plan, stack, name), header=header)


def _build_grid(plan: SeriesPlan, stack: np.ndarray, name: str) -> Volume:
    n, r, c, normal, di, dj, pos, s = plan.n, plan.r, plan.c, plan.normal, plan.di, plan.dj, plan.pos, plan.s
    modality = plan.modality
    if n == 1:
        first = plan.items[0][1]
        gap = float(first.get("SpacingBetweenSlices") or first.get("SliceThickness") or 1.0)
        gap = gap if gap > 0 else 1.0
        return _finish_grid(stack, r, c, normal, di, dj, gap, pos[0], name, modality)

    # regular? equal gaps and every slice on the line through slice 0 along the normal
    d_mean = (s[-1] - s[0]) / (n - 1)
    dev_normal = np.abs(s - (s[0] + d_mean * np.arange(n)))
    offs = pos - pos[0]
    u = offs @ r
    v = offs @ c
    regular_gaps = np.max(dev_normal) <= POS_TOL * d_mean
    no_tilt = np.max(np.abs(u)) <= POS_TOL * di and np.max(np.abs(v)) <= POS_TOL * dj
    if regular_gaps and no_tilt:
        return _finish_grid(stack, r, c, normal, di, dj, float(d_mean), pos[0], name, modality)
    return _resample(stack, s - s[0], u, v, r, c, normal, di, dj, pos[0], name, modality,
                     tilted=not no_tilt, irregular=not regular_gaps)


def _finish_grid(stack_kji, r, c, normal, di, dj, dk, p0, name, modality) -> Volume:
    aff = np.eye(4)
    aff[:3, 0] = r * di
    aff[:3, 1] = c * dj
    aff[:3, 2] = normal * dk
    aff[:3, 3] = p0
    arr = stack_kji.transpose(2, 1, 0)  # [k, j, i] -> [i, j, k]
    return finish(arr, aff, name=name, modality=modality, direction=np.stack([r, c, normal], axis=1))


def _linear_weights(coord: np.ndarray, n: int):
    """Indices/weights for linear interpolation at `coord` in [0, n-1];
    `valid` is False outside (beyond a tiny tolerance)."""
    valid = (coord >= -1e-4) & (coord <= n - 1 + 1e-4)
    cc = np.clip(coord, 0, n - 1)
    i0 = np.minimum(np.floor(cc).astype(np.intp), max(n - 2, 0))
    w = cc - i0
    i1 = np.minimum(i0 + 1, n - 1)
    return i0, i1, w.astype(np.float32), valid


def _resample(stack, s, u, v, r, c, normal, di, dj, p0, name, modality, *, tilted, irregular) -> Volume:
    n, rows, cols = stack.shape
    gaps = np.diff(s)
    dz = float(np.median(gaps))
    # Target grid in the (row, col, normal) frame, relative to slice 0's voxel 0.
    u_lo, u_hi = float(u.min()), float(u.max() + (cols - 1) * di)
    v_lo, v_hi = float(v.min()), float(v.max() + (rows - 1) * dj)
    nx = int(np.floor((u_hi - u_lo) / di + 1e-6)) + 1
    ny = int(np.floor((v_hi - v_lo) / dj + 1e-6)) + 1
    nz = int(np.floor(s[-1] / dz + 1e-6)) + 1
    if nx > MAX_DIM or ny > MAX_DIM or nz > MAX_DIM or nx * ny * nz > MAX_VOXELS:
        raise VolumeError(f"{volume_name(name)}: resampled tilted/irregular series would have absurd dimensions {[nx, ny, nz]}")
    check_dims((nx, ny, nz), name)
    fill = np.float32(stack.min())

    # 1) every slice resampled in its plane onto the target (x, y) grid: a pure
    #    translation, bilinear.  Slice k's pixel (col, row) lies at u_k + col*di.
    xs = u_lo + np.arange(nx) * di
    ys = v_lo + np.arange(ny) * dj
    plane = np.empty((n, ny, nx), dtype=np.float32)
    for k in range(n):
        x0, x1, wx, vx = _linear_weights((xs - u[k]) / di, cols)
        y0, y1, wy, vy = _linear_weights((ys - v[k]) / dj, rows)
        img = stack[k]
        top = img[y0][:, x0] * (1 - wx) + img[y0][:, x1] * wx
        bot = img[y1][:, x0] * (1 - wx) + img[y1][:, x1] * wx
        out = top * (1 - wy)[:, None] + bot * wy[:, None]
        out[~vy, :] = fill
        out[:, ~vx] = fill
        plane[k] = out

    # 2) linear across slices at the regular normal positions.
    zs = np.arange(nz) * dz
    k0 = np.clip(np.searchsorted(s, zs, side="right") - 1, 0, n - 2)
    t = np.clip((zs - s[k0]) / (s[k0 + 1] - s[k0]), 0.0, 1.0).astype(np.float32)
    out = np.empty((nz, ny, nx), dtype=np.float32)
    for z in range(nz):
        a, b, w = plane[k0[z]], plane[k0[z] + 1], t[z]
        out[z] = a * (1 - w) + b * w if w > 0 else a
    del plane

    origin = p0 + u_lo * r + v_lo * c
    vol = _finish_grid(out, r, c, normal, di, dj, dz, origin, name, modality)
    return replace(vol, corrected=_corrections(s, u, v, gaps, tilted=tilted, irregular=irregular))


def _corrections(s, u, v, gaps, *, tilted: bool, irregular: bool) -> dict:
    """`Volume.corrected` of a resampled stack: the tilt between the slice normal and the line
    through the slices' origins, and the extreme gaps of an irregular stack."""
    corrected = {}
    if tilted:
        shift = float(np.hypot(u[-1] - u[0], v[-1] - v[0]))
        corrected["gantry_tilt_deg"] = round(float(np.degrees(np.arctan2(shift, s[-1] - s[0]))), 2)
    if irregular:
        corrected["slice_gaps_mm"] = [round(float(gaps.min()), 4), round(float(gaps.max()), 4)]
    return corrected
