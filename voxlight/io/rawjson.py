"""Raw voxels + JSON sidecar.

Sidecar keys (aliases in brackets, as in shared/data/ct_tooth_nrrd_raw/tooth.json):

    shape [dims_xyz, dims, size]   [nx, ny, nz]          required
    dtype                          uint8 int8 uint16 int16 uint32 int32 float32 float64
    byte_order [endianness, endian]  "little" (default) | "big"
    spacing [spacing_mm]           [sx, sy, sz] mm, default 1 1 1
    origin                         LPS mm of voxel 0, default 0 0 0
    direction                      optional 3x3 direction cosines, columns = file x, y, z axes in LPS
    modality                       optional ("CT", "MR", "CT (free text)")
    data_file [raw, file]          optional; default: the same-named .raw beside the .json
    header_bytes [offset]          optional bytes to skip at the start of the raw file

Voxels are stored x fastest (C-order array [z, y, x]); the axes are LPS
unless "direction" says otherwise.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..volume import Volume, VolumeError
from ._common import (affine_from, check_dims, check_numeric_dtype, finish, name_of, normalize_modality, nvoxels,
                      read_payload, reason, value_of)

_DTYPES = {
    "uint8": "u1", "int8": "i1", "uint16": "u2", "int16": "i2", "uint32": "u4", "int32": "i4",
    "uint64": "u8", "int64": "i8", "float32": "f4", "float64": "f8", "float": "f4", "double": "f8",
    "u1": "u1", "i1": "i1", "u2": "u2", "i2": "i2", "u4": "u4", "i4": "i4", "f4": "f4", "f8": "f8",
}
_ORDER = {"little": "<", "lsb": "<", "<": "<", "little-endian": "<", "big": ">", "msb": ">", ">": ">",
          "big-endian": ">"}

MAX_SIDECAR_BYTES = 1 << 20


def _get(meta: dict, *keys, default=None):
    for k in keys:
        if k in meta:
            return meta[k]
    return default


def _triple(value, what: str, src: str) -> list[float]:
    try:
        vals = [float(v) for v in value]
    except (TypeError, ValueError):
        raise VolumeError(f"{name_of(src)}: '{what}' must be three numbers, got {value_of(value)}") from None
    if len(vals) != 3 or not all(np.isfinite(vals)):
        raise VolumeError(f"{name_of(src)}: '{what}' must be three finite numbers, got {value_of(value)}")
    return vals


def sidecar_for(raw: Path) -> Path | None:
    cand = raw.with_suffix(".json")
    return cand if cand.is_file() else None


def load_rawjson(path: Path, name: str) -> Volume:
    if path.suffix.lower() == ".json":
        sidecar = path
    else:
        sidecar = sidecar_for(path)
        if sidecar is None:
            raise VolumeError(f"{name_of(path)}: raw data needs a same-named .json sidecar ({path.stem}.json)")
    src = sidecar.name
    if sidecar.stat().st_size > MAX_SIDECAR_BYTES:
        raise VolumeError(f"{name_of(src)}: JSON sidecar is implausibly large")
    try:
        meta = json.loads(sidecar.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise VolumeError(f"{name_of(src)}: invalid JSON sidecar header: {reason(e)}") from None
    if not isinstance(meta, dict):
        raise VolumeError(f"{name_of(src)}: JSON sidecar must be an object with shape/dtype/spacing (bad header)")

    shape = _get(meta, "shape", "dims_xyz", "dims", "size")
    if shape is None:
        raise VolumeError(f"{name_of(src)}: JSON sidecar has no 'shape' [nx, ny, nz] (bad header)")
    if not isinstance(shape, (list, tuple)) or len(shape) != 3 or not all(
        isinstance(s, int) and not isinstance(s, bool) for s in shape
    ):
        raise VolumeError(f"{name_of(src)}: 'shape' must be three integers [nx, ny, nz], got {value_of(shape)} (invalid dimensions)")
    nx, ny, nz = check_dims(shape, src)

    dname = _get(meta, "dtype", "type")
    if not isinstance(dname, str) or dname.strip().lower() not in _DTYPES:
        raise VolumeError(f"{name_of(src)}: unsupported dtype {value_of(dname)} (use one of uint8 int8 uint16 int16 uint32 int32 float32 float64)")
    order_name = str(_get(meta, "byte_order", "endianness", "endian", default="little")).strip().lower()
    if order_name not in _ORDER:
        raise VolumeError(f"{name_of(src)}: unknown byte_order {value_of(order_name)} (use 'little' or 'big')")
    dtype = check_numeric_dtype(np.dtype(_ORDER[order_name] + _DTYPES[dname.strip().lower()]), src)

    spacing = _triple(_get(meta, "spacing", "spacing_mm", default=[1, 1, 1]), "spacing", src)
    if any(s <= 0 for s in spacing):
        raise VolumeError(f"{name_of(src)}: spacing must be positive, got {spacing}")
    origin = _triple(_get(meta, "origin", default=[0, 0, 0]), "origin", src)
    direction = np.eye(3)
    if "direction" in meta:
        try:
            direction = np.asarray(meta["direction"], float).reshape(3, 3)
        except (TypeError, ValueError):
            raise VolumeError(f"{name_of(src)}: 'direction' must be a 3x3 matrix") from None
        if not np.all(np.isfinite(direction)) or abs(np.linalg.det(direction)) < 1e-6:
            raise VolumeError(f"{name_of(src)}: 'direction' is not a valid 3x3 direction matrix")
        direction = direction / np.linalg.norm(direction, axis=0)

    skip = _get(meta, "header_bytes", "offset", default=0)
    if not isinstance(skip, int) or isinstance(skip, bool) or skip < 0:
        raise VolumeError(f"{name_of(src)}: 'header_bytes' must be a non-negative integer")

    if path.suffix.lower() == ".json":
        df = _get(meta, "data_file", "raw", "file")
        if df is not None:
            if not isinstance(df, str) or not df:
                raise VolumeError(f"{name_of(src)}: 'data_file' must be a file name")
            raw = Path(df)
            raw = raw if raw.is_absolute() else sidecar.parent / raw
        else:
            raw = sidecar.with_suffix(".raw")
    else:
        raw = path
    if not raw.is_file():
        raise VolumeError(f"{name_of(src)}: raw data file {value_of(raw.name)} not found")

    needed = nvoxels((nx, ny, nz)) * dtype.itemsize
    avail = raw.stat().st_size - skip
    if avail < needed:
        raise VolumeError(
            f"{name_of(raw)}: raw file is truncated: shape {[nx, ny, nz]} x {dtype.name} needs {needed} bytes, "
            f"the file holds {max(avail, 0)}"
        )
    if avail > needed:
        raise VolumeError(
            f"{name_of(raw)}: size mismatch: shape {[nx, ny, nz]} x {dtype.name} needs {needed} bytes, "
            f"the file holds {avail} (wrong shape or dtype in {name_of(src)}?)"
        )
    try:
        with open(raw, "rb") as fh:  # in chunks: the time limit holds
            fh.seek(skip)
            buf = read_payload(fh, needed, raw.name)
    except OSError as e:
        raise VolumeError(f"{name_of(raw)}: cannot read raw data: {reason(e)}") from None
    arr = np.ndarray((nz, ny, nx), dtype=dtype, buffer=buf)
    arr = arr.astype(dtype.newbyteorder("="), copy=False).transpose(2, 1, 0)

    modality = normalize_modality(meta.get("modality"))
    desc = [path.name, str(meta.get("description", "")), str(meta.get("modality", ""))]
    return finish(arr, affine_from(direction, spacing, origin), name=name, modality=modality,
                  descriptions=tuple(desc), direction=direction, header={"description": meta.get("description")})
