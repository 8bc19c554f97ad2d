"""NIfTI-1/-2 (.nii, .nii.gz) via nibabel.  The affine is RAS; it is turned
into LPS before reorientation.  Scaling (scl_slope/scl_inter) is applied by
nibabel's array proxy."""
from __future__ import annotations

from pathlib import Path

import nibabel as nib
import numpy as np

from ..volume import Volume, VolumeError
from ._common import check_dims, check_numeric_dtype, check_payload, finish, nvoxels, ras_to_lps, name_of, reason, value_of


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

    itemsize = np.dtype(hdr.get_data_dtype()).itemsize
    needed = int(hdr.get_data_offset()) + nvoxels(shape) * itemsize
    gz = path.name.lower().endswith(".gz")
    check_payload(needed, path.stat().st_size, path.name, compressed=gz)

    try:
        data = np.asanyarray(img.dataobj)
    except MemoryError:
        raise VolumeError(f"{name_of(path)}: volume too large for memory") from None
    except Exception as e:  # EOFError, zlib.error, OSError, ValueError on truncated data
        raise VolumeError(f"{name_of(path)}: truncated or corrupt NIfTI voxel data: {reason(e)}") from None
    data = np.asarray(data).reshape(shape)

    affine = img.affine
    if affine is None or not np.all(np.isfinite(affine)):
        raise VolumeError(f"{name_of(path)}: invalid NIfTI affine")
    descrip, intent, aux = (_text(hdr, k) for k in ("descrip", "intent_name", "aux_file"))
    return finish(data, ras_to_lps(affine), name=name, modality=None, descriptions=(path.name, descrip, intent, aux),
                  header={"description": descrip, "intent": intent})


def _text(hdr, key: str) -> str:
    """A NIfTI header text field (fixed-size bytes) as text; '' when absent."""
    try:
        raw = hdr[key]
        return bytes(raw.item() if hasattr(raw, "item") else raw).decode("latin-1", "replace").strip("\x00 ")
    except Exception:  # noqa: BLE001 - NIfTI-2 or a damaged field: no text
        return ""
