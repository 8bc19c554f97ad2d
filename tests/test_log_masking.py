"""The one masking rule of the logs (service/logmask.py, issue 24): values that can carry patient
data or a secret are masked, the values of typed parameters are not.

You should see: width=, bins=, mode=lao, converge=true, clip_min=0,0,0.5 and preset=CT-Bone
kept; api_key=, pacs_auth=, session=, a preset or a mode that is not one, an unknown
parameter and every DICOM attribute masked; a DICOMweb path without its UIDs or query; and
every typed query parameter of the API description kept, so a new route's follow.
"""

from __future__ import annotations

import logging

import pytest

from voxlight.service.app import create_app
from voxlight.service.logmask import MASK, AccessLogMask, query_kinds
from voxlight.service.settings import Settings


@pytest.fixture(scope="module")
def doc(tmp_path_factory):
    return create_app(Settings(data_dir=tmp_path_factory.mktemp("data"))).openapi()


@pytest.fixture(scope="module")
def mask(doc):
    return AccessLogMask(query_kinds(doc))


@pytest.mark.parametrize("pair", ["width=512", "bins=128", "mode=lao", "converge=true", "clip_min=0,0,0.5",
                                  "preset=CT-Bone", "preset=MR-Default", "lao_radius_mm=4.5", "format=jpeg",
                                  "azimuth=-30"])
def test_typed_values_are_shown(mask, pair):
    assert mask.mask_target(f"/volumes/demo/render?{pair}") == f"/volumes/demo/render?{pair}"


@pytest.mark.parametrize("pair", ["api_key=s3cret", "pacs_auth=Basic%20abc", "session=Doe%5EJane",
                                  "preset=Doe%5EJane", "mode=PHI-12345", "width=Doe", "PatientID=12345",
                                  "PatientName=DOE*", "StudyDate=20240101", "AccessionNumber=A1", "unknown=1",
                                  "study=1.2.3", "series=4.5.6"])
def test_values_that_can_carry_phi_or_secrets_are_masked(mask, pair):
    name = pair.partition("=")[0]
    assert mask.mask_target(f"/volumes/x/render?width=64&{pair}") == f"/volumes/x/render?width=64&{name}={MASK}"


def test_dicomweb_paths_show_neither_uids_nor_their_query(mask):
    assert mask.mask_target("/dicomweb/pacs/studies?PatientID=PHI-1&PatientName=Doe") == "/dicomweb/pacs/studies?***"
    assert mask.mask_target("/dicomweb/pacs/studies/1.2.3/series/4.5.6?wait=0") == \
        "/dicomweb/pacs/studies/***/series/***?***"


def test_every_typed_query_parameter_of_the_api_is_shown(doc, mask):
    typed = {"integer": "3", "number": "0.5", "boolean": "true"}
    checked = 0
    for path, ops in doc["paths"].items():
        for op in ops.values():
            for p in op.get("parameters", []):
                schema = p.get("schema", {})
                options = [o for o in schema.get("anyOf", [schema]) if o.get("type") != "null"]
                if p["in"] != "query" or len(options) != 1:
                    continue
                value = str(options[0]["enum"][0]) if "enum" in options[0] else typed.get(options[0].get("type"))
                if value is not None:
                    assert mask.shown(p["name"], value), (path, p["name"], value)
                    checked += 1
    assert checked > 40


def test_the_filter_masks_a_log_records_arguments(mask):
    record = logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s"', (
        "127.0.0.1:5", "GET", "/volumes/demo/histogram?bins=64&api_key=k"), None)
    mask.filter(record)
    assert record.getMessage() == '127.0.0.1:5 - "GET /volumes/demo/histogram?bins=64&api_key=***"'


def test_the_start_up_log_names_the_sources_without_their_secrets(tmp_path, monkeypatch, caplog):
    import json

    monkeypatch.setenv("PACS_USER", "radiology")
    monkeypatch.setenv("PACS_PASSWORD", "pw-s3cret")
    monkeypatch.setenv("PACS_TOKEN", "tok-s3cret")
    sources = {"pacs": {"url": "http://127.0.0.1:8042/dicom-web"},
               "secure": {"url": "https://pacs.example/dicom-web", "auth": "basic",
                          "user_env": "PACS_USER", "password_env": "PACS_PASSWORD"},
               "cloud": {"url": "https://dicom.example:8443/v1", "auth": "bearer", "token_env": "PACS_TOKEN"}}
    with caplog.at_level(logging.INFO, logger="voxlight.service.dicomweb"):
        create_app(Settings(data_dir=tmp_path, dicomweb_sources=json.dumps(sources)))
    line = next(r.getMessage() for r in caplog.records if r.getMessage().startswith("DICOMweb sources"))
    assert line == ("DICOMweb sources: pacs (http://127.0.0.1:8042, auth none), secure (https://pacs.example, "
                    "auth basic), cloud (https://dicom.example:8443, auth bearer)")
    for secret in ("radiology", "pw-s3cret", "tok-s3cret"):
        assert secret not in caplog.text
