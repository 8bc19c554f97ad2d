"""The viewer's Segmentations panel in headless Chromium (issue 23 item 8): TotalSegmentator's label
map of its test CT, attached with a label table, is listed with its labels (a colour swatch, a
visibility box and an opacity slider each); picking it draws the organs in the 3D frame, the volume
hidden shows them alone, a label switched off leaves the frame, and the link holds all of it.

You should see (tests/artifacts/browser-segmentation.png, docs/viewer-segmentation.png with
VOXLIGHT_UPDATE_DOCS=1): the abdomen's organs in colour inside the CT's bones, the panel beside.
"""

from __future__ import annotations

import json
import shutil

import httpx
import pytest

from test_browser import ARTIFACTS, ROOT, SIZE, UPDATE_DOCS, WAIT_MS, Page, browser, changed_share  # noqa: F401
from test_service import Server

pytestmark = [pytest.mark.browser, pytest.mark.http]

# The first labels of TotalSegmentator's "total" task (its class map; the same in v1 and v2).
NAMES = {"1": "spleen", "2": "kidney_right", "3": "kidney_left", "4": "gallbladder", "5": "liver",
         "6": "stomach", "7": "pancreas"}


@pytest.fixture(scope="module")
def segmented(tmp_path_factory, shared_data):
    """A served CT with TotalSegmentator's segmentation attached: (server, volume id, its record)."""
    d = tmp_path_factory.mktemp("segviewer")
    folder = shared_data / "ct_abdomen_totalseg"
    s = Server(d / "data", d / "server.log", queue_size=4).start()
    try:
        with httpx.Client(base_url=s.url, timeout=120) as c:
            r = c.post("/volumes", files={"file": ("ct.nii.gz", (folder / "example_ct.nii.gz").read_bytes())})
            assert r.status_code == 201, r.text
            vid = r.json()["id"]
            r = c.post(f"/volumes/{vid}/segmentations", data={"name": "TotalSegmentator"},
                       files={"file": ("seg.nii.gz", (folder / "example_ct_seg_model_output.nii.gz").read_bytes()),
                              "labels": ("labels.json", json.dumps(NAMES))})
            assert r.status_code == 201, r.text
            yield s, vid, r.json()
    finally:
        s.stop()


def _still(p: Page, change) -> list[int]:
    """Do `change` on the page, then the pixels of the converged frame that answers it."""
    before = p.seq()
    change()
    p.wait_converged(after_seq=before)
    return p.pixels(48)


def test_the_panel_lists_the_labels_and_draws_them_in_the_frame(browser, segmented):  # noqa: F811
    server, vid, seg = segmented
    assert len(seg["labels"]) == 61 and seg["labels"][4]["name"] == "liver"
    size = 420 if UPDATE_DOCS else SIZE
    mode = "lao_diffuse" if UPDATE_DOCS else "diffuse"
    with Page(browser, viewport={"width": 1400, "height": 950}) as p:
        p.open(f"{server.url}/?volume={vid}&mode={mode}&size={size}&preset=CT-Bone")
        page = p.page
        page.wait_for_selector(f"#seg-pick option[value='{seg['id']}']", state="attached", timeout=WAIT_MS)
        assert page.locator(f"#seg-pick option[value='{seg['id']}']").text_content() == "TotalSegmentator (61 labels)"
        plain = p.pixels(48)

        drawn = _still(p, lambda: page.select_option("#seg-pick", seg["id"]))
        rows = page.locator("#seg-labels li")
        assert rows.count() == 61
        liver = page.locator("#seg-labels li[data-value='5']")
        assert liver.locator(".seg-name").text_content() == "liver"
        assert liver.locator(".seg-colour").input_value() == seg["labels"][4]["color"]
        assert changed_share(plain, drawn) > 0.2  # the organs, in colour, where the CT-Bone frame was grey or empty
        assert f"segmentation={seg['id']}" in page.url

        alone = _still(p, lambda: page.uncheck("#seg-volume"))
        assert changed_share(drawn, alone) > 0.02 and "show_volume=false" in page.url
        without_liver = _still(p, lambda: liver.locator(".seg-visible").uncheck())
        assert changed_share(alone, without_liver) > 0.02 and "labels=5%3Aoff" in page.url
        red = _still(p, lambda: liver.locator(".seg-visible").check() or liver.locator(".seg-colour").fill("#ff0000"))
        assert "labels=5%3A%23ff0000" in page.url and changed_share(without_liver, red) > 0.02

        # the link reopens the view with its segmentation and the label's colour
        again = page.url
        page.goto(again)
        p.wait_converged()
        page.wait_for_function(f"document.getElementById('seg-pick').value === '{seg['id']}'", timeout=WAIT_MS)
        assert page.locator("#seg-labels li[data-value='5'] .seg-colour").input_value() == "#ff0000"
        assert not page.is_checked("#seg-volume")
        _still(p, lambda: page.check("#seg-volume"))
        p.shot("segmentation")
        if UPDATE_DOCS:
            shutil.copyfile(ARTIFACTS / "browser-segmentation.png", ROOT / "docs" / "viewer-segmentation.png")


def test_the_slices_draw_the_segmentation_too(browser, segmented):  # noqa: F811
    """In the 2x2 layout the axial, coronal and sagittal slices carry the picked segmentation: their
    pictures are asked for with it, and show the labels' colours over the grey."""
    server, vid, seg = segmented
    with Page(browser, viewport={"width": 1400, "height": 950}) as p:
        asked = []
        p.page.on("request", lambda r: asked.append(r.url) if "/slice?" in r.url else None)
        p.open(f"{server.url}/?volume={vid}&mode=diffuse&size={SIZE}&layout=2x2&segmentation={seg['id']}")
        coloured = """() => [...document.querySelectorAll('.slice img')].map((img) => {
            if (!img.complete || !img.naturalWidth) return 0;
            const c = document.createElement('canvas'); c.width = img.naturalWidth; c.height = img.naturalHeight;
            const g = c.getContext('2d'); g.drawImage(img, 0, 0);
            const d = g.getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) if (Math.max(d[i], d[i + 1], d[i + 2]) - Math.min(d[i], d[i + 1], d[i + 2]) > 40) n++;
            return n / (d.length / 4);
        })"""
        p.page.wait_for_function(f"() => ({coloured})().every((share) => share > 0.02)", timeout=WAIT_MS)
        assert {u.split("plane=")[1].split("&")[0] for u in asked if f"segmentation={seg['id']}" in u} == \
            {"axial", "coronal", "sagittal"}
        p.shot("segmentation-slices")
        if UPDATE_DOCS:
            shutil.copyfile(ARTIFACTS / "browser-segmentation-slices.png", ROOT / "docs" / "viewer-segmentation-2x2.png")


def test_another_volume_opens_without_the_last_one_s_segmentation(browser, segmented):  # noqa: F811
    """A segmentation belongs to its volume: after switching to the demo volume no frame of it asks
    for the abdomen's segmentation (the server would answer 404: no such segmentation of the demo),
    the link drops it, and the demo's frame converges."""
    server, vid, seg = segmented
    with Page(browser, viewport={"width": 1400, "height": 950}) as p:
        sent = []
        p.page.on("websocket", lambda ws: ws.on("framesent", lambda payload: sent.append((ws.url, str(payload)))))
        p.open(f"{server.url}/?volume={vid}&mode=diffuse&size={SIZE}&segmentation={seg['id']}")
        before = p.seq()
        sent.clear()
        p.page.select_option("#volume", "demo")
        p.wait_converged(after_seq=before)
        demo_frames = [m for url, m in sent if "/volumes/demo/" in url]
        assert demo_frames and not any(seg["id"] in m for m in demo_frames), (sent[:3], demo_frames[:3])
        assert "segmentation=" not in p.page.url
        assert p.page.locator("#seg-pick").input_value() == ""
        assert not p.errors
