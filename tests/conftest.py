"""Shared test fixtures: the real data folder, one renderer per session,
and the artefacts folder where failing image comparisons leave diffs."""

from __future__ import annotations

import os
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = ROOT / "tests" / "artifacts"


def pytest_configure(config):
    """A run tests this checkout: it stops at once when Python would import voxlight from another tree
    (an environment installed from another clone), instead of testing that tree unnoticed."""
    import importlib.util

    for name in ("voxlight", "voxlight.gpu", "voxlight.service", "voxlight.shaders"):
        spec = importlib.util.find_spec(name)
        origin = Path(spec.origin).resolve() if spec is not None and spec.origin else None
        if origin is None or not origin.is_relative_to(ROOT):
            raise pytest.UsageError(f"{name} is imported from {origin}, not from this checkout ({ROOT}): install "
                                    f"it from here (make setup, or pip install -e . in this checkout's environment)")


def shared_data_dir() -> Path:
    env = os.environ.get("VOXLIGHT_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    d = shared_data_dir()
    if not d.is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail(f"shared data folder {d} is missing in CI")
        pytest.skip(f"shared data folder {d} not present")
    return d


@pytest.fixture(scope="session")
def renderer():
    """One GL context for the whole session (created on the main thread)."""
    from voxlight.gpu.renderer import Renderer

    r = Renderer(memory_budget_bytes=1 << 30)
    yield r
    r.close()


@pytest.fixture(autouse=True)
def _gl_errors_are_loud(request):
    yield
    if "renderer" in request.fixturenames:
        r = request.getfixturevalue("renderer")
        assert r.ctx.error == "GL_NO_ERROR"


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS


@pytest.fixture()
def client(server):
    """An HTTP client of the module's `server` fixture (a started ServiceProcess); a module with
    another kind of server declares its own."""
    with httpx.Client(base_url=server.url, timeout=120) as c:
        yield c
