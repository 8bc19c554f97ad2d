"""NRRD (.nrrd attached, .nhdr detached): the header via pynrrd, the voxels of raw, gzip
and bzip2 data read here in chunks (voxlight.io._common.read_payload), the rest by pynrrd.
"space directions" and "space origin" are honoured in the header's "space" (LPS, RAS or
LAS); without them the axes are taken as LPS with the "spacings"."""
from __future__ import annotations

from pathlib import Path

import nrrd
import numpy as np

from ..volume import Volume, VolumeError
from ._common import (affine_from, check_dims, check_numeric_dtype, check_payload, check_time, finish, name_of,
                      normalize_modality, nvoxels, read_payload, reason, value_of)

_TYPES = {
    "signed char": "i1", "int8": "i1", "int8_t": "i1",
    "uchar": "u1", "unsigned char": "u1", "uint8": "u1", "uint8_t": "u1",
    "short": "i2", "short int": "i2", "signed short": "i2", "signed short int": "i2", "int16": "i2", "int16_t": "i2",
    "ushort": "u2", "unsigned short": "u2", "unsigned short int": "u2", "uint16": "u2", "uint16_t": "u2",
    "int": "i4", "signed int": "i4", "int32": "i4", "int32_t": "i4",
    "uint": "u4", "unsigned int": "u4", "uint32": "u4", "uint32_t": "u4",
    "longlong": "i8", "long long": "i8", "long long int": "i8", "signed long long": "i8",
    "signed long long int": "i8", "int64": "i8", "int64_t": "i8",
    "ulonglong": "u8", "unsigned long long": "u8", "unsigned long long int": "u8", "uint64": "u8", "uint64_t": "u8",
    "float": "f4", "double": "f8",
}

# sign flips that take a NRRD "space" to LPS
_SPACE_TO_LPS = {
    "left-posterior-superior": (1, 1, 1), "lps": (1, 1, 1),
    "right-anterior-superior": (-1, -1, 1), "ras": (-1, -1, 1),
    "left-anterior-superior": (1, -1, 1), "las": (1, -1, 1),
    "scanner-xyz": (1, 1, 1), "3d-right-handed": (1, 1, 1), "3d-left-handed": (1, 1, 1),
}


def _data_files(path: Path, header: dict) -> list[Path] | None:
    df = header.get("data file") or header.get("datafile")
    if df is None:
        return None
    df = str(df)
    if df.upper().startswith("LIST") or len(df.split()) > 1:
        return []  # multi-file data: pynrrd checks sizes itself
    p = Path(df)
    return [p if p.is_absolute() else path.parent / p]


_CODECS = {"raw": None, "gzip": "gzip", "gz": "gzip", "bzip2": "bzip2", "bz2": "bzip2"}


def _read_data(path: Path, header: dict, sizes: list[int], dtype: np.dtype, encoding: str,
               files: list[Path] | None) -> np.ndarray:
    """The voxels, [i, j, k]: raw, gzip and bzip2 data of one file read here in chunks (so the
    time limit holds, and exactly the header's size); text encodings and multi-file data by pynrrd."""
    line_skip = int(header.get("line skip", header.get("lineskip", 0)))
    byte_skip = int(header.get("byte skip", header.get("byteskip", 0)))
    if encoding not in _CODECS or files == [] or line_skip < 0 or byte_skip < -1 or (
            byte_skip == -1 and encoding != "raw"):
        check_time()
        return nrrd.read(str(path), index_order="F")[0]
    if dtype.itemsize > 1:
        dtype = dtype.newbyteorder(">" if str(header.get("endian", "little")).lower() == "big" else "<")
    nbytes = nvoxels(sizes) * dtype.itemsize
    with open(path, "rb") as fh:
        if files is None:
            nrrd.read_header(fh)  # leaves the file at the first byte of the data
            return _read_from(fh, path, sizes, dtype, nbytes, encoding, line_skip, byte_skip)
    with open(files[0], "rb") as fh:
        return _read_from(fh, path, sizes, dtype, nbytes, encoding, line_skip, byte_skip)


def _read_from(fh, path: Path, sizes, dtype, nbytes: int, encoding: str, line_skip: int, byte_skip: int):
    for _ in range(line_skip):
        fh.readline()
    if byte_skip == -1:  # raw data at the end of the file
        fh.seek(-nbytes, 2)
        byte_skip = 0
    raw = read_payload(fh, nbytes, path.name, codec=_CODECS[encoding], skip=byte_skip)
    return np.ndarray(tuple(sizes), dtype=dtype, buffer=raw, order="F")


def load_nrrd(path: Path, name: str) -> Volume:
    try:
        header = nrrd.read_header(str(path))
    except Exception as e:
        raise VolumeError(f"{name_of(path)}: not a valid NRRD file (bad header): {reason(e)}") from None

    ttype = str(header.get("type", "")).strip().lower()
    if ttype == "block":
        raise VolumeError(f"{name_of(path)}: unsupported NRRD data type 'block'")
    if ttype not in _TYPES:
        raise VolumeError(f"{name_of(path)}: unsupported NRRD data type {value_of(ttype)}")
    dtype = check_numeric_dtype(_TYPES[ttype], path.name)

    try:
        sizes = [int(s) for s in np.atleast_1d(header["sizes"])]
    except Exception:
        raise VolumeError(f"{name_of(path)}: NRRD header has no valid 'sizes'") from None
    dim = len(sizes)
    if dim < 2 or dim > 4:
        raise VolumeError(f"{name_of(path)}: {dim}-D NRRD data is not a 3-D scalar volume")
    if dim == 4:
        kinds = [str(k).lower() for k in header.get("kinds", [])]
        nonspatial = [i for i, k in enumerate(kinds) if k not in ("domain", "space")] if kinds else []
        raise VolumeError(
            f"{name_of(path)}: 4-D NRRD (vector/RGB or time series, kinds {kinds or '?'}; "
            f"non-spatial axes {nonspatial}) is not a scalar volume"
        )
    check_dims(sizes, path.name)

    encoding = str(header.get("encoding", "raw")).lower()
    needed = nvoxels(sizes) * dtype.itemsize
    files = _data_files(path, header)
    # bzip2 has no useful bound on its ratio: only raw and gzip are checked before reading
    if encoding in ("raw", "gzip", "gz"):
        compressed = encoding != "raw"
        if files is None:
            check_payload(needed, path.stat().st_size, path.name, compressed=compressed)
        elif files:
            f = files[0]
            if not f.is_file():
                raise VolumeError(f"{name_of(path)}: detached data file {value_of(f.name)} is missing")
            check_payload(needed, f.stat().st_size, f"{name_of(path)} ({name_of(f)})", compressed=compressed)

    try:
        data = _read_data(path, header, sizes, dtype, encoding, files)
    except VolumeError:
        raise
    except MemoryError:
        raise VolumeError(f"{name_of(path)}: volume too large for memory") from None
    except Exception as e:
        raise VolumeError(f"{name_of(path)}: truncated or corrupt NRRD data: {reason(e)}") from None
    data = np.asarray(data)
    orig_nd = data.ndim
    if data.ndim == 2:
        data = data[:, :, None]
    if data.ndim != 3 or data.dtype.kind not in "uif":
        raise VolumeError(f"{name_of(path)}: unsupported NRRD data {data.dtype} {data.shape}")

    space = str(header.get("space", "")).strip().lower()
    if space and space not in _SPACE_TO_LPS:
        raise VolumeError(f"{name_of(path)}: unsupported NRRD space {value_of(space)}")
    flip = np.asarray(_SPACE_TO_LPS.get(space, (1, 1, 1)), float)

    sd = header.get("space directions")
    if sd is not None:
        sd = np.asarray(sd, dtype=float)
        if sd.ndim != 2 or sd.shape[0] != orig_nd:
            raise VolumeError(f"{name_of(path)}: 'space directions' do not match the dimension")
        if not np.all(np.isfinite(sd)):
            raise VolumeError(f"{name_of(path)}: a non-spatial ('none') axis: vector/RGB NRRD is not a scalar volume")
        if sd.shape[1] == 2:  # 2-D space: embed in 3-D
            sd = np.hstack([sd, np.zeros((sd.shape[0], 1))])
        if sd.shape[0] == 2:
            sd = np.vstack([sd, [0.0, 0.0, 1.0]])
        if sd.shape != (3, 3):
            raise VolumeError(f"{name_of(path)}: unsupported 'space directions' shape {sd.shape}")
        lin = sd.T * flip[:, None]  # columns = axes, rows = LPS
        origin = np.asarray(header.get("space origin", np.zeros(3)), float).reshape(-1)
        if origin.size == 2:
            origin = np.append(origin, 0.0)
        if origin.size != 3 or not np.all(np.isfinite(origin)):
            origin = np.zeros(3)
        origin = origin * flip
        aff = np.eye(4)
        aff[:3, :3] = lin
        aff[:3, 3] = origin
    else:
        sp = np.asarray(header.get("spacings", [1.0] * data.ndim), float).reshape(-1)
        sp = np.where(np.isfinite(sp) & (sp > 0), sp, 1.0)
        if sp.size < 3:
            sp = np.append(sp, [1.0] * (3 - sp.size))
        aff = affine_from(np.eye(3), np.abs(sp[:3]), np.zeros(3))

    texts = [path.name] + [str(header[k]) for k in ("content", "modality", "description") if k in header]
    modality = normalize_modality(header.get("modality"))
    return finish(data, aff, name=name, modality=modality, descriptions=tuple(texts),
                  header={"description": header.get("content") or header.get("description")})
