"""The viewer in headless Chromium (Debian's /usr/bin/chromium driven by Playwright).

You should see: the page loads the demo volume, a drag sends low-resolution
JPEG frames and changes the picture, and after the release the refined PNG
frames bring the progress bar to 100% (converged).  Screenshots go to
tests/artifacts/viewer.png and docs/viewer.png.
"""

from __future__ import annotations

import os
import shutil
import time
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from test_service import Server

pytestmark = [pytest.mark.browser, pytest.mark.http]

CHROMIUM = os.environ.get("VOXLIGHT_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ROOT = Path(__file__).resolve().parents[1]
IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")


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
def chromium_page(**page_options):
    """A page of headless Chromium and the list its JavaScript errors go to."""
    sync_playwright = _playwright()
    exe = CHROMIUM if Path(CHROMIUM).is_file() else shutil.which("chromium")
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=ARGS)
        try:
            page = browser.new_page(**page_options)
            page.on("pageerror", lambda e: errors.append(str(e)))
            yield page, errors
        finally:
            browser.close()


@pytest.fixture(scope="module")
def viewer_server(tmp_path_factory):
    d = tmp_path_factory.mktemp("browser")
    s = Server(d / "data", d / "server.log", queue_size=4).start()
    yield s
    s.stop()


def _frame_pixels(page) -> list[int]:
    """A coarse fingerprint of the displayed frame (drawn into a small canvas)."""
    return page.evaluate("""() => {
        const img = document.getElementById('frame');
        const c = document.createElement('canvas'); c.width = 32; c.height = 32;
        const g = c.getContext('2d'); g.drawImage(img, 0, 0, 32, 32);
        return Array.from(g.getImageData(0, 0, 32, 32).data);
    }""")


def test_viewer_drag_and_converge(viewer_server):
    with chromium_page(viewport={"width": 960, "height": 660}) as (page, errors):
        page.goto(viewer_server.url + "/?mode=lao_diffuse")
        page.wait_for_selector("#frame[data-converged=true]", timeout=120_000)
        assert page.locator("#volume option").count() >= 1
        assert page.locator("#preset option").count() > 5
        before = _frame_pixels(page)
        frames_before = int(page.locator("#frame").get_attribute("data-frames"))

        stage = page.locator("#stage").bounding_box()
        x, y = stage["x"] + stage["width"] / 2, stage["y"] + stage["height"] / 2
        page.mouse.move(x, y)
        page.mouse.down()
        for i in range(1, 16):
            page.mouse.move(x + 10 * i, y + 2 * i)
            time.sleep(0.03)
        page.mouse.up()
        page.wait_for_function(
            f"+document.getElementById('frame').dataset.frames > {frames_before}", timeout=60_000)
        # released: refined frames arrive until converged
        page.wait_for_selector("#frame[data-converged=true]", timeout=120_000)
        after = _frame_pixels(page)
        assert page.locator("#progress").get_attribute("value") == "100"
        assert "100%" in page.locator("#progress-text").inner_text()
        assert "raycast" in page.locator("#timings").inner_text()
        diff = sum(abs(a - b) for a, b in zip(before, after)) / len(before)
        assert diff > 1.0, f"the picture did not change after the drag (mean difference {diff:.2f})"
        assert "az 0°" not in page.locator("#camera-text").inner_text()

        # the light control restarts refinement and converges again
        page.locator("#light-az").fill("-60")
        page.locator("#light-az").dispatch_event("change")
        page.wait_for_selector("#frame[data-converged=true]", timeout=120_000)

        artifacts = ROOT / "tests" / "artifacts"
        artifacts.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(artifacts / "viewer.png"))
        if os.environ.get("VOXLIGHT_UPDATE_DOCS") == "1":  # refresh the README's screenshot
            shutil.copyfile(artifacts / "viewer.png", ROOT / "docs" / "viewer.png")
    assert not errors, errors
    # the page works behind an API key too (kept from ?api_key=)
    assert httpx.get(viewer_server.url + "/healthz").status_code == 200


def test_viewer_with_api_key(tmp_path):
    s = Server(tmp_path / "data", tmp_path / "server.log", api_key="k3y", idle_refine="false").start()
    try:
        with chromium_page() as (page, errors):
            page.goto(s.url + "/?api_key=k3y&mode=diffuse")
            page.wait_for_selector("#frame[data-converged=true]", timeout=60_000)
            assert "api_key" not in page.url  # removed from the address bar, kept in localStorage
    finally:
        s.stop()
