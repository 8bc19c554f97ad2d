"""Volume readers (DICOM, NIfTI, NRRD, MetaImage, raw+JSON) -> voxlight.volume.Volume.

`load_volume(path)` is the one entry point.  Every volume comes back in the
patient frame LPS (``data[z, y, x]``, x -> Left, y -> Posterior,
z -> Superior); every problem with the input is a `VolumeError`.
"""
from __future__ import annotations

from pathlib import Path

from ..volume import Volume, VolumeError  # noqa: F401
from .loader import load_volume, SUPPORTED  # noqa: F401

__all__ = ["load_volume", "Volume", "VolumeError", "SUPPORTED"]
