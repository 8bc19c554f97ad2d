"""The real renderer, the proxy of a renderer in its own process and the tests' numpy
stand-in implement the one renderer protocol the render thread is typed against (voxlight/renderer.py), with the
same parameters and types, so the double cannot drift from the real thing."""

from __future__ import annotations

import dataclasses
import inspect
import typing

import pytest

from fake_renderer import FakeRenderer
from voxlight.gpu.renderer import Renderer as GPURenderer
from voxlight.service.render_process import RendererProcess
from voxlight.renderer import Renderer
from voxlight.request import RefinePolicy, RenderRequest

METHODS = [n for n, v in vars(Renderer).items() if callable(v) and not n.startswith("_")]


def test_the_protocol_names_the_worker_s_calls():
    assert set(METHODS) == {"add_volume", "remove_volume", "render", "refine_idle", "idle_pending", "stats",
                            "close"}
    from voxlight.service import worker
    hints = typing.get_type_hints(worker.RenderWorker.__init__)
    assert hints["renderer_factory"] == typing.Callable[[], Renderer]


@pytest.mark.parametrize("impl", [GPURenderer, FakeRenderer, RendererProcess], ids=["gpu", "fake", "process"])
@pytest.mark.parametrize("name", METHODS)
def test_implementation_matches_the_protocol(impl, name):
    want = inspect.signature(getattr(Renderer, name))
    have = inspect.signature(getattr(impl, name))
    want_hints = typing.get_type_hints(getattr(Renderer, name))
    have_hints = typing.get_type_hints(getattr(impl, name))
    wanted = list(want.parameters.values())
    given = list(have.parameters.values())
    assert [p.name for p in given[:len(wanted)]] == [p.name for p in wanted], (impl, name, have)
    for extra in given[len(wanted):]:
        assert extra.default is not inspect.Parameter.empty, f"{impl.__name__}.{name}: {extra.name} needs a default"
    for p in wanted[1:]:  # self has no annotation
        assert have_hints.get(p.name) == want_hints[p.name], (impl.__name__, name, p.name)
    assert have_hints.get("return") == want_hints["return"], (impl.__name__, name, "return")


def test_the_double_is_a_renderer():
    assert isinstance(FakeRenderer(), Renderer)


def test_the_service_s_refinement_policy_travels_beside_the_request():
    """The request says what the frame shows; how much refinement the service allows (its time limit,
    a step's time, deferral under load) is a RefinePolicy passed beside it to render(), not fields of
    the request that every view key and cache has to leave out."""
    assert not {f.name for f in dataclasses.fields(RenderRequest)} & {"refine_limit_ms", "defer_refinement",
                                                                       "time_budget_ms"}
    assert [p.name for p in inspect.signature(Renderer.render).parameters.values()][:4] == \
        ["self", "key", "request", "policy"]
    assert {f.name for f in dataclasses.fields(RefinePolicy)} == {"limit_ms", "step_ms", "defer"}
