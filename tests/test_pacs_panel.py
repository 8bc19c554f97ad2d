"""The viewer's PACS panel lists a study's date, patient ID, name and accession number in columns
of their own, and leaves a date the PACS did not send empty (issue 24; service/static/pacs.js).

A stand-in DICOMweb source on loopback answers the study search (QIDO-RS) with two studies,
one without a date; the page searches it in headless Chromium.
"""

from __future__ import annotations

import contextlib
import http.server
import io
import json
import threading

import pytest

pytestmark = [pytest.mark.http, pytest.mark.browser]

STUDIES = [
    {"0020000D": {"vr": "UI", "Value": ["1.2.840.1.1"]}, "00080020": {"vr": "DA", "Value": ["20240131"]},
     "00100020": {"vr": "LO", "Value": ["ID-4711"]}, "00100010": {"vr": "PN", "Value": [{"Alphabetic": "Roe^Richard"}]},
     "00080050": {"vr": "SH", "Value": ["ACC-99"]}, "00081030": {"vr": "LO", "Value": ["CT head"]},
     "00080061": {"vr": "CS", "Value": ["CT"]}},
    {"0020000D": {"vr": "UI", "Value": ["1.2.840.1.2"]}, "00100020": {"vr": "LO", "Value": ["ID-4712"]},
     "00080050": {"vr": "SH", "Value": ["ACC-100"]}, "00080061": {"vr": "CS", "Value": ["MR"]}},
]


SERIES = [  # of the first study: the PACS renders the first series, not the second
    {"0020000E": {"vr": "UI", "Value": ["1.2.840.1.1.1"]}, "00080060": {"vr": "CS", "Value": ["CT"]},
     "00200011": {"vr": "IS", "Value": [1]}, "00201209": {"vr": "IS", "Value": [40]}},
    {"0020000E": {"vr": "UI", "Value": ["1.2.840.1.1.2"]}, "00080060": {"vr": "CS", "Value": ["CT"]},
     "00200011": {"vr": "IS", "Value": [2]}, "00201209": {"vr": "IS", "Value": [40]}},
]


def _png() -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.new("L", (32, 32), 200).save(out, "PNG")
    return out.getvalue()


class _Qido(http.server.BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 - http.server's name
        path = self.path.split("?")[0]
        if path.endswith("/rendered"):
            rendered = "/series/1.2.840.1.1.1/" in path
            return self._send(200 if rendered else 404, _png() if rendered else b"{}",
                              "image/png" if rendered else "application/json")
        body = json.dumps(STUDIES if path.endswith("/studies") else
                          SERIES if path.endswith("/series") else []).encode()
        self._send(200, body, "application/dicom+json")

    def _send(self, status, body, ctype):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture
def qido():
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Qido)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}/dicom-web"
    server.shutdown()
    server.server_close()


@contextlib.contextmanager
def searched_studies(tmp_path, qido):
    """The viewer of a service whose one DICOMweb source is `qido`, its studies searched:
    (page, the page's console errors)."""
    from service_process import ServiceProcess
    from test_browser import chromium_page

    sources = json.dumps({"pacs": {"url": qido}})
    with ServiceProcess(tmp_path / "data", fake_renderer=True, dicomweb_sources=sources, demo="true") as server, \
            chromium_page(viewport={"width": 1000, "height": 700}) as (page, errors):
        page.goto(server.url + "/")
        page.wait_for_selector("#pacs:not([hidden])", timeout=30_000)
        page.click("#pacs-go")
        yield page, errors


def test_the_study_list_has_date_patient_id_and_accession_columns(tmp_path, qido):
    with searched_studies(tmp_path, qido) as (page, errors):
        page.wait_for_selector("#pacs-studies li", timeout=30_000)
        rows = page.locator("#pacs-studies li")
        assert rows.count() == 2

        def cells(i):
            return {c: rows.nth(i).locator(f"[data-col={c}]").text_content()
                    for c in ("date", "patient_id", "patient_name", "accession", "description", "modalities")}

        assert cells(0) == {"date": "2024-01-31", "patient_id": "ID-4711", "patient_name": "Roe Richard",
                            "accession": "ACC-99", "description": "CT head", "modalities": "CT"}
        assert cells(1) == {"date": "", "patient_id": "ID-4712", "patient_name": "", "accession": "ACC-100",
                            "description": "", "modalities": "MR"}
        assert "?" not in rows.nth(1).text_content()
        assert not errors, errors


def test_a_series_has_the_thumbnail_the_pacs_renders_and_none_where_it_renders_none(tmp_path, qido):
    with searched_studies(tmp_path, qido) as (page, errors):
        page.locator("#pacs-studies li").first.locator("button").click()
        page.wait_for_selector("#pacs-series li img.thumb", timeout=30_000)
        rows = page.locator("#pacs-series li")
        assert rows.count() == 2
        page.wait_for_function("() => document.querySelector('#pacs-series li img.thumb').naturalWidth === 32")
        page.wait_for_timeout(500)  # the second row's thumbnail request has answered 404 by now
        assert rows.nth(0).locator("img.thumb").count() == 1 and rows.nth(1).locator("img.thumb").count() == 0
        assert not page.locator("#pacs-status.error").count(), page.locator("#pacs-status").text_content()
        assert page.locator("#pacs-status").text_content().startswith("2 series")
        assert not errors, errors


def test_a_series_being_fetched_shows_its_labelled_preview_then_the_whole_series(tmp_path):
    """Opening a series, the panel opens the volume once its first instances are in (issue 20, item 3):
    the 3D frame appears, labelled "preview · 6 of 8 instances", while the PACS still holds the last
    two, and the slice cells say "slices after the fetch"; once they arrive the frame on screen is of
    the whole series and the slices load (fails before: no frame until the last instance)."""
    from dicom_series import small_stack
    from hostile_pacs import HostilePacs
    from service_process import ServiceProcess
    from test_browser import chromium_page

    stack = small_stack(tmp_path / "stack", seed="pacs-panel-preview", n=8)
    pacs = HostilePacs(stack)
    pacs.hold_s = 300.0  # released by the test, not by time
    pacs.hold_last(2)
    sources = json.dumps({"pacs": {"url": pacs.url}})
    try:
        with ServiceProcess(tmp_path / "data", fake_renderer=True, dicomweb_sources=sources, demo="true") as server, \
                chromium_page(viewport={"width": 1000, "height": 700}) as (page, errors):
            page.goto(f"{server.url}/?source=pacs&study={pacs.study}&series={pacs.series}&layout=2x2")
            page.wait_for_function("() => (document.getElementById('frame').dataset.fetchPreview || '')"
                                   ".startsWith('preview · 6 of 8 instances')", timeout=60_000)
            assert not pacs.let_go.is_set() and page.evaluate("document.body.dataset.pacsState") == "preview"
            assert "preview · 6 of 8 instances" in page.locator("#frame-label").text_content()
            assert page.evaluate("document.getElementById('frame').naturalWidth") > 0
            assert "slices after the fetch" in page.locator(".slice[data-plane=axial] .slice-label").text_content()

            pacs.let_go.set()
            page.wait_for_function("() => document.body.dataset.pacsState === 'ready' && "
                                   "document.getElementById('frame').dataset.fetchPreview === ''", timeout=60_000)
            assert "preview" not in page.locator("#frame-label").text_content()
            page.wait_for_function("() => document.querySelector('.slice[data-plane=axial] img').naturalWidth > 0",
                                   timeout=30_000)
            assert not page.locator("#pacs-status.error").count(), page.locator("#pacs-status").text_content()
            assert not errors, errors
    finally:
        pacs.let_go.set()
        pacs.stop()
