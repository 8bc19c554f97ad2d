"""The OpenAPI description says what the service does (issue 13, defect 8).

You should see: schemathesis with every check (`--checks all`) finding no
mismatch against a real server, without and with an API key (a small example
budget here; `make soak` runs a large one with every phase); the fixes it
needed spelled out: error bodies `{"detail": str}`, the error statuses each
route answers, shadow_size's two ranges, the background pattern, the clip
range, and 405 with an Allow header naming every method of the path.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from service_process import ServiceProcess
from voxlight.service.app import create_app
from voxlight.service.settings import Settings
from voxlight.volume import Volume

CONFIG = Path(__file__).with_name("schemathesis.toml")
HOOKS = Path(__file__).with_name("schemathesis_hooks.py")
EXAMPLES = int(os.environ.get("VOXLIGHT_SCHEMATHESIS_EXAMPLES", "10"))
# Each case cheap (also `make soak`'s): the smallest frame limit the service allows, a short
# refinement limit, and a ray budget that degrades a large frame rather than spending 10 s
# on it (schemathesis' response time check; 512^2 at 0.25 samples a voxel stays within it), and
# turntables of small frames (the default's 24 converged frames of 256^2 took 6 s each, most of a run)
FUZZ_SETTINGS = dict(idle_refine="false", max_image_size=512, max_refine_ms=300, max_ray_samples=1e8,
                     max_upload_bytes=4 << 20, max_turntable_pixels=8 * 64 * 64)


def schemathesis(url: str, *args: str, examples: int = EXAMPLES, phases: str = "examples,fuzzing,stateful",
                 seed: str | None = "13", timeout: float = 900) -> subprocess.CompletedProcess:
    """`st run` with every check against a running service; its output is in the result."""
    st = Path(sys.executable).with_name("st")
    cmd = [str(st), "--config-file", str(CONFIG), "run", f"{url}/openapi.json", "--checks", "all",
           "-n", str(examples), "--phases", phases, "--workers", "1", "--request-timeout", "120", "--no-color",
           *(["--seed", seed] if seed else []), *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "SCHEMATHESIS_HOOKS": str(HOOKS)})


@pytest.fixture(scope="module")
def fuzzed(tmp_path_factory):
    d = tmp_path_factory.mktemp("openapi")
    s = ServiceProcess(d / "data", d / "server.log", **FUZZ_SETTINGS).start()
    yield s
    s.stop()


def _assert_clean(run: subprocess.CompletedProcess) -> None:
    tail = run.stdout[-6000:] + run.stderr[-2000:]
    assert run.returncode == 0, tail
    assert "passed" in run.stdout and "failure" not in run.stdout.split("SUMMARY")[-1], tail


@pytest.mark.http
def test_schemathesis_finds_no_mismatch(fuzzed):
    _assert_clean(schemathesis(fuzzed.url))
    with httpx.Client(base_url=fuzzed.url, timeout=30) as c:
        assert c.get("/healthz").status_code == 200  # and it still serves


@pytest.mark.http
def test_schemathesis_with_an_api_key(tmp_path):
    key = "fuzz-key"
    s = ServiceProcess(tmp_path / "data", tmp_path / "server.log", **FUZZ_SETTINGS, api_key=key).start()
    try:
        # ignored_auth: every protected operation refuses a request without the key.  Fuzzing
        # alone: the examples phase sends the same requests as the run without a key
        _assert_clean(schemathesis(s.url, "-H", f"Authorization: Bearer {key}", examples=3,
                                   phases="fuzzing"))
    finally:
        s.stop()


# --------------------------------------------------------------------------- what the fixes were
@pytest.fixture(scope="module")
def app_client(tmp_path_factory):
    app = create_app(Settings(data_dir=tmp_path_factory.mktemp("doc") / "data", demo=False, idle_refine=False),
                     make_renderer=FakeRenderer)
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(Volume(np.zeros((8, 8, 8), np.int16) - 1000, (1.0, 1.0, 1.0), "CT"))
        yield c


def test_the_document_states_errors_and_bounds_as_served(app_client):
    doc = app_client.get("/openapi.json").json()
    assert "HTTPValidationError" not in doc["components"]["schemas"]
    render = doc["paths"]["/volumes/{volume_id}/render"]
    for method in ("get", "post"):
        codes = set(render[method]["responses"])
        assert {"401", "404", "409", "410", "422", "503"} <= codes, codes
        assert render[method]["responses"]["422"]["content"]["application/json"]["schema"] == \
            {"$ref": "#/components/schemas/Problem"}
    assert {"400", "413", "415", "422"} <= set(doc["paths"]["/volumes"]["post"]["responses"])
    body = doc["components"]["schemas"]["RenderBody"]["properties"]
    assert body["shadow_size"]["anyOf"] == [{"type": "number", "exclusiveMinimum": 0, "maximum": 1},
                                            {"type": "integer", "minimum": 32, "maximum": 256}]
    assert body["background"]["pattern"].startswith("^(#?")
    assert body["clip_min"]["prefixItems"] == [{"type": "number", "minimum": 0, "maximum": 1}] * 3
    assert body["width"]["maximum"] == 2048  # this service's VOXLIGHT_MAX_IMAGE_SIZE, not the ray caster's 4096
    # what the document says is what the service does
    bad = app_client.get("/volumes/demo/render", params={"width": 16, "height": 16, "shadow_size": 300})
    assert bad.status_code == 422 and isinstance(bad.json()["detail"], str)
    assert app_client.get("/volumes/demo/render", params={"width": 16, "height": 16,
                                                          "background": "1e-1,0,0"}).status_code == 422
    assert app_client.post("/volumes/demo/render", json={"width": 16, "height": 16,
                                                         "converge": 0}).status_code == 422
    # the session's pattern means the same in JSON Schema (ASCII \w) and here
    assert body["session"]["anyOf"][0]["pattern"] == "^[A-Za-z0-9_.:\\-]+$"
    assert app_client.get("/volumes/demo/render", params={"width": 16, "height": 16,
                                                          "session": "caf\u00e9"}).status_code == 422


def test_a_wrong_method_names_every_allowed_one(app_client):
    r = app_client.options("/volumes/demo")
    assert r.status_code == 405 and set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "DELETE"}
    r = app_client.request("PUT", "/volumes")
    assert r.status_code == 405 and set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "POST"}
    assert r.json()["detail"] == "method PUT is not allowed here"


def test_a_transfer_function_at_the_value_bound_survives_its_window_and_the_render_process():
    """The bound is on the values a client sends: a window (tf_scale <= 100) of a TF at it
    reaches beyond it, and a step at it sits just above (the `make soak` run found the first
    as a 422 for a schema-valid request); both are rebuilt in the render process (pickled)."""
    import pickle

    from voxlight.transfer import MAX_ABS_VALUE, TransferFunction

    tf = TransferFunction([[-MAX_ABS_VALUE, 0, 0, 0, 0], [0, 1, 1, 1, 0.5], [MAX_ABS_VALUE, 1, 1, 1, 1],
                           [MAX_ABS_VALUE, 1, 0, 0, 1]])
    wide = tf.windowed(1e5, 100)
    assert wide.points[0, 0] < -MAX_ABS_VALUE
    for t in (tf, wide):
        again = pickle.loads(pickle.dumps(t))
        assert again.key == t.key and np.array_equal(again.points, t.points)


def test_a_windowed_transfer_function_at_the_bound_renders(app_client):
    tf = {"points": [[-1e9, 0, 0, 0, 0], [0, 1, 1, 1, 0.5], [1e9, 1, 1, 1, 1]]}
    r = app_client.post("/volumes/demo/render", json={"width": 16, "height": 16, "tf": tf, "tf_scale": 40})
    assert r.status_code == 200, r.text
