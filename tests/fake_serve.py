"""`voxlight serve` with the tests' numpy renderer (tests/fake_renderer.py) in place of the
GPU one, and the same arguments and VOXLIGHT_* settings: a real server subprocess for tests of
the service's own behaviour (fetch state, replicas sharing a store, access checks) where
rendering is not the point.  `ServiceProcess(fake_renderer=True)` runs it; it is a test
helper, not part of the installed package (there is no setting that swaps the renderer)."""

import os

from fake_renderer import FakeRenderer  # the script's folder (tests/) is first on sys.path
from voxlight.service.app import serve_main

if __name__ == "__main__":
    delay_s = float(os.environ.get("FAKE_RENDER_DELAY_S", "0"))  # each frame's time: a test's busy replica
    raise SystemExit(serve_main(make_renderer=lambda: FakeRenderer(delay_s=delay_s)))
