"""In-process app with the numpy stand-in renderer: client errors are 4xx naming the
problem, a bug inside the renderer is a 500 (never a 422 that blames the client),
and the service keeps serving."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from fake_renderer import FakeRenderer
from voxlight.renderer import GpuOutOfMemory, ShaderError
from voxlight.request import NO_POLICY
from voxlight.service.app import create_app
from voxlight.service.settings import Settings
from voxlight.volume import Volume


class Buggy(FakeRenderer):
    FAULTS = {13: lambda: ValueError("an internal check failed"),  # a bug
              14: lambda: GpuOutOfMemory("the test's GPU is full"),
              15: lambda: ShaderError("the test's shader did not link")}

    def render(self, key, request, policy=NO_POLICY):
        if request.seed in self.FAULTS:
            raise self.FAULTS[request.seed]()
        return super().render(key, request, policy)


@pytest.fixture()
def client(tmp_path):
    app = create_app(Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False), make_renderer=Buggy)
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(Volume(np.zeros((8, 8, 8), np.int16) - 1000, (1.0, 1.0, 1.0), "CT"))
        yield c


def test_a_renderer_bug_is_a_500_not_a_client_error(client):
    ok = client.get("/volumes/demo/render", params={"width": 32, "height": 32})
    assert ok.status_code == 200 and ok.headers["content-type"] == "image/png"
    bug = client.get("/volumes/demo/render", params={"width": 32, "height": 32, "seed": 13})
    assert bug.status_code == 500 and bug.json()["detail"] == "internal error (ValueError); see the service log"
    assert client.get("/volumes/demo/render", params={"width": 32, "height": 32}).status_code == 200


@pytest.mark.parametrize("change", [{"seed": 13}, {"seed": 14}, {"seed": 15}, {"width": 5000}],
                         ids=["bug", "gpu-out-of-memory", "shader", "bad-parameter"])
def test_the_viewer_socket_answers_a_failed_frame_as_http_does(client, change):
    """One mapping from errors to answers: the socket's error message carries the status and detail of
    the HTTP answer to the same frame; after a server-side failure (5xx) it closes (1011), after the
    client's own mistake it stays open."""
    body = {"width": 32, "height": 32, **change}
    http = client.post("/volumes/demo/render", json=body)
    with client.websocket_connect("/volumes/demo/ws") as ws:
        ws.send_text(json.dumps(body))
        assert ws.receive_json() == {"type": "error", "status": http.status_code, "detail": http.json()["detail"]}
        if http.status_code >= 500:
            closed = ws.receive()
            assert closed["type"] == "websocket.close" and closed["code"] == 1011, closed
        else:
            ws.send_text(json.dumps({"width": 32, "height": 32, "interactive": True}))
            assert ws.receive_json()["type"] == "frame"


def test_parameter_errors_stay_422(client):
    r = client.get("/volumes/demo/render", params={"width": 3000, "height": 32})
    assert r.status_code == 422 and "at most 2048" in r.json()["detail"]
    r = client.post("/volumes/demo/render", json={"width": 32, "height": 32, "tf": {"points": [[0, 1]]}})
    assert r.status_code == 422 and "transfer function" in r.json()["detail"]


def test_the_viewer_lists_modes_and_formats_from_the_api(client):
    page = client.get("/")
    assert page.status_code == 200 and "viewer.js" in page.text
    js = client.get("/static/viewer.js").text
    assert 'api("modes")' in js and 'api("formats")' in js
    assert client.get("/static/nope.js").status_code == 404
