"""NIfTI-1/-2 (.nii, .nii.gz): the header via nibabel, the voxels read here in chunks
(voxlight.io._common.read_payload).  The affine is RAS; it is turned into LPS before
reorientation.  Scaling (scl_slope/scl_inter) is nibabel's, after a check that the range
it makes is one an image holds."""
from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np
from nibabel.volumeutils import apply_read_scaling

from ..volume import Volume, VolumeError
from ._common import (check_dims, check_numeric_dtype, check_payload, check_value_range, finish, name_of, nvoxels,
                      ras_to_lps, read_payload, reason)


def load_nifti(path: Path, name: str) -> Volume:
    try:
        img = nib.load(str(path), mmap=False)
    except nib.filebasedimages.ImageFileError as e:
        raise VolumeError(f"{name_of(path)}: not a valid NIfTI file (bad header): {reason(e)}") from None
    except Exception as e:  # gzip/zlib/struct errors on garbage or cut headers
        raise VolumeError(f"{name_of(path)}: cannot read the NIfTI header (corrupt or truncated file): {reason(e)}") from None
    if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
        raise VolumeError(f"{name_of(path)}: not a NIfTI image ({type(img).__name__})")
    hdr = img.header
    check_numeric_dtype(hdr.get_data_dtype(), path.name)
    shape = tuple(int(s) for s in img.shape)
    if len(shape) > 3:
        if nvoxels(shape[3:]) > 1:
            raise VolumeError(
                f"{name_of(path)}: {len(shape)}-D data {list(shape)} (time series or vector image) is not a scalar volume"
            )
        shape = shape[:3]
    while len(shape) < 3:
        shape = shape + (1,)
    check_dims(shape, path.name)

    dtype = np.dtype(hdr.get_data_dtype())
    offset = int(img.dataobj.offset)  # the header may say 0: nibabel knows the real one (352)
    nbytes = nvoxels(shape) * dtype.itemsize
    gz = path.name.lower().endswith(".gz")
    check_payload(offset + nbytes, path.stat().st_size, path.name, compressed=gz)

    # Read here rather than through nibabel's array proxy: in chunks, so the time limit holds
    # while a .nii.gz inflates, and exactly the header's size.
    with open(path, "rb") as fh:
        if gz:
            raw = read_payload(fh, nbytes, path.name, codec="gzip", skip=offset)
        else:
            fh.seek(offset)
            raw = read_payload(fh, nbytes, path.name)
    data = np.ndarray(shape, dtype=dtype, buffer=raw, order="F")
    slope, inter = img.dataobj.slope, img.dataobj.inter
    if (slope, inter) != (1.0, 0.0):
        # scl_slope / scl_inter: the range they make, from the stored one, before the data is scaled
        lo, hi = (float(data.min()), float(data.max())) if np.isfinite(data).all() else _finite_range(data)
        with np.errstate(over="ignore", invalid="ignore"):
            ends = np.float64(slope) * np.array([lo, hi]) + np.float64(inter)
        check_value_range(float(ends.min()), float(ends.max()), name)
        data = apply_read_scaling(data, slope, inter)

    affine = img.affine
    if affine is None or not np.all(np.isfinite(affine)):
        raise VolumeError(f"{name_of(path)}: invalid NIfTI affine")
    descrip, intent, aux = (_text(hdr, k) for k in ("descrip", "intent_name", "aux_file"))
    return finish(data, ras_to_lps(affine), name=name, modality=None, descriptions=(path.name, descrip, intent, aux),
                  header={"description": descrip, "intent": intent})


def _finite_range(data: np.ndarray) -> tuple[float, float]:
    finite = data[np.isfinite(data)]
    return (float(finite.min()), float(finite.max())) if finite.size else (0.0, 0.0)


def _text(hdr, key: str) -> str:
    """A NIfTI header text field (fixed-size bytes) as text; '' when absent."""
    try:
        raw = hdr[key]
        return bytes(raw.item() if hasattr(raw, "item") else raw).decode("latin-1", "replace").strip("\x00 ")
    except Exception:  # noqa: BLE001 - NIfTI-2 or a damaged field: no text
        return ""
