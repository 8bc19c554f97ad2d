"""Access control over the app's own route table (issue 13, defect 9): every route the
app has, except the probes, the viewer page and the sign-in, needs the API key, so a route added later cannot
be forgotten; the API description (/openapi.json, /docs, /redoc) is protected like
the rest (README); a WebSocket without the key is accepted and closed with 1008,
as documented, instead of an HTTP 403.

You should see: each HTTP route and method answering 401 without the key and
something else with it, and the viewer socket closing with code 1008.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from fake_renderer import FakeRenderer
from voxlight.service.app import create_app, route_table
from voxlight.service.settings import Settings
from voxlight.volume import Volume

KEY = "s3cret"
# The README: the probes carry no key; the viewer page and its files hold no data, and
# /session is where a browser signs in (issue 12).
PUBLIC = {"/healthz", "/readyz", "/", "/static/{name}", "/session"}
EXAMPLES = {"volume_id": "demo", "name": "CT-Bone"}


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    settings = Settings(data_dir=tmp_path_factory.mktemp("access") / "data", demo=False, idle_refine=False,
                        api_key=KEY)
    app = create_app(settings, make_renderer=FakeRenderer)
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(Volume(np.zeros((8, 8, 8), np.int16) - 1000, (1.0, 1.0, 1.0), "CT"))
        app.state.client = c
        yield app


def _path(template: str) -> str:
    return re.sub(r"\{(\w+)(:\w+)?\}", lambda m: EXAMPLES.get(m.group(1), "x"), template)


def http_routes(app):
    for template, methods in route_table(app):
        for method in sorted((methods or ()) and methods - {"HEAD"}):
            yield method, template, _path(template)


def test_the_route_table_has_what_this_test_expects(app):
    paths = {p for _, p, _ in http_routes(app)}
    for p in ("/volumes", "/volumes/{volume_id}/render", "/openapi.json", "/docs", "/redoc", "/", "/metrics"):
        assert p in paths, p
    assert any(methods is None for _, methods in route_table(app))


def test_every_route_but_the_public_ones_needs_the_key(app):
    c: TestClient = app.state.client
    unprotected, checked = [], 0
    for method, template, path in http_routes(app):
        without = c.request(method, path)
        with_key = c.request(method, path, headers={"Authorization": f"Bearer {KEY}"})
        checked += 1
        if template in PUBLIC:
            assert without.status_code < 500, (method, template, without.status_code)
            continue
        if without.status_code != 401:
            unprotected.append((method, template, without.status_code))
        assert with_key.status_code != 401, (method, template)
    assert not unprotected, unprotected
    assert checked >= 15


def test_the_api_description_is_served_with_the_key(app):
    c: TestClient = app.state.client
    spec = c.get("/openapi.json", params={"api_key": KEY})
    assert spec.status_code == 200 and "/volumes/{volume_id}/render" in spec.json()["paths"]
    page = c.get("/docs", params={"api_key": KEY})
    assert page.status_code == 200 and f"openapi.json?api_key={KEY}" in page.text
    assert c.get("/redoc", headers={"Authorization": f"Bearer {KEY}"}).status_code == 200


def test_websockets_without_the_key_close_with_1008(app):
    c: TestClient = app.state.client
    sockets = [t for t, methods in route_table(app) if methods is None]
    assert sockets
    for template in sockets:
        with c.websocket_connect(_path(template)) as ws:
            with pytest.raises(WebSocketDisconnect) as closed:
                ws.receive_text()
        assert closed.value.code == 1008, template
        with c.websocket_connect(_path(template) + f"?api_key={KEY}") as ws:
            ws.send_json({"width": 16, "height": 16, "mode": "diffuse", "interactive": True})
            assert ws.receive_json()["type"] == "frame"
