"""A DICOM series whose geometry the loader corrected (issue 24): a gantry tilt or irregular slice
gaps are resampled onto a regular grid, and the volume's record says so (`"corrected"`), in
GET /volumes/{id} and the listing, for an upload and a DICOMweb fetch alike, and after a restart.

You should see: `{"gantry_tilt_deg": 18.5}` for a stack tilted by 18.5 degrees, the smallest and
largest gap for an irregular one, and no "corrected" for a regular stack.
"""

from __future__ import annotations

import json

import httpx
import pytest

from dicom_series import small_stack
from hostile_pacs import HostilePacs
from service_process import ServiceProcess
from test_same_series import upload
from voxlight.io.dicom import load_dicom


@pytest.fixture(scope="module")
def stacks(tmp_path_factory):
    d = tmp_path_factory.mktemp("corrected")
    return {"tilted": small_stack(d / "tilted", seed="tilted", n=6, tilt_deg=18.5),
            "irregular": small_stack(d / "irregular", seed="irregular", n=5, gaps_mm=[2.0, 2.0, 3.0, 1.0]),
            "regular": small_stack(d / "regular", seed="regular", n=5)}


def test_the_loader_notes_what_it_corrected(stacks):
    assert load_dicom(stacks["tilted"]["files"], "t").corrected == {"gantry_tilt_deg": 18.5}
    irregular = load_dicom(stacks["irregular"]["files"], "i")
    assert irregular.corrected == {"slice_gaps_mm": [1.0, 3.0]} and irregular.spacing[2] == 2.0
    regular = load_dicom(stacks["regular"]["files"], "r")
    assert regular.corrected == {} and "corrected" not in regular.info()


@pytest.mark.http
def test_the_record_says_what_was_corrected(tmp_path, stacks):
    pacs = HostilePacs(stacks["tilted"])
    try:
        def serve():
            return ServiceProcess(tmp_path / "data", tmp_path / "server.log", fake_renderer=True,
                                  idle_refine="false", dicomweb_sources=json.dumps({"pacs": {"url": pacs.url}}))

        with serve() as s, httpx.Client(base_url=s.url, timeout=60) as c:
            irregular = upload(c, stacks["irregular"]["files"])
            regular = upload(c, stacks["regular"]["files"])
            assert irregular.status_code == 201 and regular.status_code == 201, irregular.text + regular.text
            assert irregular.json()["corrected"] == {"slice_gaps_mm": [1.0, 3.0]}
            assert "corrected" not in regular.json()
            fetched = c.post(f"/dicomweb/pacs/studies/{pacs.study}/series/{pacs.series}", params={"wait": 30})
            assert fetched.status_code in (200, 201), fetched.text
            tilted_id = fetched.json()["id"]
            assert fetched.json()["corrected"] == {"gantry_tilt_deg": 18.5}
            assert c.get(f"/volumes/{tilted_id}").json()["corrected"] == {"gantry_tilt_deg": 18.5}
        with serve() as s, httpx.Client(base_url=s.url, timeout=60) as c:  # read back from the store
            listed = {v["id"]: v.get("corrected") for v in c.get("/volumes").json()}
            assert listed[irregular.json()["id"]] == {"slice_gaps_mm": [1.0, 3.0]}
            assert listed[tilted_id] == {"gantry_tilt_deg": 18.5}
            assert listed[regular.json()["id"]] is None
    finally:
        pacs.stop()


@pytest.mark.browser
def test_the_viewer_says_what_was_corrected_beside_the_name(tmp_path, stacks):
    from test_browser import chromium_page

    with ServiceProcess(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false") as s, \
            httpx.Client(base_url=s.url, timeout=60) as c, \
            chromium_page(viewport={"width": 1000, "height": 700}) as (page, errors):
        tilted = upload(c, stacks["tilted"]["files"]).json()["id"]
        regular = upload(c, stacks["regular"]["files"]).json()["id"]
        page.goto(f"{s.url}/?volume={tilted}")
        page.wait_for_function("() => document.getElementById('volume-note').textContent !== ''", timeout=30_000)
        assert page.locator("#volume-note").text_content() == "gantry tilt 18.5° corrected"
        page.select_option("#volume", regular)  # a regular stack: no note
        page.wait_for_function("() => document.getElementById('volume-note').textContent === ''", timeout=30_000)
        assert not page.locator("#volume-note").is_visible()
        assert not errors, errors
