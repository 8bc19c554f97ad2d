"""One pass of values through a frame (issue 21): a frame's flat values are resolved once into
what the renderer needs (the request: the window applied to its TF, the light a unit vector) and
what the front ends keep beside it (window, encoding), and carried as such.  Counted through one
frame of the service (GET .../render, the real renderer on its render thread) and of the CLI
(`voxlight render`, in process): the light's angles become a vector once, `window_of`,
`request_values` and the TF's `to_json` each run once, nothing else converts the light, and
the camera's rays are worked out once for all the frame's averaged passes and its `view`."""

from __future__ import annotations

import sys
from collections import Counter

import numpy as np
import pytest
from fastapi.testclient import TestClient

from voxlight import camera
from voxlight import params as frame_params
from voxlight.transfer import TransferFunction
from voxlight.volume import Volume

# light and camera at angles of their own, so a conversion of the light's angles is told apart
LIGHT, VIEW = (75.0, 35.0), (30.0, 10.0)
# global: a shadow volume along the light and the exposure probes seen from the light's side;
# converged: its averaged passes too
FRAME = {"width": 32, "height": 32, "mode": "global", "shadow_size": 0.5, "preset": "CT-Bone", "converge": True,
         "azimuth": VIEW[0], "elevation": VIEW[1], "light_azimuth": LIGHT[0], "light_elevation": LIGHT[1]}


def ball() -> Volume:
    x = np.linspace(-1, 1, 24)
    r2 = x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2
    return Volume(np.where(r2 < 0.5, 400, -1000).astype(np.int16), (1.0, 1.0, 1.0), "CT")


@pytest.fixture()
def calls(monkeypatch) -> Counter:
    """Counts the value conversions of a frame's path: "light" (the light's angles to its vector,
    in camera.Light), "elsewhere" (direction_from_angles called by anything but Light and
    Camera.basis, the camera's own vector), window_of, request_values, to_json, and "rays" (the
    rays of the frame's own camera; the gain and exposure probes look from other views)."""
    counts: Counter = Counter()
    frame_camera = camera.Camera(azimuth=VIEW[0], elevation=VIEW[1])
    real_rays = camera.Camera.rays

    def rays(self, *args, **kw):
        counts["rays"] += self == frame_camera
        return real_rays(self, *args, **kw)

    monkeypatch.setattr(camera.Camera, "rays", rays)

    def counted(owner, name):
        real = getattr(owner, name)

        def spy(*args, **kw):
            counts[name] += 1
            return real(*args, **kw)
        monkeypatch.setattr(owner, name, spy)

    real_direction = camera.direction_from_angles

    def direction(azimuth, elevation):
        caller = sys._getframe(1).f_code.co_qualname
        counts["light" if caller == "Light.__post_init__" else
               "camera" if caller == "Camera.basis" else "elsewhere"] += 1
        return real_direction(azimuth, elevation)

    monkeypatch.setattr(camera, "direction_from_angles", direction)
    counted(frame_params, "window_of")
    counted(frame_params, "request_values")
    counted(TransferFunction, "to_json")
    return counts


def conversions(counts: Counter) -> dict:
    return {k: counts[k] for k in ("light", "elsewhere", "window_of", "request_values", "to_json", "rays")}


ONCE = {"light": 1, "elsewhere": 0, "window_of": 1, "request_values": 1, "to_json": 1, "rays": 1}


def test_a_service_frame_resolves_its_values_once(tmp_path, calls):
    from voxlight.gpu.renderer import Renderer
    from voxlight.service.app import create_app
    from voxlight.service.settings import Settings, renderer_config

    settings = Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False, render_process=False)
    app = create_app(settings, make_renderer=lambda: Renderer(renderer_config(settings)))
    with TestClient(app, raise_server_exceptions=False) as c:
        app.state.voxlight.store.add_demo(ball())
        calls.clear()
        r = c.get("/volumes/demo/render", params=FRAME)
        assert r.status_code == 200 and r.headers["x-refinement-averaged"] == "8", r.headers
        got = conversions(calls)
        assert calls["camera"] > 0  # the spy sees the frame's path (the camera's vector is cast with)
    assert got == ONCE, got


def test_a_cli_frame_resolves_its_values_once(tmp_path, calls, monkeypatch, renderer):
    from voxlight import cli
    from voxlight.encode import read_text
    from voxlight.gpu import renderer as gpu_renderer
    from voxlight.metadata import parse

    real = gpu_renderer.Renderer
    monkeypatch.setattr(gpu_renderer, "Renderer", lambda config: real(config, ctx=renderer.ctx))  # the tests' GL
    monkeypatch.setattr(cli, "_load", lambda path: ball())
    out = tmp_path / "frame.png"
    args = ["render", "ball", "-o", str(out), "--size", "32x32"]
    for name, value in FRAME.items():
        if name not in ("width", "height"):
            args += [f"--{name.replace('_', '-')}"] + ([] if value is True else [str(value)])
    calls.clear()
    assert cli.main(args) == 0
    assert conversions(calls) == ONCE, conversions(calls)
    light = parse(read_text(str(out)))["light"]
    assert light == {"light_azimuth": LIGHT[0], "light_elevation": LIGHT[1]}
