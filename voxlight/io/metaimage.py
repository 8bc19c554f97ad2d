"""MetaImage (.mha, .mhd + data file): the header via SimpleITK, the voxels of one data file
(raw or CompressedData) read here in chunks (voxlight.io._common.read_payload), several
data files by ITK.  ITK geometry is LPS: direction columns are the i, j, k axes."""
from __future__ import annotations

from pathlib import Path

import re

import numpy as np
import SimpleITK as sitk

from ..volume import Volume, VolumeError
from ._common import (affine_from, check_dims, check_numeric_dtype, check_payload, check_time, finish, name_of, nvoxels,
                      read_payload, reason, value_of)

_PIXEL_DTYPES = {
    sitk.sitkUInt8: "u1", sitk.sitkInt8: "i1", sitk.sitkUInt16: "u2", sitk.sitkInt16: "i2",
    sitk.sitkUInt32: "u4", sitk.sitkInt32: "i4", sitk.sitkUInt64: "u8", sitk.sitkInt64: "i8",
    sitk.sitkFloat32: "f4", sitk.sitkFloat64: "f8",
}


def _itk_message(e: Exception) -> str:
    """The useful line of an ITK exception ('File cannot be read: ...'; under private() only its
    type: ITK names the file)."""
    text = reason(e)
    m = re.search(r"ITK ERROR: [^:]*\): (.*)", text) or re.search(r"ERROR: (.*)", text)
    if m:
        return m.group(1).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.startswith("Reason: Success")]
    return lines[-1] if lines else type(e).__name__


def _header_keys(path: Path) -> dict[str, str]:
    """Only a size guard before ITK allocates: the few 'Key = Value' lines of
    the MetaImage header that say where the voxel bytes are.  ITK does the
    real parsing and reading."""
    keys: dict[str, str] = {}
    try:
        with open(path, "rb") as fh:
            head = fh.read(65536)
    except OSError:
        return keys
    offset = 0
    for raw_line in head.split(b"\n"):
        offset += len(raw_line) + 1
        line = raw_line.decode("latin-1").strip()
        if "=" in line:
            k, v = line.split("=", 1)
            keys[k.strip().lower()] = v.strip()
            if k.strip().lower() == "elementdatafile":
                keys["_header_bytes"] = str(offset)
                break
    return keys


def _header_size(keys: dict[str, str], data_file: Path, needed: int, compressed: bool) -> int:
    """Where a detached data file's voxels start (HeaderSize; -1: they end the file)."""
    try:
        skip = int(keys.get("headersize", "0"))
    except ValueError:
        return 0
    if skip == -1 and not compressed:
        return max(data_file.stat().st_size - needed, 0)
    return max(skip, 0)


def load_metaimage(path: Path, name: str) -> Volume:
    reader = sitk.ImageFileReader()
    reader.SetImageIO("MetaImageIO")
    reader.SetFileName(str(path))
    try:
        reader.ReadImageInformation()
    except Exception as e:
        raise VolumeError(f"{name_of(path)}: not a valid MetaImage file (bad header): {_itk_message(e)}") from None

    if reader.GetNumberOfComponents() != 1:
        raise VolumeError(
            f"{name_of(path)}: unsupported data type: {reader.GetNumberOfComponents()}-component "
            f"(RGB/vector) pixels are not a scalar volume"
        )
    pid = reader.GetPixelID()
    if pid not in _PIXEL_DTYPES:
        raise VolumeError(f"{name_of(path)}: unsupported data type {sitk.GetPixelIDValueAsString(pid)}")
    dtype = check_numeric_dtype(_PIXEL_DTYPES[pid], path.name)
    size = list(reader.GetSize())
    ndim = reader.GetDimension()
    if ndim not in (2, 3):
        raise VolumeError(f"{name_of(path)}: {ndim}-D MetaImage is not a 3-D volume")
    check_dims(size, path.name)

    keys = _header_keys(path)
    edf = keys.get("elementdatafile", "")
    compressed = keys.get("compresseddata", "false").lower() == "true"
    needed = nvoxels(size) * dtype.itemsize
    data_file, offset = None, 0
    if edf.upper() == "LOCAL":
        offset = int(keys.get("_header_bytes", "0"))
        check_payload(needed, path.stat().st_size - offset, path.name, compressed=compressed)
        data_file = path
    elif edf and not edf.upper().startswith("LIST") and "%" not in edf and len(edf.split()) == 1:
        df = Path(edf)
        df = df if df.is_absolute() else path.parent / df
        if not df.is_file():
            raise VolumeError(f"{name_of(path)}: data file {value_of(df.name)} is missing")
        check_payload(needed, df.stat().st_size, f"{name_of(path)} ({name_of(df)})", compressed=compressed)
        data_file, offset = df, _header_size(keys, df, needed, compressed)

    if data_file is not None:  # one file: read here in chunks (the time limit holds), x fastest
        big = any(keys.get(k, "false").lower() == "true" for k in ("binarydatabyteordermsb", "elementbyteordermsb"))
        dtype = dtype.newbyteorder(">" if big else "<") if dtype.itemsize > 1 else dtype
        with open(data_file, "rb") as fh:
            fh.seek(offset)
            raw = read_payload(fh, needed, data_file.name, codec="zlib" if compressed else None)
        arr = np.ndarray(tuple(size) + (1,) * (3 - ndim), dtype=dtype, buffer=raw, order="F")  # [i, j, k]
        image = reader  # the geometry and the metadata as the header gives them
    else:  # several data files: ITK reads them
        check_time()
        try:
            image = reader.Execute()
        except Exception as e:
            raise VolumeError(f"{name_of(path)}: truncated or corrupt MetaImage data: {_itk_message(e)}") from None
        arr = sitk.GetArrayFromImage(image)  # [k, j, i] (or [j, i])
        if arr.ndim == 2:
            arr = arr[None]
        arr = arr.transpose(2, 1, 0)  # -> [i, j, k]
    spacing = list(image.GetSpacing())
    origin = list(image.GetOrigin())
    direction = np.asarray(image.GetDirection(), float).reshape(ndim, ndim)
    if ndim == 2:
        spacing.append(1.0)
        origin.append(0.0)
        d3 = np.eye(3)
        d3[:2, :2] = direction
        direction = d3
    aff = affine_from(direction, spacing, origin)

    texts = [path.name]
    modality = None
    if image.HasMetaDataKey("Modality"):
        m = image.GetMetaData("Modality").upper()
        if m.endswith("_CT"):
            modality = "CT"
        elif m.endswith("_MR"):
            modality = "MR"
    return finish(np.asarray(arr), aff, name=name, modality=modality, descriptions=tuple(texts))
