"""The one format registry: file suffix -> reader -> whether it needs companions.

The loader dispatches through it (voxlight/io/loader.py), the service's upload
checks and its OpenAPI description read it (service/store.py,
service/routes/volumes.py), and GET /formats lists it for the viewer.  A new
format is its reader module and one entry here (CONTRIBUTING.md).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath


@dataclass(frozen=True)
class Format:
    name: str
    """What a stored volume's `format` says (nifti, nrrd, ...)."""
    suffixes: tuple[str, ...]
    """Lower-case file name endings, longest first where they overlap (.nii.gz before .nii)."""
    reader: str
    """"module:function" in voxlight.io, called as function(path, name) -> Volume (imported when needed)."""
    description: str
    companions: str | None = None
    """None: the file alone is the volume.  Else what it needs beside it (a header's data
    file ...): such a file is read from a folder or a .zip holding both."""
    primary: bool = True
    """The file that names a volume in a folder or zip (False: a companion-only file such as .raw)."""

    def load(self, path: Path, name: str):
        module, function = self.reader.split(":")
        return getattr(importlib.import_module(f"voxlight.io.{module}"), function)(path, name)


FORMATS: tuple[Format, ...] = (
    Format("nifti", (".nii.gz", ".nii"), "nifti:load_nifti", "NIfTI-1/2"),
    Format("nrrd", (".nrrd",), "nrrd_io:load_nrrd", "NRRD"),
    Format("nrrd", (".nhdr",), "nrrd_io:load_nrrd", "NRRD detached header",
           companions="a detached NRRD header (.nhdr) needs its data file"),
    Format("metaimage", (".mha",), "metaimage:load_metaimage", "MetaImage"),
    Format("metaimage", (".mhd",), "metaimage:load_metaimage", "MetaImage header",
           companions="a MetaImage header (.mhd) needs its .raw data file"),
    Format("raw+json", (".json",), "rawjson:load_rawjson", "raw voxels described by a JSON sidecar",
           companions="a raw+JSON sidecar needs its .raw data file"),
    Format("raw+json", (".raw",), "rawjson:load_rawjson", "raw voxels (with a same-named .json sidecar)",
           companions="raw voxels need their JSON sidecar", primary=False),
    Format("dicom", (".dcm",), "dicom:load_dicom_file", "DICOM (a series: a folder or .zip of its slices)",
           companions="a DICOM series needs all its slices", primary=False),
)
ZIP_SUFFIX = ".zip"
"""A zip holds one volume: a file of any format above with its companions, or a DICOM series."""


def suffix_of(filename: str) -> str:
    """The registry suffix a file name ends with, else its last suffix (lower case)."""
    name = PurePosixPath(str(filename).replace("\\", "/")).name.lower()
    for fmt in FORMATS:
        for s in fmt.suffixes:
            if name.endswith(s) and len(name) > len(s):
                return s
    return PurePosixPath(name).suffix


def format_of(filename: str) -> Format | None:
    suffix = suffix_of(filename)
    return next((f for f in FORMATS if suffix in f.suffixes), None)


def stem(filename: str) -> str:
    """The file name without its registry (or .zip) suffix."""
    name = PurePosixPath(str(filename).replace("\\", "/")).name
    suffix = suffix_of(name)
    if suffix and (suffix == ZIP_SUFFIX or format_of(name) is not None):
        return name[: -len(suffix)]
    return name


def single_file_suffixes() -> tuple[str, ...]:
    """What one uploaded file may end with: formats without companions, and .zip."""
    return tuple(s for f in FORMATS if f.companions is None for s in f.suffixes) + (ZIP_SUFFIX,)


def primary_suffixes() -> tuple[str, ...]:
    return tuple(s for f in FORMATS if f.primary for s in f.suffixes)


def describe() -> list[dict]:
    """GET /formats: each suffix, its format and whether it must come in a .zip with its companions."""
    out = [{"suffix": s, "format": f.name, "description": f.description, "needs_zip": f.companions is not None,
            **({"companions": f.companions} if f.companions else {})} for f in FORMATS for s in f.suffixes]
    out.append({"suffix": ZIP_SUFFIX, "format": "zip", "needs_zip": False,
                "description": "a zip of one volume: any format above with its companions, or a DICOM series"})
    return out


def summary() -> str:
    """One line for help texts and the OpenAPI description."""
    single = ", ".join(s for s in single_file_suffixes() if s != ZIP_SUFFIX)
    zipped = ", ".join(f"{s} + companions" for f in FORMATS if f.companions and f.primary for s in f.suffixes)
    return f"{single}, or a .zip holding a DICOM series or one of {zipped}"
