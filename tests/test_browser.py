"""The viewer in headless Chromium (Debian's /usr/bin/chromium driven by Playwright), against
the real service and renderer, with small frames (?size=) so it stays quick.

You should see (screenshots of each state in tests/artifacts/browser-*.png):
- progress that says what the frame on screen is: "drag preview" while dragging, "refining
  k/n" with a total that never changes for one state, "converged" at the end, each labelled
  with the mode and preset it was rendered with (after a mode change the old frame keeps its
  old label until the new mode's frames arrive);
- window/level (ctrl-drag, the numeric fields) and the TF editor change the picture;
- the crop box hides the cut-away half; keyboard orbit/zoom/reset and a two-finger pinch;
- Save PNG writes the converged frame with its parameters in PNG text chunks, and the
  copied link reopens the same view;
- an uploaded MR NIfTI listed and rendered as MR; the layout fits a 390 px wide phone;
- with an API key: a sign-in form, then the page works, and no request URL carries the key.
VOXLIGHT_UPDATE_DOCS=1 copies the README's screenshots to docs/.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

from test_service import Server

pytestmark = [pytest.mark.browser, pytest.mark.http]

CHROMIUM = os.environ.get("VOXLIGHT_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "tests" / "artifacts"
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
UPDATE_DOCS = os.environ.get("VOXLIGHT_UPDATE_DOCS") == "1"
SIZE = 448 if UPDATE_DOCS else 192  # frame edge (?size=): small frames keep the suite quick
WAIT_MS = 120_000
CONVERGED = "#frame[data-converged=true]"


def _playwright():
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if IN_CI:
            raise
        pytest.skip("playwright is not installed (pip install -e '.[test]')")
    if not Path(CHROMIUM).is_file() and shutil.which("chromium") is None:
        if IN_CI:
            pytest.fail(f"chromium not found at {CHROMIUM} (apt-get install chromium)")
        pytest.skip("chromium is not installed (apt-get install chromium)")
    return sync_playwright


@contextmanager
def chromium():
    sync_playwright = _playwright()
    exe = CHROMIUM if Path(CHROMIUM).is_file() else shutil.which("chromium")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@contextmanager
def chromium_page(**page_options):
    """A page of headless Chromium and the list its JavaScript errors go to (tests/test_dicomweb.py)."""
    with chromium() as b:
        errors: list[str] = []
        page = b.new_page(**page_options)
        page.on("pageerror", lambda e: errors.append(str(e)))
        yield page, errors


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def viewer_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("browser")
    s = Server(d / "data", d / "server.log", queue_size=4).start()
    yield s
    s.stop()


class Page:
    """A page of its own browser context, with its JavaScript errors and frame log."""

    def __init__(self, browser, **options):
        self.context = browser.new_context(**options)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))

    def open(self, url: str, converged: bool = True):
        self.page.goto(url)
        self.page.wait_for_selector("#frame[data-frames]", timeout=WAIT_MS)
        self.page.evaluate("""() => {   // every frame shown, as the page labelled it
            window.__frames = [];
            const img = document.getElementById('frame');
            new MutationObserver(() => {
                const d = img.dataset;
                window.__frames.push({kind: d.kind, step: +d.step, total: +d.total, mode: d.mode, seq: +d.seq,
                    text: document.getElementById('progress-text').textContent,
                    label: document.getElementById('frame-label').textContent});
            }).observe(img, {attributes: true, attributeFilter: ['data-frames']});
        }""")
        if converged:
            self.wait_converged()
        return self

    def wait_converged(self, after_seq: int | None = None):
        """Until a converged frame is on screen (one answering a request after `after_seq`)."""
        if after_seq is None:
            self.page.wait_for_selector(CONVERGED, timeout=WAIT_MS)
        else:
            self.page.wait_for_function(f"""() => {{ const d = document.getElementById('frame').dataset;
                return d.converged === 'true' && +d.seq > {after_seq}; }}""", timeout=WAIT_MS)

    def frames(self) -> list[dict]:
        return self.page.evaluate("window.__frames")

    def seq(self) -> int:
        """The request number the frame on screen answers."""
        return int(self.page.locator("#frame").get_attribute("data-seq"))

    def frame_count(self) -> int:
        return int(self.page.locator("#frame").get_attribute("data-frames"))

    def wait_new_frame(self, after: int, kind: str | None = None):
        cond = f"+document.getElementById('frame').dataset.frames > {after}"
        if kind:
            cond += f" && document.getElementById('frame').dataset.kind === '{kind}'"
        self.page.wait_for_function(cond, timeout=WAIT_MS)

    def pixels(self, n: int = 32) -> list[int]:
        """The displayed frame drawn into an n x n canvas (RGBA, row 0 at the top), once it has
        been decoded: the viewer labels a frame as it sets the image's source, so a frame that
        is labelled converged may not be drawable yet (it drew as black)."""
        return self.page.evaluate("""async (n) => {
            const img = document.getElementById('frame');
            await img.decode();
            const c = document.createElement('canvas'); c.width = n; c.height = n;
            const g = c.getContext('2d'); g.drawImage(img, 0, 0, n, n);
            return Array.from(g.getImageData(0, 0, n, n).data);
        }""", n)

    def stage_centre(self) -> tuple[float, float]:
        box = self.page.locator("#stage").bounding_box()
        return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2

    def drag(self, dx: float, dy: float, steps: int = 12, modifiers: tuple[str, ...] = ()):
        x, y = self.stage_centre()
        kb = self.page.keyboard
        for m in modifiers:
            kb.down(m)
        self.page.mouse.move(x, y)
        self.page.mouse.down()
        for i in range(1, steps + 1):
            self.page.mouse.move(x + dx * i / steps, y + dy * i / steps)
            time.sleep(0.04)
        self.page.mouse.up()
        for m in modifiers:
            kb.up(m)

    def shot(self, name: str):
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        self.page.screenshot(path=str(ARTIFACTS / f"browser-{name}.png"))
        if UPDATE_DOCS and name in DOCS_SHOTS:
            shutil.copyfile(ARTIFACTS / f"browser-{name}.png", ROOT / "docs" / DOCS_SHOTS[name])

    def __enter__(self) -> "Page":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        self.context.close()
        if exc_type is None:
            assert not self.errors, self.errors


DOCS_SHOTS = {"converged": "viewer.png", "window-level": "viewer-window.png", "phone": "viewer-phone.png",
              "2x2": "viewer-2x2.png", "mip": "viewer-mip.png", "crop-lit": "viewer-crop-lit.png"}


def mean_diff(a: list[int], b: list[int]) -> float:
    return sum(abs(x - y) for x, y in zip(a, b)) / len(a)


def changed_share(a: list[int], b: list[int], threshold: int = 8) -> float:
    """The share of the pixels showing the volume (in either picture) whose colour changed."""
    shown = changed = 0
    for i in range(0, len(a), 4):
        pa, pb = a[i:i + 3], b[i:i + 3]
        if max(pa) or max(pb):
            shown += 1
            changed += max(abs(x - y) for x, y in zip(pa, pb)) > threshold
    return changed / max(shown, 1)


def url(server, **q) -> str:
    from urllib.parse import urlencode

    return f"{server.url}/?{urlencode({'size': SIZE, **q})}"


# --------------------------------------------------------------------------- 1. honest progress
def test_progress_says_what_the_frame_on_screen_is(browser, viewer_server):
    with Page(browser, viewport={"width": 1000, "height": 760}).open(url(viewer_server, mode="lao_diffuse")) as v:
        page = v.page
        assert page.locator("#progress-text").inner_text() == "converged"
        assert page.locator("#frame-label").inner_text().startswith("LAO + diffuse · CT-Bone")
        assert "raycast" in page.locator("#timings").inner_text()
        first = v.frames()
        v.shot("opened")
        before = v.pixels()

        # while dragging: drag previews, never "converged"
        n = v.frame_count()
        x, y = v.stage_centre()
        page.mouse.move(x, y)
        page.mouse.down()
        for i in range(1, 16):
            page.mouse.move(x + 8 * i, y + 2 * i)
            time.sleep(0.04)
        v.wait_new_frame(n, kind="preview")
        assert page.locator("#progress-text").inner_text() == "drag preview (low resolution)"
        assert page.locator("#frame").get_attribute("data-converged") == "false"
        v.shot("drag")
        seq = v.seq()
        page.mouse.up()
        v.wait_converged(after_seq=seq)
        assert mean_diff(before, v.pixels()) > 1.0, "the picture did not change after the drag"
        assert "az 30°" not in page.locator("#camera-text").inner_text()  # it opens at azimuth 30

        # a mode change: the old frame keeps its label until the new mode's frames arrive,
        # which count up to a total that never changes, then converge
        seen = len(v.frames())
        page.select_option("#mode", "scattering")
        assert "LAO + diffuse" in page.locator("#frame-label").inner_text()
        page.wait_for_function("document.getElementById('frame').dataset.mode === 'scattering'", timeout=WAIT_MS)
        if page.locator("#frame").get_attribute("data-kind") == "refining":
            assert page.locator("#progress-text").inner_text().startswith("refining ")
            v.shot("refining")
        v.wait_converged()
        after = [f for f in v.frames()[seen:] if f["mode"] == "scattering"]
        assert after and all(f["label"].startswith("scattering · CT-Bone") for f in after), after
        refining = [f for f in after if f["kind"] == "refining"]
        assert len({f["total"] for f in after}) == 1, f"the total moved: {after}"
        assert [f["step"] for f in refining] == sorted(f["step"] for f in refining), after
        assert all(f["text"] == f"refining {f['step']}/{f['total']}" for f in refining), refining
        assert after[-1]["kind"] == "converged" and after[-1]["text"] == "converged"
        assert page.locator("#progress").get_attribute("value") == "100"
        assert first, "frames were logged"


# --------------------------------------------------------------------------- 2. window/level, TF editor
def test_window_level_and_the_tf_editor_change_the_picture(browser, viewer_server):
    with Page(browser, viewport={"width": 1000, "height": 760}).open(url(viewer_server, mode="diffuse")) as v:
        page = v.page
        level0, width0 = float(page.input_value("#wl-level")), float(page.input_value("#wl-width"))
        assert (round(level0, 1), round(width0, 1)) == (312.5, 657.8)  # CT-Bone's window (its inner points)
        before = v.pixels()
        # ctrl-drag: horizontal widens, vertical raises the level
        seq = v.seq()
        v.drag(100, 120, modifiers=("Control",))
        v.wait_converged(after_seq=seq)
        level1, width1 = float(page.input_value("#wl-level")), float(page.input_value("#wl-width"))
        assert level1 > level0 + 20 and width1 > width0 * 1.2, (level1, width1)
        assert "tf_shift=" in page.url and "tf_scale=" in page.url
        assert "(windowed)" in page.locator("#frame-label").inner_text()
        windowed = v.pixels()
        assert changed_share(before, windowed) > 0.1
        v.shot("window-level")
        # the numeric fields: a narrow bone window
        n = v.frame_count()
        page.fill("#wl-level", "900")
        page.fill("#wl-width", "300")
        page.locator("#wl-width").press("Enter")
        page.locator("#stage").focus()
        v.wait_new_frame(n)
        # the fields show the window of the frame on screen: wait for the one of the last change
        page.wait_for_function("""() => { const d = document.getElementById('frame').dataset;
            return d.converged === 'true' && Math.abs(+document.getElementById('wl-width').value - 300) < 0.5
                && Math.abs(+document.getElementById('wl-level').value - 900) < 0.5; }""", timeout=WAIT_MS)
        assert changed_share(windowed, v.pixels()) > 0.1
        # the narrow window brings CT-Bone's last point (3071 HU, a range marker) into the histogram's
        # range: it is no handle (a click there grabs nothing)
        marker = page.evaluate("""() => { const c = document.getElementById('tf-editor'), e = c.editor;
            const p = e.points[e.points.length - 1], [lo, hi] = e.range(), r = c.getBoundingClientRect();
            const at = {clientX: r.left + e.toX(p[0]) * r.width / c.width, clientY: r.top + e.toY(p[4]) * r.height / c.height};
            const inner = e.points[e.points.length - 2];
            const near = {clientX: r.left + e.toX(inner[0]) * r.width / c.width,
                          clientY: r.top + e.toY(inner[4]) * r.height / c.height};
            return {inside: p[0] > lo && p[0] < hi, hit: e.hit(at), inner: e.hit(near), n: e.points.length}; }""")
        assert marker["inside"] and marker["hit"] is None and marker["inner"] == marker["n"] - 2, marker
        seq = v.seq()
        page.click("#wl-reset")
        v.wait_converged(after_seq=seq)
        page.wait_for_function("!location.search.includes('tf_shift')", timeout=WAIT_MS)

        # the TF editor: a click adds a point (the curve is the new, inline TF), a double-click removes it
        box = page.locator("#tf-editor").bounding_box()
        page.mouse.click(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.25)
        page.wait_for_selector('#frame[data-converged=true][data-preset=""]', timeout=WAIT_MS)
        assert page.locator("#frame-label").inner_text().startswith("diffuse · edited transfer function")
        assert "tf=" in page.url
        link = page.evaluate("decodeURIComponent(location.search)")
        assert not re.search(r"\.\d{9,}", link), link  # the point's numbers short in the link
        edited = v.pixels()
        assert changed_share(before, edited) > 0.1, "a point with opacity at lower values shows more tissue"
        # the point just added is picked: the colour picker colours it (pure red)
        assert page.locator("#tf-colour").is_enabled()
        seq = v.seq()
        page.locator("#tf-colour").fill("#ff0000")
        page.locator("#tf-colour").dispatch_event("change")
        v.wait_converged(after_seq=seq)
        tf = json.loads(dict(p.split("=", 1) for p in page.evaluate("decodeURIComponent(location.search)")[1:]
                             .split("&"))["tf"])
        assert [1, 0, 0] in [q[1:4] for q in tf["points"]], tf
        red = lambda px: sum(px[i] - px[i + 1] for i in range(0, len(px), 4))  # noqa: E731 - red over green
        assert red(v.pixels()) > red(edited) + 0.02 * len(edited), "the tissue the point shows turns red"
        v.shot("tf-editor")
        seq = v.seq()
        page.mouse.dblclick(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.25)
        v.wait_converged(after_seq=seq)
        assert mean_diff(before, v.pixels()) < 1.0, "removing the point gives the preset's picture back"


# --------------------------------------------------------------------------- 3. crop
def test_the_crop_box_hides_the_cut_away_part(browser, viewer_server):
    with Page(browser, viewport={"width": 1000, "height": 760}).open(url(viewer_server, mode="diffuse")) as v:
        page = v.page
        whole = v.pixels()
        superior = page.locator('.crop[data-axis="2"] input').nth(1)
        seq = v.seq()
        superior.fill("50")            # keep the inferior half (anterior view: superior is up)
        superior.dispatch_event("change")
        v.wait_converged(after_seq=seq)
        cut = v.pixels()
        row = 32 * 4
        top = lambda px: px[: 12 * row]  # noqa: E731 - the upper 12 of 32 rows
        assert sum(top(whole)[i] for i in range(0, len(top(whole)), 4)) > 0
        assert max(c for i, c in enumerate(top(cut)) if i % 4 != 3) == 0, "the superior half is cut away"
        assert "clip_max=1%2C1%2C0.5" in page.url or "clip_max=1,1,0.5" in page.url
        v.shot("crop")


def test_the_cut_face_is_lit_unless_the_option_is_off(browser, viewer_server):
    """The demo head cropped at half its height and seen from above in global: the viewer
    lights the cut face by default (the crop box cuts the illumination too); unticked, the
    cut-away half shades it again and the link says so."""
    link = url(viewer_server, mode="global", elevation=70, clip_max="1,1,0.5")
    with Page(browser, viewport={"width": 1000, "height": 760}).open(link) as v:
        page = v.page
        assert page.locator("#crop-light").is_checked()
        lum = lambda px: sum(px[i] + px[i + 1] + px[i + 2] for i in range(0, len(px), 4)) / len(px)  # noqa: E731
        lit = lum(v.pixels())
        v.shot("crop-lit")
        seq = v.seq()
        page.locator("#crop-light").uncheck()
        v.wait_converged(after_seq=seq)
        dark = lum(v.pixels())
        assert lit > 1.3 * dark, (lit, dark)  # measured: 12.6 against 3.5 (the frame's mean, 192^2)
        assert "crop_light=0" in page.url


def test_the_viewer_opens_on_scattering_and_exposure_brightens_it(browser, viewer_server):
    """The viewer opens on scattering (CT-Bone for the CT demo; the README's screenshot);
    exposure (a slider from the API's schema) multiplies the rendered light; the address bar
    keeps it."""
    with Page(browser, viewport={"width": 1000, "height": 760}).open(url(viewer_server)) as v:
        page = v.page
        v.wait_converged()
        assert page.locator("#frame-label").inner_text().startswith("scattering · CT-Bone")
        # the preset picked for the modality named first, where the select's width shows it
        assert page.locator("#preset option:checked").inner_text() == "CT-Bone (modality default)"
        v.shot("converged")
        lit = v.pixels()
        seq = v.seq()
        slider = page.locator("#shading input[data-name=exposure]")
        slider.fill("2")
        slider.dispatch_event("change")
        v.wait_converged(after_seq=seq)
        assert "exposure=" in page.url
        rgb = lambda px: sum(x for i, x in enumerate(px) if i % 4 != 3)  # noqa: E731
        assert rgb(v.pixels()) > 1.4 * rgb(lit), "exposure 2 must brighten the picture"


# --------------------------------------------------------------------------- 4. keyboard, touch, phone
def test_keyboard_orbit_zoom_and_reset(browser, viewer_server):
    with Page(browser, viewport={"width": 1000, "height": 760}).open(url(viewer_server, mode="diffuse")) as v:
        page = v.page
        page.locator("#stage").focus()
        seq = v.seq()
        for _ in range(3):
            page.keyboard.press("ArrowLeft")
        page.keyboard.press("ArrowDown")
        page.keyboard.press("+")
        page.keyboard.press("+")
        page.wait_for_function("/[?&]azimuth=45&/.test(location.search)", timeout=WAIT_MS)
        v.wait_converged(after_seq=seq)
        text = page.locator("#camera-text").inner_text()
        assert "az 45°" in text and "el 15°" in text and "zoom 1.32" in text, text
        page.keyboard.press("r")
        page.wait_for_function("!/[?&]azimuth=/.test(location.search)", timeout=WAIT_MS)
        page.wait_for_function("document.getElementById('camera-text').textContent === 'az 30° · el 10° · zoom 1.00'",
                               timeout=WAIT_MS)
        v.wait_converged()


def test_touch_pinch_zooms_and_the_page_fits_a_phone(browser, viewer_server):
    with Page(browser, viewport={"width": 390, "height": 844}, has_touch=True, is_mobile=True,
             device_scale_factor=2).open(f"{viewer_server.url}/?mode=diffuse") as v:
        page = v.page
        assert page.evaluate("document.documentElement.scrollWidth") <= 390, "nothing overflows sideways"
        stage = page.locator("#stage").bounding_box()
        assert stage["x"] >= 0 and stage["x"] + stage["width"] <= 390 and stage["width"] > 300
        for sel in ("#volume", "#mode", "#preset", "#save", "#copy-link", "#conn"):
            box = page.locator(sel).bounding_box()
            assert box["x"] >= 0 and box["x"] + box["width"] <= 390, (sel, box)
        # one view with a switcher (no 2x2), the frame rendered at the screen's pixel ratio (2)
        assert not page.locator("#layout").is_visible() and page.locator("#view-tabs").is_visible()
        # pixel for pixel: the frame is the view's inner box (its border outside) times 2, not resampled
        frame = page.locator("#frame").bounding_box()
        assert frame["width"] == frame["height"] > 300
        assert page.evaluate("document.getElementById('frame').naturalWidth") == 2 * frame["width"]
        # the TF curve's axis labels under its base at the screen's pixel ratio, not over the curve
        base = page.evaluate("(() => { const c = document.getElementById('tf-editor');"
                             " return (c.height - c.editor.toY(0)) / devicePixelRatio; })()")
        assert base >= 12, f"the curve's base {base} CSS px above the canvas's foot: its labels overlap it"
        v.shot("phone")
        before = v.pixels()
        x, y = v.stage_centre()
        seq = v.seq()
        cdp = page.context.new_cdp_session(page)
        touch = lambda kind, pts: cdp.send("Input.dispatchTouchEvent", {  # noqa: E731
            "type": kind, "touchPoints": [{"x": px, "y": py, "id": i} for i, (px, py) in enumerate(pts)]})
        touch("touchStart", [(x - 30, y), (x + 30, y)])
        for i in range(1, 11):
            touch("touchMove", [(x - 30 - 6 * i, y), (x + 30 + 6 * i, y)])
            time.sleep(0.04)
        touch("touchEnd", [])
        page.wait_for_function("location.search.includes('zoom=')", timeout=WAIT_MS)
        v.wait_converged(after_seq=seq)
        zoom = float(page.locator("#camera-text").inner_text().split("zoom ")[1].split()[0])
        assert 2.5 < zoom < 3.5, f"fingers 60 -> 180 px apart: zoom {zoom}, about 3"
        assert mean_diff(before, v.pixels()) > 1.0
        v.shot("phone-pinched")
        # a slice alone (its tab): two fingers moved up 80 px scroll to the slices above, one per 8 px
        page.click("#view-tabs button[data-show=axial]")
        axial = ".slice[data-plane=axial]"
        page.wait_for_function(f"document.querySelector('{axial}').dataset.point", timeout=WAIT_MS)
        box = page.locator(axial).bounding_box()
        x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
        touch("touchStart", [(x - 40, y), (x + 40, y)])
        z = float(page.locator(axial).get_attribute("data-point").split(",")[2])  # after the first finger's point
        for i in range(1, 11):
            touch("touchMove", [(x - 40, y - 8 * i), (x + 40, y - 8 * i)])
        touch("touchEnd", [])
        page.wait_for_function(f"+document.querySelector('{axial}').dataset.point.split(',')[2] > {z} + 15",
                               timeout=WAIT_MS)  # 10 slices of the demo head's 1.6 mm
        assert "point=" in page.url


# --------------------------------------------------------------------------- 5. export and link
def test_save_png_with_its_parameters_and_a_link_that_reopens_the_view(browser, viewer_server, tmp_path):
    from voxlight import metadata
    from voxlight.encode import read_text

    with Page(browser, viewport={"width": 1000, "height": 760}, accept_downloads=True).open(
        url(viewer_server, mode="lao", azimuth=35, elevation=12, light_azimuth=-50, tf_shift=40,
            clip_min="0.1,0,0")) as v:
        page = v.page
        assert page.locator("#save").is_enabled()
        with page.expect_download() as dl:
            page.click("#save")
        saved = ARTIFACTS / "browser-export.png"
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        dl.value.save_as(str(saved))
        assert re.fullmatch(r"demo_lao_\d{4}-\d\d-\d\d_\d{4}\.png", dl.value.suggested_filename), \
            dl.value.suggested_filename  # the volume's name, the mode, the date and time
        meta = metadata.parse(read_text(str(saved)))
        assert meta["volume"] == {"id": "demo", "name": "demo"} and meta["mode"] == "lao"
        assert meta["preset"] == "CT-Bone" and meta["refinement"]["converged"] is True
        assert (meta["camera"]["azimuth"], meta["camera"]["elevation"]) == (35, 12)
        assert meta["light"] == {"light_azimuth": -50, "light_elevation": 35}
        assert meta["window"] == {"tf_shift": 40, "tf_scale": 1} and meta["crop"]["clip_min"] == [0.1, 0, 0]
        assert meta["tf"]["points"] and meta["request"]["width"] == SIZE

        # a turntable from this view: an animated GIF of 24 frames, named like the PNG
        with page.expect_download(timeout=WAIT_MS * 2) as turn:
            page.click("#save-turn")
        assert re.fullmatch(r"demo_lao_\d{4}-\d\d-\d\d_\d{4}\.gif", turn.value.suggested_filename)
        gif = Path(turn.value.path()).read_bytes()
        assert gif[:6] == b"GIF89a" and gif.count(b"\x21\xf9\x04") == 24, "24 frames"

        page.click("#copy-link")
        link = page.input_value("#link")
        assert link.startswith(viewer_server.url) and "azimuth=35" in link and "api_key" not in link
        shown = v.pixels()
        with Page(browser, viewport={"width": 1000, "height": 760}).open(link) as other:
            assert other.page.locator("#camera-text").inner_text() == page.locator("#camera-text").inner_text()
            assert other.page.locator("#frame-label").inner_text() == page.locator("#frame-label").inner_text()
            assert mean_diff(shown, other.pixels()) < 0.5, "the link reopens the same view"


# --------------------------------------------------------------------------- 6. upload labels
def test_an_uploaded_mr_nifti_is_labelled_mr(browser, viewer_server, shared_data):
    with Page(browser, viewport={"width": 1000, "height": 760}, accept_downloads=True).open(url(viewer_server, mode="diffuse")) as v:
        page = v.page
        n, logged = v.frame_count(), len(v.frames())
        page.evaluate("""() => {   // what the page showed whenever the frame's picture changed
            window.__pictures = [];
            const img = document.getElementById('frame');
            new MutationObserver(() => window.__pictures.push({src: img.getAttribute('src'),
                text: document.getElementById('progress-text').textContent,
                label: document.getElementById('frame-label').textContent}))
              .observe(img, {attributes: true, attributeFilter: ['src']});
        }""")
        page.set_input_files("#file", str(shared_data / "mr_head_seg3d" / "MR.nii.gz"))
        page.wait_for_function("document.getElementById('message').dataset.kind === 'done'", timeout=WAIT_MS)
        msg = page.locator("#message").inner_text()
        assert msg.startswith("uploaded MR.nii.gz: ") and "(MR, 160×232×160)" in msg, msg
        v.wait_new_frame(n)
        page.wait_for_function("document.getElementById('frame').dataset.preset === 'MR-Default'", timeout=WAIT_MS)
        v.wait_converged()
        selected = page.locator("#volume option:checked").inner_text()
        assert "(MR, 160×232×160)" in selected and "MR.nii" not in selected, selected
        assert page.locator("#frame-label").inner_text().startswith("diffuse · MR-Default")
        name = page.locator("#volume option:checked").get_attribute("data-name")
        assert page.locator("#frame-label").inner_text().endswith(f" · {name}"), "the label names the volume"
        pictures = page.evaluate("window.__pictures")
        cleared = next(i for i, p in enumerate(pictures) if p["src"] is None)
        assert pictures[cleared]["text"] == f"loading {name}…" and pictures[cleared]["label"] == "", pictures
        assert all(p["label"].endswith(f" · {name}") for p in pictures[cleared + 1:]), pictures
        # every frame since the upload, the first included, has the new volume's own preset
        new = v.frames()[logged:]
        assert new and all(" · MR-Default · " in f["label"] for f in new), new
        assert page.locator("#message").inner_text() == msg, "the upload's message stays"
        v.shot("upload-mr")
        # Save PNG names the file by the volume's name ("NRRD i2nii v1.0.0707"), a run of spaces and signs one "_"
        with page.expect_download(timeout=WAIT_MS) as dl:
            page.click("#save")
        assert re.fullmatch(r"NRRD_i2nii_v1\.0\.0707_diffuse_\d{4}-\d\d-\d\d_\d{4}\.png",
                            dl.value.suggested_filename), dl.value.suggested_filename


# --------------------------------------------------------------------------- 7. the 2x2 layout, orientation
def test_the_2x2_layout_links_the_slices_and_labels_the_patient_directions(browser, viewer_server):
    """The three planes beside the 3D view: a click in one moves the crosshair and the other two
    planes, the wheel scrolls through the slices; patient directions on every view's edges (the 3D
    view's from the camera its frame was rendered with), the standard views, a MIP preset's mode."""
    cell = 300 if UPDATE_DOCS else SIZE  # the README's picture: the desktop window
    with Page(browser, viewport={"width": 1400, "height": 950}).open(
            url(viewer_server, mode="diffuse", layout="2x2", size=cell)) as v:
        page = v.page
        edges = lambda view: page.evaluate(  # noqa: E731
            f"Object.fromEntries([...document.querySelectorAll('[data-view=\"{view}\"] .orient')]"
            ".map(e => [e.dataset.edge, e.textContent]))")
        page.wait_for_function("[...document.querySelectorAll('.slice')].every(c => c.dataset.point)",
                               timeout=WAIT_MS)
        assert edges("3d") == {"left": "RA", "right": "LP", "top": "S", "bottom": "I"}  # azimuth 30, elevation 10
        assert page.locator("#light-az").is_enabled()  # diffuse reads the light's direction
        cube = lambda: page.locator("#orientation-cube").get_attribute("data-faces")  # noqa: E731
        assert cube() == "A,L,S", cube()  # the faces towards the viewer, the most facing first
        # lettered where a letter fits: not the top, seen nearly edge-on (its letter stuck out of the cube)
        assert page.locator("#orientation-cube").get_attribute("data-lettered") == "A,L"
        assert edges("axial") == {"left": "R", "right": "L", "top": "A", "bottom": "P"}
        assert edges("coronal") == {"left": "R", "right": "L", "top": "S", "bottom": "I"}
        assert edges("sagittal") == {"left": "A", "right": "P", "top": "S", "bottom": "I"}
        assert page.locator("#frame-label").inner_text().endswith(" · demo")
        v.shot("2x2")
        point = lambda plane: [float(c) for c in  # noqa: E731
                               page.locator(f".slice[data-plane={plane}]").get_attribute("data-point").split(",")]
        coronal = page.locator(".slice[data-plane=coronal] img").get_attribute("src")

        # a click in the axial slice, left of and above its centre: towards the patient's right and anterior
        box = page.locator(".slice[data-plane=axial]").bounding_box()
        page.mouse.click(box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.4)
        page.wait_for_function(f"document.querySelector('.slice[data-plane=coronal] img').getAttribute('src') "
                               f"!== {json.dumps(coronal)}", timeout=WAIT_MS)
        x, y, z = point("axial")
        assert x < -20 and y < -10, (x, y)
        page.wait_for_function("[...document.querySelectorAll('.slice')].every(c => c.dataset.point === "
                               "document.querySelector('.slice[data-plane=axial]').dataset.point)", timeout=WAIT_MS)
        assert "point=" in page.url
        # the wheel: the next axial slice up, one voxel (the demo head's 1.6 mm)
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.wheel(0, -100)
        page.wait_for_function(f"+document.querySelector('.slice[data-plane=axial]').dataset.point.split(',')[2] > {z}",
                               timeout=WAIT_MS)
        assert point("axial")[2] == pytest.approx(z + 1.6, abs=0.02) and point("coronal")[:2] == [x, y]
        # thick slabs: a 10 mm MIP of each plane
        page.fill("#slab", "10")
        page.locator("#slab").dispatch_event("change")
        page.wait_for_function("[...document.querySelectorAll('.slice-slab')].every(e => e.textContent.includes('MIP'))",
                               timeout=WAIT_MS)
        # the slab as made: 6 slices of the demo head's 1.6 mm, the nearest to 10 mm
        assert page.locator(".slice[data-plane=axial] .slice-slab").inner_text() == "MIP 9.6 mm" and "slab=10" in page.url

        # the standard views: labels from the camera of the frame on screen; the buttons beside the 3D
        # view, so that it stays in sight (the page does not scroll to reach them)
        page.evaluate("window.scrollTo(0, 0)")
        for button, want in (("A", {"left": "R", "right": "L", "top": "S", "bottom": "I"}),
                             ("L", {"left": "A", "right": "P", "top": "S", "bottom": "I"})):
            box = page.locator(f"#standard-views button[data-view-from={button}]").bounding_box()
            assert box["y"] + box["height"] < page.locator("#stage").bounding_box()["y"] + 10, box
            seq = v.seq()
            page.click(f"#standard-views button[data-view-from={button}]")
            v.wait_converged(after_seq=seq)
            assert page.evaluate("window.scrollY") == 0
            assert edges("3d") == want, (button, edges("3d"))
            assert cube() == button, cube()  # one face straight on

        # a MIP preset brings the mode it is made for
        seq = v.seq()
        page.select_option("#preset", "CT-MIP")
        assert page.input_value("#mode") == "mip"
        v.wait_converged(after_seq=seq)
        assert page.locator("#frame-label").inner_text().startswith("MIP · CT-MIP")
        assert "light" not in page.locator("#frame-label").inner_text(), "a projection is not lit"
        assert page.locator("#light-az").is_disabled(), "its light sliders would change nothing"
        v.shot("mip")
        # one view: the tabs pick it
        page.click("#layout")
        page.click("#view-tabs button[data-show=sagittal]")
        assert page.locator(".slice[data-plane=sagittal]").is_visible() and not page.locator("#stage").is_visible()
        assert not page.locator("#standard-views").is_visible(), "the standard views are the 3D view's"
        # and so is the frame label: 'MIP · CT-MIP' under a thin sagittal slice would misdescribe it
        assert not page.locator("#frame-label").is_visible()
        assert "show=sagittal" in page.url and "layout=" not in page.url


# --------------------------------------------------------------------------- 8. sign-in
def test_with_an_api_key_the_page_signs_in_and_no_url_carries_the_key(browser, tmp_path):
    key = "k3y-for-the-browser"
    s = Server(tmp_path / "data", tmp_path / "server.log", api_key=key, idle_refine="false").start()
    try:
        urls: list[str] = []
        with Page(browser, viewport={"width": 1000, "height": 760}) as v:
            v.page.on("request", lambda r: urls.append(r.url))
            v.page.on("websocket", lambda ws: urls.append(ws.url))
            page = v.page
            page.goto(url(s, mode="diffuse"))
            page.wait_for_selector("#login[open]", timeout=WAIT_MS)
            v.shot("sign-in")
            page.fill("#login-key", "wrong")
            page.click("#login button[type=submit]")
            page.wait_for_function("document.getElementById('login-error').textContent !== ''", timeout=WAIT_MS)
            page.fill("#login-key", key)
            page.click("#login button[type=submit]")
            page.wait_for_selector(CONVERGED, timeout=WAIT_MS)
            assert not page.locator("#login[open]").count()
            assert page.evaluate("document.cookie") == "", "the session cookie is HttpOnly"
            assert page.evaluate("JSON.stringify(localStorage) + JSON.stringify(sessionStorage)") == "{}{}"
            page.reload()  # the session lasts: no second sign-in
            page.wait_for_selector(CONVERGED, timeout=WAIT_MS)
            assert not page.locator("#login[open]").count()
            page.click("#copy-link")
            assert key not in page.input_value("#link")
            # an old link with the key in it is exchanged for the session and leaves the address bar
            with Page(browser, viewport={"width": 800, "height": 700}) as other:
                other.page.goto(f"{s.url}/?api_key={key}&mode=diffuse&size={SIZE}")
                other.page.wait_for_selector(CONVERGED, timeout=WAIT_MS)
                assert "api_key" not in other.page.url and key not in other.page.url
        assert any("/ws" in u for u in urls) and any("/volumes" in u for u in urls)
        assert not [u for u in urls if key in u or "api_key" in u], urls
    finally:
        s.stop()
