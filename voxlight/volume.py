"""The one in-memory volume type every loader produces.

Convention (docs/architecture.md, "Conventions"): after loading, the voxel grid is
brought to the patient frame LPS -- array axis x grows towards the patient's
Left, y towards Posterior, z towards Superior.  `data` is indexed
``data[z, y, x]`` (C order, x fastest), which is exactly the memory layout
of an OpenGL 3D texture of size (nx, ny, nz).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import numpy as np


class VolumeError(ValueError):
    """A file or request describes a volume we cannot load (clear message)."""


# Sanity limits: anything beyond is a corrupt header, not a scan.
MAX_DIM = 4096
MAX_VOXELS = 2048**3
LABEL_MAX = 64  # a longer description is not a name


@dataclass(frozen=True, eq=False)
class Volume:
    data: np.ndarray
    """Values in physical units (HU for CT), float32 or int16, indexed [z, y, x]."""
    spacing: tuple[float, float, float]
    """Voxel size (sx, sy, sz) in mm along the array's x, y, z axes."""
    modality: str = "OT"
    """DICOM-style modality: "CT", "MR" or "OT" (other/unknown)."""
    direction: np.ndarray = field(default_factory=lambda: np.eye(3))
    """The file's original direction cosines (columns = file i, j, k axes in LPS)."""
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """LPS position in mm of voxel (0, 0, 0) of `data`."""
    source_orientation: str = "LPS"
    """Three-letter code of the file's own axes before reorientation (e.g. "RAS")."""
    name: str = "volume"
    """What the loader was given to call it (its messages use it); not a display label: a file
    name may identify a patient (see `label()`)."""
    header: Mapping[str, str] = field(default_factory=dict)
    """Non-identifying fields of the file's own header: "description" (DICOM
    SeriesDescription, NIfTI descrip, NRRD content), "intent" (NIfTI intent_name),
    "study_description", "study_instance_uid", "series_instance_uid" and "series_key" (DICOM)."""
    corrected: Mapping[str, object] = field(default_factory=dict)
    """What the loader corrected in the acquired geometry by resampling, so a reader knows the grid
    is not the scanner's: "gantry_tilt_deg" (a tilted DICOM stack), "slice_gaps_mm" ([smallest,
    largest] gap of an irregularly spaced one, resampled to the median gap)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "header", {k: str(v).strip() for k, v in dict(self.header).items()
                                            if v is not None and str(v).strip()})
        if self.data.ndim != 3:
            raise VolumeError(f"a volume must be 3-D, got {self.data.ndim}-D data")
        if any(s < 1 for s in self.data.shape):
            raise VolumeError(f"volume has an empty axis: shape {self.shape}")
        if any(s > MAX_DIM for s in self.data.shape) or self.data.size > MAX_VOXELS:
            raise VolumeError(f"absurd volume dimensions {self.shape}")
        if self.data.dtype not in (np.float32, np.int16):
            raise VolumeError(f"volume data must be float32 or int16, got {self.data.dtype}")
        if len(self.spacing) != 3 or not all(np.isfinite(s) and s > 0 for s in self.spacing):
            raise VolumeError(f"voxel spacing must be three positive numbers, got {self.spacing}")

    @property
    def shape(self) -> tuple[int, int, int]:
        """(nx, ny, nz), the order every user-facing output uses."""
        nz, ny, nx = self.data.shape
        return (nx, ny, nz)

    @property
    def extent_mm(self) -> tuple[float, float, float]:
        return tuple(float(n * s) for n, s in zip(self.shape, self.spacing))  # type: ignore[return-value]

    @property
    def value_range(self) -> tuple[float, float]:
        # Cached on first use: volumes are immutable.
        cached = self.__dict__.get("_range")
        if cached is None:
            cached = (float(self.data.min()), float(self.data.max()))
            object.__setattr__(self, "_range", cached)
        return cached

    def __reduce_ex__(self, protocol):
        # Voxels in shared memory (voxlight.shared_array: a DICOMweb fetch's) travel to the
        # render process as a reference, not through its pipe; others as any dataclass does.
        from .shared_array import shared_ref

        ref = shared_ref(self.data)
        if ref is None:
            return super().__reduce_ex__(protocol)
        return _volume_with_shared_data, (ref, {k: v for k, v in self.__dict__.items() if k != "data"})

    def histogram(self, bins: int = 256) -> dict:
        """Voxel counts in `bins` equal bins over `value_range` (for a transfer-function
        editor); computed once per volume and bin count (volumes are immutable)."""
        cache = self.__dict__.setdefault("_histograms", {})
        if bins not in cache:
            lo, hi = self.value_range
            counts, _ = np.histogram(self.data, bins=bins, range=(lo, hi if hi > lo else lo + 1))
            cache[bins] = {"range": [lo, hi], "bins": bins, "counts": counts.tolist()}
        return cache[bins]

    def label(self) -> str:
        """A display name from the header alone: its description (unless longer than a name,
        like an NRRD processing history), else modality and size ("MR 160x232x160"); never
        the file name, which may identify a patient."""
        text = " ".join(str(self.header.get("description", "")).split())
        if 0 < len(text) <= LABEL_MAX:
            return text
        return f"{self.modality} {'x'.join(map(str, self.shape))}"

    def info(self) -> dict:
        """The fields of `voxlight info` and of the service's volume records."""
        return {
            "header": dict(self.header),
            **({"corrected": dict(self.corrected)} if self.corrected else {}),
            "shape": list(self.shape),
            "spacing": [round(float(s), 6) for s in self.spacing],
            "extent_mm": [round(float(e), 4) for e in self.extent_mm],
            "dtype": str(self.data.dtype),
            "range": list(self.value_range),
            "modality": self.modality,
            "orientation": {
                "frame": "LPS",
                "source": self.source_orientation,
                "direction": np.asarray(self.direction, float).round(6).tolist(),
                "origin": [round(float(o), 4) for o in self.origin],
            },
        }


def _volume_with_shared_data(ref, fields: dict) -> Volume:
    """A pickled Volume whose voxels are in shared memory (Volume.__reduce_ex__): checked when made."""
    from .shared_array import attach

    volume = Volume.__new__(Volume)
    object.__setattr__(volume, "data", attach(ref))
    for k, v in fields.items():
        object.__setattr__(volume, k, v)
    return volume
