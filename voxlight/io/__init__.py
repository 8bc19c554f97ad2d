"""Volume readers (DICOM, NIfTI, NRRD, MetaImage, raw+JSON) -> voxlight.volume.Volume.

`load_volume(path)` is the one entry point.
"""
from ..volume import Volume, VolumeError  # noqa: F401
