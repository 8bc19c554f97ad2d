"""The renderer interface the service's render thread drives: the service talks to
the GPU code only through it (docs/architecture.md, "Layers").

`voxlight.gpu.renderer.Renderer` implements it; so does the tests' numpy
stand-in (tests/fake_renderer.py), and tests/test_renderer_protocol.py checks
both against it, so they cannot drift apart.  Plain Python: no GL.

The GPU faults a renderer raises (`GpuFault`: a shader that does not compile,
an allocation that fails, a lost context) are the GPU's problem, not the
request's; after `RendererLost` the render thread makes a new renderer.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from .request import NO_POLICY, Frame, RefinePolicy, RenderRequest
from .volume import Volume


class GpuFault(RuntimeError):
    """The GPU failed this frame (not the request): the service answers 5xx for it alone."""


class ShaderError(GpuFault):
    """A shader did not compile or link (a driver or build problem: retrying does not help)."""


class GpuOutOfMemory(GpuFault):
    """An allocation failed; the renderer released what it could (a retry may succeed)."""


class RendererLost(GpuFault):
    """The GL context (or the process holding it) is gone: the renderer must be made anew,
    and its volumes added again."""


@runtime_checkable
class Renderer(Protocol):
    """One renderer per render thread; every call comes from the thread that made it."""

    def add_volume(self, key: str, volume: Volume) -> None:
        """Make `volume` renderable under `key` (replacing what was there)."""

    def remove_volume(self, key: str) -> None:
        """Forget a volume and release what was built for it (no-op if unknown)."""

    def render(self, key: str, request: RenderRequest, policy: RefinePolicy = NO_POLICY) -> Frame:
        """One frame, after the refinement the request asks for, within what `policy` allows (no
        refinement step starting after `policy.limit_ms`)."""

    def refine_idle(self, budget_ms: float) -> bool:
        """About `budget_ms` of idle work on the latest illumination state; False when none is left."""

    def idle_pending(self) -> bool:
        """Whether refine_idle has work."""

    def stats(self) -> dict:
        """JSON-able figures for /stats and /metrics (gpu_bytes, cache hits ...)."""

    def close(self) -> None:
        """Release everything (on the render thread)."""
