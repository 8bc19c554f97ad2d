"""Shared helpers of the loaders: reorientation to LPS, dtype policy, limits,
modality guess.

Every format reader ends by calling :func:`finish` with the array indexed by
the file's own axes ``arr[i, j, k]`` and a 4x4 affine that maps (i, j, k) to
LPS millimetres.  `finish` permutes/flips the axes to the closest anatomical
axes (nibabel's orientation tools), so that the returned `Volume.data[z, y, x]`
has x towards Left, y towards Posterior and z towards Superior.
"""
from __future__ import annotations

import re
import time
from contextlib import contextmanager
from contextvars import ContextVar

import numpy as np
import nibabel as nib
from nibabel import orientations as nio

from ..volume import MAX_DIM, MAX_VOXELS, Volume, VolumeError

# Axis labels of an LPS world for nibabel.ornt2axcodes: (negative end, positive end).
LPS_LABELS = (("R", "L"), ("A", "P"), ("I", "S"))
# RAS (NIfTI world) <-> LPS (DICOM/ITK/NRRD world): negate x and y.
RAS_TO_LPS = np.diag([-1.0, -1.0, 1.0, 1.0])

# deflate cannot compress better than about 1032:1; bzip2 is worse-bounded but
# a header claiming more than this from a tiny file is corrupt anyway.
MAX_COMPRESSION_RATIO = 1100


class ReadTimeout(VolumeError):
    """Reading took longer than the `time_limit()` it runs under."""


_deadline: ContextVar[tuple[float, float] | None] = ContextVar("voxlight_io_deadline", default=None)


@contextmanager
def time_limit(seconds: float | None):
    """Loaders called inside stop with ReadTimeout once `seconds` have passed (they check
    between zip members' chunks and between DICOM files: each step is bounded in size)."""
    token = _deadline.set(None if seconds is None else (time.monotonic() + seconds, seconds))
    try:
        yield
    finally:
        _deadline.reset(token)


def check_time() -> None:
    d = _deadline.get()
    if d is not None and time.monotonic() > d[0]:
        raise ReadTimeout(f"reading the volume takes longer than the limit of {d[1]:g} s")


# --- what a message may show ------------------------------------------------
# The service reads uploads under `private()`: then an error names the problem but not
# the content: no file name from inside an upload (it may be a patient's name) but the
# uploaded file's own (the client sent it), no raw header value, no library's message
# (which may quote either).  The CLI shows all three.
_private: ContextVar[frozenset[str] | None] = ContextVar("voxlight_io_private", default=None)


@contextmanager
def private(own_names=()):
    """Messages without content; `own_names`: file names that may still be shown."""
    token = _private.set(frozenset(own_names))
    try:
        yield
    finally:
        _private.reset(token)


def name_of(path) -> str:
    """A file's name for a message ("a .dcm file" under private(), but for its own names)."""
    name = getattr(path, "name", None) or str(path)
    own = _private.get()
    if own is None or name in own:
        return name
    from . import formats

    suffix = formats.suffix_of(name)
    return f"a {suffix} file" if suffix else "a file"


def value_of(value) -> str:
    """A header value for a message (its repr; not shown under private())."""
    return "(value not shown)" if _private.get() is not None else repr(value)


def reason(exc: BaseException) -> str:
    """A library's error for a message (its type only under private())."""
    return type(exc).__name__ if _private.get() is not None else str(exc)


def described(exc: BaseException) -> str:
    """"Type: message" (the type only under private())."""
    return type(exc).__name__ if _private.get() is not None else f"{type(exc).__name__}: {exc}"


def listing(names: list[str], most: int = 5) -> str:
    """Some file names for a message (how many under private())."""
    return f"{len(names)} of them" if _private.get() is not None else ", ".join(names[:most])


def check_dims(shape, what: str = "volume") -> tuple[int, ...]:
    """Validate header dimensions *before* anything is allocated."""
    try:
        dims = tuple(int(s) for s in shape)
    except (TypeError, ValueError, OverflowError):
        raise VolumeError(f"{name_of(what)}: invalid dimensions {value_of(shape)} in the header") from None
    if len(dims) == 0:
        raise VolumeError(f"{name_of(what)}: no dimensions in the header")
    if any(d < 1 for d in dims):
        raise VolumeError(f"{name_of(what)}: invalid dimensions {list(dims)} (zero or negative)")
    if any(d > MAX_DIM for d in dims):
        raise VolumeError(f"{name_of(what)}: absurd dimensions {list(dims)} (limit {MAX_DIM} per axis)")
    n = 1
    for d in dims:
        n *= d
    if n > MAX_VOXELS:
        raise VolumeError(f"{name_of(what)}: absurd dimensions {list(dims)} ({n} voxels, limit {MAX_VOXELS})")
    return dims


def nvoxels(dims) -> int:
    n = 1
    for d in dims:
        n *= int(d)
    return n


def check_numeric_dtype(dtype, what: str = "volume") -> np.dtype:
    """Only real scalar numbers are volumes: no complex, RGB, structured, bool, object."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise VolumeError(f"{name_of(what)}: unsupported data type {value_of(dtype)}") from None
    if dt.fields is not None or dt.subdtype is not None:
        raise VolumeError(f"{name_of(what)}: unsupported data type {dt} (RGB/vector/structured data is not a scalar volume)")
    if dt.kind == "c":
        raise VolumeError(f"{name_of(what)}: unsupported data type {dt} (complex data)")
    if dt.kind not in "uif" or dt.itemsize > 8:
        raise VolumeError(f"{name_of(what)}: unsupported data type {dt}")
    return dt


def check_payload(needed: int, available: int, what: str, compressed: bool = False) -> None:
    """Compare what the header promises with what the file holds."""
    if compressed:
        if needed > available * MAX_COMPRESSION_RATIO + 65536:
            raise VolumeError(
                f"{name_of(what)}: header promises {needed} bytes but the compressed file has only "
                f"{available} bytes; the file is truncated or the header is corrupt"
            )
    elif available < needed:
        raise VolumeError(
            f"{name_of(what)}: file is truncated: header needs {needed} bytes of voxel data, "
            f"the file holds {available}"
        )


def to_volume_dtype(arr: np.ndarray) -> np.ndarray:
    """int16 when every value is an integer that fits int16, else float32."""
    if arr.dtype == np.int16:
        return arr
    if arr.dtype.kind in "ui":
        if arr.size and (arr.min() < -32768 or arr.max() > 32767):
            return arr.astype(np.float32)
        return arr.astype(np.int16)
    if arr.dtype.kind == "f":
        if not np.all(np.isfinite(arr)):
            arr = np.nan_to_num(arr, nan=0.0, posinf=0.0, neginf=0.0)
        lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        if lo >= -32768 and hi <= 32767:
            # chunked integral test, to avoid a second full-size temporary
            flat = arr.reshape(-1)
            step = 1 << 22
            integral = all(
                np.array_equal(flat[s:s + step], np.rint(flat[s:s + step])) for s in range(0, flat.size, step)
            )
            if integral:
                return arr.astype(np.int16)
        return arr.astype(np.float32, copy=False)
    raise VolumeError(f"unsupported data type {arr.dtype}")


_MR_WORDS = re.compile(r"(?<![a-z])(mr|mri|t1w?|t2w?|flair|dwi|mprage)(?![a-z])")


def guess_modality(data: np.ndarray, *texts: str) -> str:
    """'CT' when the values look like Hounsfield units, 'MR' when the name or
    description says so, else 'OT'."""
    if data.size:
        lo, hi = float(data.min()), float(data.max())
        if -3100.0 <= lo < -500.0 and hi <= 40000.0:
            return "CT"
    for t in texts:
        if not t:
            continue
        if re.search(r"MR(?![a-z])", t):  # 'HeadMRVolume', 'MR.nii.gz', 'T1 MRI'
            return "MR"
        if _MR_WORDS.search(t.lower()):
            return "MR"
    return "OT"


_KNOWN_MODALITIES = {"CT", "MR", "PT", "NM", "US", "XA", "CR", "DX", "MG", "RF", "OT", "SC"}


def normalize_modality(text) -> str | None:
    """'CT (X-ray CT of ...)' -> 'CT'; 'MRI' -> 'MR'; unknown -> None."""
    if not isinstance(text, str):
        return None
    m = re.match(r"\s*([A-Za-z]+)", text)
    if not m:
        return None
    word = m.group(1).upper()
    if word == "MRI":
        word = "MR"
    return word if word in _KNOWN_MODALITIES else None


def orientation_code(affine_lps: np.ndarray) -> str:
    ornt = nio.io_orientation(affine_lps)
    return "".join(nio.ornt2axcodes(ornt, labels=LPS_LABELS))


def finish(
    arr_ijk: np.ndarray,
    affine_lps: np.ndarray,
    *,
    name: str,
    modality: str | None,
    descriptions: tuple[str, ...] = (),
    direction: np.ndarray | None = None,
    header: dict[str, str] | None = None,
) -> Volume:
    """File-axes array + (i,j,k)->LPS affine -> Volume in the LPS frame.

    `modality` None means "guess from the values, `name` (the file's own name) and
    `descriptions`".  `header`: the non-identifying header fields (`Volume.header`).
    `direction` overrides the stored direction cosines (default: the affine's
    normalized columns).
    """
    if arr_ijk.ndim != 3:
        raise VolumeError(f"{name}: a volume must be 3-D, got shape {arr_ijk.shape}")
    check_dims(arr_ijk.shape, name)
    aff = np.asarray(affine_lps, dtype=float)
    if aff.shape != (4, 4) or not np.all(np.isfinite(aff)):
        raise VolumeError(f"{name}: invalid geometry (affine {aff.tolist()})")
    lin = aff[:3, :3]
    norms = np.linalg.norm(lin, axis=0)
    if np.any(norms <= 0) or abs(np.linalg.det(lin)) < 1e-12 * max(float(np.prod(norms)), 1e-300):
        raise VolumeError(f"{name}: degenerate voxel axes in the header (direction/spacing {lin.tolist()})")

    data = to_volume_dtype(arr_ijk)
    if modality is None:
        modality = guess_modality(data, name, *descriptions)

    ornt = nio.io_orientation(aff)
    source = "".join(nio.ornt2axcodes(ornt, labels=LPS_LABELS))
    data = nio.apply_orientation(data, ornt)
    new_aff = aff @ nio.inv_ornt_aff(ornt, arr_ijk.shape)
    data = np.ascontiguousarray(data.transpose(2, 1, 0))  # [x,y,z] -> [z,y,x]

    spacing = tuple(float(s) for s in np.linalg.norm(new_aff[:3, :3], axis=0))
    origin = tuple(float(o) for o in new_aff[:3, 3])
    if direction is None:
        direction = lin / norms
    return Volume(
        data=data,
        spacing=spacing,  # type: ignore[arg-type]
        modality=modality,
        direction=np.asarray(direction, dtype=float),
        origin=origin,  # type: ignore[arg-type]
        source_orientation=source,
        name=name,
        header=header or {},
    )


def affine_from(direction_cols: np.ndarray, spacing, origin) -> np.ndarray:
    aff = np.eye(4)
    aff[:3, :3] = np.asarray(direction_cols, float) * np.asarray(spacing, float)[None, :]
    aff[:3, 3] = np.asarray(origin, float)
    return aff


def ras_to_lps(affine_ras: np.ndarray) -> np.ndarray:
    return RAS_TO_LPS @ np.asarray(affine_ras, float)


__all__ = [
    "check_dims", "check_numeric_dtype", "check_payload", "to_volume_dtype", "guess_modality",
    "normalize_modality", "finish", "affine_from", "ras_to_lps", "orientation_code", "nib",
]
