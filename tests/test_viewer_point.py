"""The crosshair point marked in the 3D view (issue 23 item 1), in headless Chromium against the
real service and renderer: a click on a bead in the coronal slice puts the 3D view's marker on
that bead's picture in the frame (the point projected with the camera the frame was cast with,
the frame status's `view`), and a click on the other bead moves it there.
"""

from __future__ import annotations

import re

import httpx
import numpy as np
import pytest

from test_browser import WAIT_MS, Page, browser  # noqa: F401  (the module's browser fixture)
from test_service import Server

pytestmark = [pytest.mark.browser, pytest.mark.http]


@pytest.fixture(scope="module")
def two_beads(tmp_path_factory):
    """A served volume of two bright beads in air, both in the coronal plane through its centre,
    one on each side and at different heights; its id."""
    import nibabel as nib

    d = tmp_path_factory.mktemp("point3d")
    n = 48
    x, y, z = np.meshgrid(*(np.arange(n, dtype=np.float32),) * 3, indexing="ij")
    data = np.full((n, n, n), -1000, np.int16)
    for cx, cz in ((12, 16), (35, 33)):
        data[(x - cx) ** 2 + (y - (n - 1) / 2) ** 2 + (z - cz) ** 2 <= 16] = 1200
    path = d / "beads.nii.gz"
    nib.save(nib.Nifti1Image(data, np.diag([1.0, 1.0, 1.0, 1.0])), str(path))
    s = Server(d / "data", d / "server.log", queue_size=4).start()
    try:
        with httpx.Client(base_url=s.url, timeout=120) as c, open(path, "rb") as f:
            r = c.post("/volumes", files={"file": ("beads.nii.gz", f)})
            assert r.status_code in (200, 201), r.text
            yield s, r.json()["id"]
    finally:
        s.stop()


# The bright pixels of one half (side -1: left, 1: right) of a picture: their centroid as fractions of
# the picture's width and height.
CENTROID = """(pixels, n, side) => {
    let sx = 0, sy = 0, k = 0;
    for (let y = 0; y < n; y++) for (let x = 0; x < n; x++) {
        if ((x < n / 2) !== (side < 0) || pixels[4 * (y * n + x)] < 60) continue;
        sx += x + 0.5; sy += y + 0.5; k++;
    }
    return k ? [sx / k / n, sy / k / n] : null;
}"""


def bead_in_coronal_slice(page, side: int) -> tuple[float, float]:
    """Where on the page the bead of that side of the coronal slice's picture is (its bright centroid)."""
    return page.evaluate("""([side, centroid]) => {
        const img = document.querySelector('.slice[data-plane=coronal] img'), n = 96;
        const c = document.createElement('canvas'); c.width = c.height = n;
        const g = c.getContext('2d'); g.drawImage(img, 0, 0, n, n);
        const at = eval(centroid)(Array.from(g.getImageData(0, 0, n, n).data), n, side);
        const box = img.getBoundingClientRect(), scale = Math.min(box.width / img.naturalWidth, box.height / img.naturalHeight);
        const w = img.naturalWidth * scale, h = img.naturalHeight * scale;   // object-fit: contain
        return [box.left + (box.width - w) / 2 + at[0] * w, box.top + (box.height - h) / 2 + at[1] * h];
    }""", [side, CENTROID])


def test_a_click_in_a_slice_marks_the_point_in_the_3d_view(browser, two_beads):  # noqa: F811
    server, volume = two_beads
    query = f"volume={volume}&preset=CT-Bone&mode=diffuse&layout=2x2&size=128&azimuth=0&elevation=0"
    with Page(browser, viewport={"width": 900, "height": 700}).open(f"{server.url}/?{query}") as v:
        page = v.page
        page.wait_for_selector(".slice[data-plane=coronal] img[src]", timeout=WAIT_MS)
        page.wait_for_function("document.querySelector('.slice[data-plane=coronal]').dataset.point", timeout=WAIT_MS)
        pixels = v.pixels(128)
        beads_3d = {side: page.evaluate(f"([p, n, s]) => ({CENTROID})(p, n, s)", [pixels, 128, side]) for side in (-1, 1)}
        assert all(beads_3d.values()), (beads_3d, max(pixels))  # the anterior view shows both, the patient's right on the left
        for side in (-1, 1, -1):
            before = page.locator(".slice[data-plane=coronal]").get_attribute("data-point")
            page.mouse.click(*bead_in_coronal_slice(page, side))
            page.wait_for_function(f"document.querySelector('.slice[data-plane=coronal]').dataset.point !== '{before}'",
                                   timeout=WAIT_MS)
            mark = page.locator("#point-3d")
            assert mark.is_visible()
            at = (float(mark.get_attribute("data-x")), float(mark.get_attribute("data-y")))
            want, other = beads_3d[side], beads_3d[-side]
            # on the bead clicked (its radius is about 0.08 of the frame), far from the other
            assert abs(at[0] - want[0]) < 0.03 and abs(at[1] - want[1]) < 0.03, (side, at, want)
            assert abs(at[0] - other[0]) > 0.2, (side, at, other)
            # drawn there on the page: the marker's centre over the frame at those fractions
            box, frame = mark.bounding_box(), page.locator("#frame").bounding_box()
            centre = ((box["x"] + box["width"] / 2 - frame["x"]) / frame["width"],
                      (box["y"] + box["height"] / 2 - frame["y"]) / frame["height"])
            assert abs(centre[0] - at[0]) < 0.02 and abs(centre[1] - at[1]) < 0.02, (centre, at)
        v.shot("point-3d")


def test_the_gradient_opacity_curve_and_a_turntable_of_the_edited_tf(browser, two_beads, tmp_path):  # noqa: F811
    """The gradient opacity box brings its curve and an inline TF with it (the picture changes, the
    link carries it); Save turntable then renders that TF, as WebP here (24 frames)."""
    from test_browser import SIZE, UPDATE_DOCS, changed_share

    server, _ = two_beads
    with Page(browser, viewport={"width": 1000, "height": 760}).open(
            f"{server.url}/?preset=CT-Muscle&mode=diffuse&size={SIZE}") as v:
        page = v.page
        assert not page.locator("#gop-editor").is_visible()
        before, seq = v.pixels(), v.seq()
        page.check("#gop-on")
        assert page.locator("#gop-editor").is_visible()
        v.wait_converged(after_seq=seq)
        assert "gradient_opacity" in page.url
        from urllib.parse import unquote

        assert not re.search(r"\.\d{9,}", unquote(page.url)), unquote(page.url)  # its numbers short in the link
        assert "edited transfer function + gradient opacity" in page.inner_text("#frame-label")
        assert changed_share(before, v.pixels()) > 0.2, "the flat soft tissue goes"
        v.shot("gradient-opacity")
        if UPDATE_DOCS:
            from test_browser import ROOT, ARTIFACTS
            import shutil
            shutil.copyfile(ARTIFACTS / "browser-gradient-opacity.png", ROOT / "docs" / "viewer-gradient-opacity.png")
        page.select_option("#turn-format", "webp")
        with page.expect_download(timeout=WAIT_MS * 2) as turn:
            page.click("#save-turn")
        assert turn.value.suggested_filename.endswith(".webp"), turn.value.suggested_filename
        from PIL import Image

        with Image.open(turn.value.path()) as im:
            assert im.n_frames == 24 and im.size == (min(SIZE, 256),) * 2
        # unchecked: the TF as before, without it
        seq = v.seq()
        page.uncheck("#gop-on")
        v.wait_converged(after_seq=seq)
        assert "gradient_opacity" not in page.url
