"""GPU faults are that request's, and the service recovers (issue 13, "Also to show").

Injected into the real GL renderer: a shader that does not compile (a real
compile of broken GLSL), an out-of-memory on a texture allocation, and a lost
context (every GL call failing from then on); and, end to end, the render
process killed as a driver crash would kill it.

You should see: a 500 for the shader and a 503 + Retry-After for the others,
each with a message, the next request answered 200; after the lost context a
new renderer (`renderer_restarts` 1) that adds its volumes again, and after
the killed process a new one, started before the next frame, rendering the same picture as
before the crash.
"""

from __future__ import annotations

import os
import signal
import time

import httpx
import moderngl
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service_process import ServiceProcess
from voxlight.gpu import shaderlib
from voxlight.gpu.renderer import Renderer
from voxlight.service.app import create_app
from voxlight.service.settings import Settings, renderer_config
from voxlight.volume import Volume

SMALL = {"width": 32, "height": 32, "mode": "diffuse"}
SHADER, OOM, LOST = 101, 102, 103


class FaultyRenderer(Renderer):
    """The real renderer; a frame with one of the seeds above meets its fault."""

    def render(self, key, request, *args, **kw):
        if request.seed == SHADER:
            def broken(name, defines=None):
                try:
                    self.ctx.compute_shader("#version 430\nlayout(local_size_x = 1) in;\nvoid main() { nope(); }")
                except Exception as exc:  # the driver's own compile error, as ProgramCache reports it
                    raise shaderlib._explain(exc, [name]) from exc
            self.programs.compute = broken
            try:
                return super().render(key, request, *args, **kw)
            finally:
                del self.programs.compute
        if request.seed == OOM:
            real = self.ctx.texture

            def refuse(*a, **k):
                raise moderngl.Error("GL_OUT_OF_MEMORY: cannot allocate the texture")
            self.ctx.texture = refuse
            try:
                return super().render(key, request, *args, **kw)
            finally:
                self.ctx.texture = real
        if request.seed == LOST:
            def dead(*a, **k):
                raise moderngl.Error("GL_CONTEXT_LOST")
            for name in ("finish", "texture", "texture3d", "compute_shader", "buffer", "memory_barrier"):
                setattr(self.ctx, name, dead)
        return super().render(key, request, *args, **kw)


@pytest.fixture()
def faulty(tmp_path):
    settings = Settings(data_dir=tmp_path / "data", demo=False, idle_refine=False, render_process=False)
    made: list[FaultyRenderer] = []

    def make():
        made.append(FaultyRenderer(renderer_config(settings)))
        return made[-1]

    app = create_app(settings, make_renderer=make)
    with TestClient(app, raise_server_exceptions=False) as c:
        x = np.linspace(-1, 1, 24)
        ball = np.where(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2 < 0.5, 400, -1000)
        app.state.voxlight.store.add_demo(Volume(ball.astype(np.int16), (1.0, 1.0, 1.0), "CT"))
        yield c, made


def test_a_shader_that_does_not_compile_is_a_500_for_that_frame(faulty):
    c, _ = faulty
    r = c.get("/volumes/demo/render", params={**SMALL, "seed": SHADER})
    assert r.status_code == 500 and "shader" in r.json()["detail"], r.text
    assert c.get("/volumes/demo/render", params=SMALL).status_code == 200


def test_an_out_of_memory_is_a_503_and_the_caches_go(faulty):
    c, made = faulty
    assert c.get("/volumes/demo/render", params=SMALL).status_code == 200
    tf = {"points": [[-1000, 0, 0, 0, 0], [0, 1, 1, 1, 0.3], [1000, 1, 1, 1, 0.5]]}  # a new TF: new textures
    r = c.post("/volumes/demo/render", json={**SMALL, "seed": OOM, "tf": tf})
    assert r.status_code == 503 and "out of memory" in r.json()["detail"] and r.headers["retry-after"], r.text
    assert c.post("/volumes/demo/render", json={**SMALL, "tf": tf}).status_code == 200
    assert len(made) == 1  # the same renderer goes on


def test_a_lost_context_is_a_503_and_a_new_renderer_takes_over(faulty):
    c, made = faulty
    first = c.get("/volumes/demo/render", params=SMALL)
    assert first.status_code == 200
    r = c.get("/volumes/demo/render", params={**SMALL, "seed": LOST})
    assert r.status_code == 503 and "context was lost" in r.json()["detail"], r.text
    again = c.get("/volumes/demo/render", params=SMALL)
    assert again.status_code == 200 and again.content == first.content  # the volume was added again
    jobs = c.get("/stats").json()["jobs"]
    assert jobs["renderer_restarts"] == 1 and len(made) == 2


@pytest.mark.http
def test_a_killed_render_process_is_replaced(tmp_path):
    import nibabel as nib

    s = ServiceProcess(tmp_path / "data", tmp_path / "server.log", idle_refine="false").start()
    try:
        with httpx.Client(base_url=s.url, timeout=120) as c:
            x = np.linspace(-1, 1, 32)
            ball = np.where(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2 < 0.5, 500, -1000)
            up = c.post("/volumes", files={"file": ("b.nii", nib.Nifti1Image(ball.astype(np.int16), np.eye(4)).to_bytes())})
            vid = up.json()["id"]
            p = {**SMALL, "mode": "lao", "converge": "true"}
            before = c.get(f"/volumes/{vid}/render", params=p)
            assert before.status_code == 200
            pid = c.get("/stats").json()["renderer"]["render_pid"]
            assert pid != s.proc.pid
            os.kill(pid, signal.SIGKILL)  # what a driver fault does to the process holding the context
            time.sleep(0.2)
            # noticed while idle (issue 22): a new process takes the next frame, which is answered
            after = c.get(f"/volumes/{vid}/render", params=p)
            assert after.status_code == 200 and after.content == before.content
            stats = c.get("/stats").json()
            assert stats["jobs"]["renderer_restarts"] == 1 and stats["renderer"]["render_pid"] != pid
            assert c.get("/healthz").json()["pid"] == s.proc.pid  # the service itself never went down
    finally:
        s.stop()
