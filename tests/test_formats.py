"""One format registry (voxlight/io/formats.py) read by the loader, the upload checks
and the API description: a format added there is loadable and uploadable at once."""

from __future__ import annotations

import importlib

import numpy as np
import pytest

from voxlight.io import formats, load_volume
from voxlight.service.store import UploadError, VolumeStore


def test_every_reader_resolves():
    for f in formats.FORMATS:
        module, function = f.reader.split(":")
        assert callable(getattr(importlib.import_module(f"voxlight.io.{module}"), function)), f


def test_suffixes_and_stems():
    assert formats.suffix_of("Head.NII.GZ") == ".nii.gz" and formats.stem("Head.nii.gz") == "Head"
    assert formats.format_of("a/b/x.mhd").companions and formats.format_of("x.nrrd").companions is None
    assert formats.format_of("notes.txt") is None and formats.stem("scan.zip") == "scan"
    assert ".zip" in formats.single_file_suffixes() and ".mhd" not in formats.single_file_suffixes()
    listed = {d["suffix"]: d for d in formats.describe()}
    assert listed[".raw"]["needs_zip"] and not listed[".nii"]["needs_zip"]


@pytest.fixture()
def new_format(monkeypatch):
    """A format that exists only as a registry entry (read by the NRRD reader)."""
    entry = formats.Format("test-format", (".vxt",), "nrrd_io:load_nrrd", "a format added in a test")
    monkeypatch.setattr(formats, "FORMATS", formats.FORMATS + (entry,))
    return entry


def _nrrd(path):
    import nrrd

    nrrd.write(str(path), np.full((6, 7, 8), 100, np.int16), {"space": "left-posterior-superior",
                                                              "space directions": np.eye(3)})
    return path


def test_a_registered_format_is_loaded_and_uploaded(new_format, tmp_path):
    f = _nrrd(tmp_path / "ball.vxt")
    assert load_volume(f).shape == (6, 7, 8)
    store = VolumeStore(tmp_path / "data", max_voxels=10**6, max_extracted_bytes=10**8)
    store.load_all()
    ws = store.workspace()
    (ws / "upload.bin").write_bytes(f.read_bytes())
    rec = store.ingest(ws / "upload.bin", "ball.vxt")
    assert rec.meta["format"] == "test-format" and rec.meta["name"] == "OT 6x7x8"  # the header's, not the file's
    assert any(d["suffix"] == ".vxt" for d in formats.describe())


def test_companion_formats_must_come_zipped(tmp_path):
    store = VolumeStore(tmp_path / "data", max_voxels=10**6, max_extracted_bytes=10**8)
    store.load_all()
    for name in ("x.mhd", "x.raw", "x.nhdr", "x.dcm", "x.json"):
        ws = store.workspace()
        (ws / "upload.bin").write_bytes(b"x")
        with pytest.raises(UploadError) as err:
            store.ingest(ws / "upload.bin", name)
        assert err.value.status == 415 and "zip" in err.value.detail, name
