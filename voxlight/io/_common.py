"""Shared helpers of the loaders: reorientation to LPS, dtype policy, limits,
modality guess.

Every format reader ends by calling :func:`finish` with the array indexed by
the file's own axes ``arr[i, j, k]`` and a 4x4 affine that maps (i, j, k) to
LPS millimetres.  `finish` permutes/flips the axes to the closest anatomical
axes (nibabel's orientation tools), so that the returned `Volume.data[z, y, x]`
has x towards Left, y towards Posterior and z towards Superior.
"""
from __future__ import annotations

import io
import re
import time
import zlib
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


class OverLimit(VolumeError):
    """Reading stopped at a limit it runs under: `time_limit()` or `voxel_limit()` (the
    service answers 413)."""


ReadTimeout = OverLimit  # its first name: service/store.py catches it for the 413

# Values a volume may hold (after a header's scaling): CT is -1024..~30000 HU, MR and PET
# counts stay far below; beyond this a header's scale is broken (scl_slope = 1e38), and
# float32 ranges, histograms and transfer functions over it overflow.
MAX_ABS_VALUE = 1e12

READ_CHUNK_BYTES = 4 << 20  # voxel data is read (and decompressed) in steps of this, checking the time

_deadline: ContextVar[tuple[float, float] | None] = ContextVar("voxlight_io_deadline", default=None)
_max_voxels: ContextVar[int | None] = ContextVar("voxlight_io_max_voxels", default=None)


@contextmanager
def time_limit(seconds: float | None):
    """Loaders called inside stop with ReadTimeout once `seconds` have passed (they check
    between chunks of voxel data, of zip members and between DICOM files: each step is
    bounded in size)."""
    token = _deadline.set(None if seconds is None else (time.monotonic() + seconds, seconds))
    try:
        yield
    finally:
        _deadline.reset(token)


@contextmanager
def voxel_limit(voxels: int | None):
    """Loaders called inside refuse a volume whose header claims more than `voxels` (OverLimit)
    before any of its data is read or allocated."""
    token = _max_voxels.set(voxels)
    try:
        yield
    finally:
        _max_voxels.reset(token)


def check_time() -> None:
    d = _deadline.get()
    if d is not None and time.monotonic() > d[0]:
        raise ReadTimeout(f"reading the volume takes longer than the limit of {d[1]:g} s")


class _ZlibStream(io.RawIOBase):
    """A zlib (or gzip) stream as a file, decompressed as it is read (MetaImage's CompressedData)."""

    def __init__(self, fh) -> None:
        self._fh = fh
        self._z = zlib.decompressobj(zlib.MAX_WBITS | 32)  # either header

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        while True:
            data = self._z.unconsumed_tail or (b"" if self._z.eof else self._fh.read(1 << 16))
            if not data:
                return 0
            out = self._z.decompress(data, len(b))
            if out:
                b[:len(out)] = out
                return len(out)


def read_payload(fh, nbytes: int, what, *, codec: str | None = None, skip: int = 0) -> np.ndarray:
    """`nbytes` of voxel data (a uint8 array of exactly that size) from the open binary file `fh`
    at its position, decoded by `codec` (None, "gzip", "zlib" or "bzip2") after `skip` decoded
    bytes: read in chunks with check_time() between them, so the time limit holds for every
    format, and never more than the header's size.  A short or corrupt stream is a VolumeError."""
    import bz2
    import gzip

    out = np.empty(nbytes, np.uint8)
    stream = (fh if codec is None else gzip.GzipFile(fileobj=fh, mode="rb") if codec == "gzip" else
              bz2.BZ2File(fh) if codec == "bzip2" else io.BufferedReader(_ZlibStream(fh), READ_CHUNK_BYTES))
    view, filled = memoryview(out), 0
    try:
        if codec is None and skip:
            fh.seek(skip, io.SEEK_CUR)
        else:
            while skip > 0:
                check_time()
                got = len(stream.read(min(skip, READ_CHUNK_BYTES)))
                if not got:
                    break
                skip -= got
        while filled < nbytes:
            check_time()
            got = stream.readinto(view[filled:filled + READ_CHUNK_BYTES])
            if not got:
                break
            filled += got
    except VolumeError:
        raise  # the time limit
    except (OSError, EOFError, zlib.error, ValueError) as e:
        raise VolumeError(f"{name_of(what)}: truncated or corrupt voxel data: {reason(e)}") from None
    if filled < nbytes:
        raise VolumeError(f"{name_of(what)}: file is truncated: header needs {nbytes} bytes of voxel data, "
                          f"the file holds {filled}")
    return out


# --- what a message may show ------------------------------------------------
# The service reads uploads under `private()`: then an error names the problem but not
# the content: no file name at all (the uploaded file's own may be a patient's name, and
# so may one from inside an upload), no raw header value, no library's message (which may
# quote either).  The CLI shows all three.
_private: ContextVar[frozenset[str] | None] = ContextVar("voxlight_io_private", default=None)


@contextmanager
def private(own_names=()):
    """Messages without content; `own_names`: the names of the file being read itself, shown
    as "the .nii.gz file" (any other as "a .dcm file")."""
    token = _private.set(frozenset(own_names))
    try:
        yield
    finally:
        _private.reset(token)


def name_of(path) -> str:
    """A file's name for a message (under private() only its kind: "the .nii.gz file" for its
    own names, "a .dcm file" for others)."""
    name = getattr(path, "name", None) or str(path)
    own = _private.get()
    if own is None:
        return name
    from . import formats

    suffix = formats.suffix_of(name)
    article = "the" if name in own else "a"
    return f"{article} {suffix} file" if suffix else f"{article} file"


def volume_name(name: str) -> str:
    """A volume's name (the file's stem by default) for a message ("the volume" under private())."""
    return "the volume" if _private.get() is not None else name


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
    limit = _max_voxels.get()
    if limit is not None and n > limit:
        raise OverLimit(f"the header gives {n} voxels {list(dims)}; the limit is {limit}")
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


def check_value_range(lo: float, hi: float, what: str = "volume") -> None:
    """Values (after any scaling) a volume may hold: finite and within MAX_ABS_VALUE."""
    if not (np.isfinite(lo) and np.isfinite(hi)) or max(abs(lo), abs(hi)) > MAX_ABS_VALUE:
        raise VolumeError(f"{volume_name(what)}: voxel values reach {lo:.3g} .. {hi:.3g}, beyond what an image "
                          f"holds (finite, within +-{MAX_ABS_VALUE:.0e}); the header's scaling or type is wrong")


def to_volume_dtype(arr: np.ndarray, what: str = "volume") -> np.ndarray:
    """int16 when every value is an integer that fits int16, else float32.  NaN (no data) becomes 0;
    an infinite value or one beyond MAX_ABS_VALUE is a VolumeError."""
    if arr.dtype == np.int16:
        return arr
    if arr.dtype.kind in "ui":
        if arr.size and (arr.min() < -32768 or arr.max() > 32767):
            check_value_range(float(arr.min()), float(arr.max()), what)
            return arr.astype(np.float32)
        return arr.astype(np.int16)
    if arr.dtype.kind == "f":
        if arr.size and np.isinf(arr).any():
            raise VolumeError(f"{volume_name(what)}: voxel values include infinity; the header's scaling or "
                              f"type is wrong")
        if np.isnan(arr).any():
            arr = np.nan_to_num(arr, nan=0.0)
        lo, hi = (float(arr.min()), float(arr.max())) if arr.size else (0.0, 0.0)
        check_value_range(lo, hi, what)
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
        raise VolumeError(f"{volume_name(name)}: a volume must be 3-D, got shape {arr_ijk.shape}")
    check_dims(arr_ijk.shape, name)
    aff = np.asarray(affine_lps, dtype=float)
    if aff.shape != (4, 4) or not np.all(np.isfinite(aff)):
        raise VolumeError(f"{volume_name(name)}: invalid geometry (affine {aff.tolist()})")
    lin = aff[:3, :3]
    norms = np.linalg.norm(lin, axis=0)
    if np.any(norms <= 0) or abs(np.linalg.det(lin)) < 1e-12 * max(float(np.prod(norms)), 1e-300):
        raise VolumeError(f"{volume_name(name)}: degenerate voxel axes in the header (direction/spacing {lin.tolist()})")

    data = to_volume_dtype(arr_ijk, name)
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
    "check_dims", "check_value_range", "read_payload", "voxel_limit", "time_limit", "OverLimit", "check_numeric_dtype", "check_payload", "to_volume_dtype", "guess_modality",
    "normalize_modality", "finish", "affine_from", "ras_to_lps", "orientation_code", "nib",
]
