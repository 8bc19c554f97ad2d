"""Labels and identity of uploaded volumes: the modality and the listed name come from
the file's own header (and the modality guess may use its own file name), never a
server path; the listed name is never the file name, which may identify a patient.

You should see: an MR NIfTI uploaded as MR.nii.gz listed as MR, a NIfTI whose header
says "T1w MPRAGE" listed under that name and as MR whatever the file is called, a
volume without a description listed as "<modality> <size>", a client's own name kept,
and a broken upload answered with the uploader's file name and no path of the server.
"""

from __future__ import annotations

import json
import shutil

import nibabel as nib
import numpy as np
import pytest

from voxlight.io import load_volume
from voxlight.service.store import UploadError, VolumeStore

PHI_NAME = "Doe^Jane_PHI-12345.nii.gz"


@pytest.fixture()
def store(tmp_path):
    s = VolumeStore(tmp_path / "data", max_voxels=10**8, max_extracted_bytes=10**9)
    s.load_all()
    return s


def ingest(store: VolumeStore, source, filename: str, name: str | None = None):
    ws = store.workspace()
    shutil.copyfile(source, ws / "upload.bin")
    return store.ingest(ws / "upload.bin", filename, name)


def _nifti(path, descrip: str = "", values=(0, 200)):
    data = np.zeros((12, 10, 8), np.int16)
    data[3:9, 3:7, 2:6] = values[1]
    img = nib.Nifti1Image(data, np.diag([1.0, 1.0, 1.5, 1.0]))
    if descrip:
        img.header["descrip"] = descrip.encode()
    nib.save(img, path)
    return path


def test_an_mr_nifti_upload_is_labelled_mr(store, shared_data):
    src = shared_data / "mr_head_seg3d" / "MR.nii.gz"
    assert load_volume(src).modality == "MR"  # as `voxlight info` says
    rec = ingest(store, src, "MR.nii.gz")
    assert rec.meta["modality"] == "MR", rec.meta
    assert rec.meta["header"] == {"description": "NRRD i2nii v1.0.0707"}
    assert rec.meta["name"] == "NRRD i2nii v1.0.0707"  # the header's description


def test_the_header_names_the_volume_never_the_file(store, tmp_path):
    rec = ingest(store, _nifti(tmp_path / "a.nii.gz", "T1w MPRAGE"), PHI_NAME)
    assert rec.meta["modality"] == "MR"  # guessed from the header's description
    assert rec.meta["name"] == "T1w MPRAGE"
    stored = (store.data_dir / rec.id / "meta.json").read_text()
    assert "Doe" not in stored and "12345" not in stored, stored
    # nothing in the header to name it by: modality and size (x, y, z)
    plain = ingest(store, _nifti(tmp_path / "b.nii.gz"), PHI_NAME)
    assert plain.meta["name"] == "OT 12x10x8" and plain.meta["header"] == {}
    # a description longer than a name is not one
    long = ingest(store, _nifti(tmp_path / "c.nii.gz", "x" * 70), PHI_NAME)
    assert long.meta["name"] == "OT 12x10x8" and long.meta["header"]["description"] == "x" * 70
    # the client may name it explicitly
    named = ingest(store, _nifti(tmp_path / "d.nii.gz"), PHI_NAME, name="brain, baseline")
    assert named.meta["name"] == "brain, baseline"
    # and a restart lists the same
    again = VolumeStore(store.data_dir, max_voxels=10**8, max_extracted_bytes=10**9)
    again.load_all()
    assert {r.id: r.meta["name"] for r in again.list()} == {
        r.id: r.meta["name"] for r in (rec, plain, long, named)}
    assert again.lookup(rec.id).volume.header == {"description": "T1w MPRAGE"}


def test_a_broken_upload_names_neither_the_uploaded_file_nor_a_server_path(store, tmp_path):
    good = _nifti(tmp_path / "scan.nii.gz").read_bytes()
    cut = tmp_path / "cut.nii.gz"
    cut.write_bytes(good[: len(good) // 2])
    for data in (cut, tmp_path / "junk"):
        if not data.exists():
            data.write_bytes(b"\x1f\x8b" + b"not really gzip" * 20)
        with pytest.raises(UploadError) as err:
            ingest(store, data, "scan.nii.gz")
        detail = err.value.detail
        # its kind, not its name: the name may be a patient's (issue 22)
        assert err.value.status == 400 and "the .nii.gz file" in detail and "scan" not in detail, detail
        assert str(store.data_dir) not in detail and ".incoming" not in detail and "upload" not in detail, detail
    assert not any((store.data_dir / ".incoming").iterdir())  # the work spaces are gone


def test_info_prints_the_header_labels(tmp_path, capsys):
    from voxlight.cli import main

    assert main(["info", str(_nifti(tmp_path / "x.nii.gz", "T2 FLAIR axial"))]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["modality"] == "MR" and info["header"] == {"description": "T2 FLAIR axial"}


def test_a_dicom_series_is_named_by_its_description_and_keeps_its_uids(store, tmp_path):
    import zipfile

    from pydicom.uid import MRImageStorage

    from dicom_series import PHI, _save, _slice, _uid

    folder = tmp_path / "series"
    folder.mkdir()
    study, series = _uid("labels-study"), _uid("labels-series")
    for k in range(6):
        px = np.zeros((16, 16), np.int16)
        px[4:12, 4:12] = 300
        _save(_slice(_uid(f"labels-{k}"), study=study, series=series, k=k, rows=16, cols=16, pixels=px,
                     position=(0, 0, 3.0 * k), orientation=(1, 0, 0, 0, 1, 0), spacing=(1.0, 1.0), thickness=3.0,
                     modality="MR", sop_class=MRImageStorage, patient=PHI, description="AX T1 POST"),
              folder / f"IM{k}.dcm")
    archive = tmp_path / "a.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(folder.iterdir()):
            zf.write(f, f.name)
    rec = ingest(store, archive, "Doe^Jane_PHI-12345.zip")
    assert (rec.meta["modality"], rec.meta["name"]) == ("MR", "AX T1 POST")
    assert rec.meta["header"] == {"description": "AX T1 POST", "study_description": "voxlight test study",
                                  "study_instance_uid": study,
                                  "series_instance_uid": series,
                                  "series_key": rec.meta["header"]["series_key"]}  # a hash of the UIDs (issue 24)
    assert len(rec.meta["header"]["series_key"]) == 64
    stored = (store.data_dir / rec.id / "meta.json").read_text()
    for phi in (*PHI.values(), "Doe", "12345"):
        assert phi not in stored, phi
