"""One field list of a frame's parameters (voxlight/params.py) behind every front end:
the HTTP query and body, the `voxlight render` flags and the `--server` client's JSON
take each parameter, with the same default, and give the same RenderRequest.
You should see this test fail when a front end misses a parameter."""

from __future__ import annotations

import json
import typing

import numpy as np
import pytest

from voxlight import params as frame_params
from voxlight.cli import build_parser, frame_values
from voxlight.service.schemas import RenderBody, RenderParams, ViewerMessage, to_request
from voxlight.transfer import preset
from voxlight.volume import Volume

VOLUME = Volume(np.zeros((4, 4, 4), np.int16), (1.0, 1.0, 1.0), "CT")
TF = preset("CT-Bone")
PARAMS = frame_params.flat_params()


# Parameters whose text has a syntax of its own (voxlight/segmentation.py LabelView).
TEXT_EXAMPLES = {"segmentation": "seg-1", "labels": "5:#ff0000:0.5,7:off"}


def example(p: frame_params.FlatParam):
    """A valid value of p that differs from its default."""
    t, d, s = p.type, p.default, p.spec
    if p.name in TEXT_EXAMPLES:
        return TEXT_EXAMPLES[p.name]
    if t is bool:
        return not d
    if typing.get_origin(t) is typing.Literal:
        return next(c for c in typing.get_args(t) if c != d)
    if typing.get_origin(t) is tuple:
        return [round((x + 0.5) / 2, 3) for x in d]
    if t is str:
        return "#102030"
    if d is None:
        return float((s.ge or s.gt or 0) + 1.5)
    for step in ((1, -1) if t is int else (0.5, -0.5, 1.0, -1.0)):
        v = d + step
        if (s.le is None or v <= s.le) and (s.ge is None or v >= s.ge) and (s.gt is None or v > s.gt):
            try:
                (s.parse or float)(v)
            except ValueError:
                continue
            return v
    raise AssertionError(f"no example value for {p.name}")


def query_text(v) -> str:
    """A value as a query string carries it (a tuple comma-separated: clip_min=0,0,0.5)."""
    if isinstance(v, list):
        return ",".join(map(str, v))
    return str(v).lower() if isinstance(v, bool) else str(v)


def cli_argv(p, v) -> list[str]:
    if p.name == "format":
        return ["-o", f"x.{v}"]
    args = ["-o", "x.png"]
    if p.type is bool:
        return args + [p.flag if v else "--no-" + p.flag[2:]]
    return args + [p.flag, *map(str, v if isinstance(v, list) else [v])]


def requests_from_every_front_end(values: dict, argv: list[str]) -> dict:
    """name -> (RenderRequest, Encoding) from the HTTP query, the HTTP body, the viewer's
    WebSocket, the CLI and the --server client (the JSON the CLI sends)."""
    out = {}
    out["http query"] = RenderParams.model_validate({k: query_text(v) for k, v in values.items()})
    out["http body"] = RenderBody.model_validate(values)
    out["websocket"] = ViewerMessage.model_validate(values)
    cli = frame_values(build_parser().parse_args(["render", "demo", *argv]))
    out["cli"] = cli
    out["client"] = RenderBody.model_validate(json.loads(json.dumps(cli)))
    return {k: (to_request(v, VOLUME, max_image_size=4096)
                if not isinstance(v, dict) else frame_params.to_request(v, TF),
                frame_params.encoding_of(v)) for k, v in out.items()}


def test_defaults_are_one_set():
    answers = requests_from_every_front_end({}, ["-o", "x.png"])
    assert len(set(answers.values())) == 1, answers
    request, encoding = answers["cli"]
    from voxlight.request import Encoding, RenderRequest, Shading
    shading = Shading(ambient=TF.ambient, diffuse=TF.diffuse, specular=TF.specular, shininess=TF.specular_power)
    # the front ends' defaults are the request model's, but for the view they open on (camera.py)
    from voxlight.camera import DEFAULT_LIGHT, DEFAULT_VIEW, Camera, Light
    light = Light(DEFAULT_LIGHT["light_azimuth"], DEFAULT_LIGHT["light_elevation"])
    assert request == RenderRequest(tf=TF, shading=shading, camera=Camera(**DEFAULT_VIEW), light=light), \
        "the front ends' defaults are the request model's"
    assert encoding == Encoding()
    assert (request.light.azimuth, request.light.elevation) == (75.0, 35.0)


@pytest.mark.parametrize("p", PARAMS, ids=[p.name for p in PARAMS])
def test_every_front_end_takes_every_parameter(p):
    value = example(p)
    answers = requests_from_every_front_end({p.name: value}, cli_argv(p, value))
    expected = {"http query", "http body", "websocket", "cli", "client"}
    assert set(answers) == expected
    default = requests_from_every_front_end({}, ["-o", "x.png"])["cli"]
    assert len(set(answers.values())) == 1, {k: v for k, v in answers.items()}
    assert next(iter(answers.values())) != default, f"{p.name} changed nothing"


def test_the_http_models_and_the_cli_offer_exactly_the_field_list():
    names = {p.name for p in PARAMS}
    http_only = {"preset", "session", "api_key", "pacs_auth", "tf"}
    assert set(RenderBody.model_fields) - http_only == names
    assert set(RenderParams.model_fields) - http_only == names
    dests = {a.dest for a in build_parser()._subparsers._group_actions[0].choices["render"]._actions}
    assert {p.name for p in PARAMS if p.spec.cli is not False} <= dests


def test_cli_shorthands_and_bounds():
    short = frame_values(build_parser().parse_args(["render", "demo", "-o", "x.png", "--size", "96x64",
                                                     "--pan", "0.1", "0.2", "--no-skip"]))
    assert short == {"width": 96, "height": 64, "pan_x": 0.1, "pan_y": 0.2, "skip_empty": False, "format": "png"}
    from pydantic import ValidationError
    with pytest.raises(ValidationError, match="lao_directions"):
        frame_values(build_parser().parse_args(["render", "demo", "-o", "x.png", "--lao-directions", "1000"]))


def test_request_values_invert_to_request():
    """What a frame was rendered with (the viewer's status, a PNG's metadata) gives the same
    request back: every parameter at a value other than its default survives the round trip."""
    values = {p.name: example(p) for p in PARAMS if p.path[0] != "window"}
    request = frame_params.to_request(values, TF)
    again = frame_params.to_request(json.loads(json.dumps(frame_params.request_values(request))), TF)
    assert again == request


def test_window_level_moves_the_transfer_function():
    level, width = TF.window()
    request = frame_params.to_request({"tf_shift": 100, "tf_scale": 2}, TF)
    assert request.tf.window() == pytest.approx((level + 100, width * 2))
    assert request.tf.key != TF.key and request.tf.name == TF.name  # a new cache state, the same label
    query = RenderParams.model_validate({"tf_shift": "100", "tf_scale": "2"})
    assert to_request(query, VOLUME, max_image_size=4096).tf == request.tf
    from pydantic import ValidationError
    with pytest.raises(ValidationError, match="tf_scale"):
        RenderParams.model_validate({"tf_scale": "0"})


def test_crop_box_in_the_query_and_its_checks():
    q = RenderParams.model_validate({"clip_min": "0,0.25,0.5", "clip_max": "1,1,0.75"})
    request = to_request(q, VOLUME, max_image_size=4096)
    assert request.clip_min == (0, 0.25, 0.5) and request.clip_max == (1, 1, 0.75)
    from voxlight.service.schemas import ParameterError
    inverted = RenderParams.model_validate({"clip_min": "0,0,0.8", "clip_max": "1,1,0.2"})
    with pytest.raises(ParameterError, match="clip_min .* below clip_max"):
        to_request(inverted, VOLUME, max_image_size=4096)


def test_the_front_ends_share_one_default_view():
    """The viewer, the HTTP API (its schema, which the viewer reads) and the CLI open on the same
    camera and light (voxlight/camera.py DEFAULT_VIEW, DEFAULT_LIGHT; every front end's request is
    the same: test_defaults_are_one_set); the model's own default stays the anterior view the
    numerical oracles are written for."""
    from voxlight.camera import DEFAULT_LIGHT, DEFAULT_VIEW, Camera
    from voxlight.params import flat_params

    want = {**DEFAULT_VIEW, **DEFAULT_LIGHT}
    assert want == {"azimuth": 30, "elevation": 10, "light_azimuth": 75, "light_elevation": 35}
    assert {p.name: p.default for p in flat_params() if p.name in want} == want
    schema = RenderBody.model_json_schema()["properties"]
    assert {k: schema[k]["default"] for k in want} == want
    r = frame_params.to_request({}, preset("CT-Bone"))
    assert (r.camera.azimuth, r.camera.elevation, r.light.azimuth, r.light.elevation) == (30, 10, 75, 35)
    assert (Camera().azimuth, Camera().elevation) == (0, 0)


def test_a_frame_s_values_are_mapped_without_walking_the_field_list_again(monkeypatch):
    """The field list is walked once a process: a frame's mapping (resolve, request_values, the
    PNG text) reads it as made.  Each walk took 0.8 ms, nine a frame (8 ms of the service's CPU a
    frame before, 1 ms after)."""
    from voxlight.metadata import FrameValues, frame_text
    from voxlight.request import RefinementState

    values = {"width": 64, "height": 64, "mode": "lao", "tf_shift": 10.0}
    frame_params.to_request(values, preset("CT-Bone"))  # the first use walks the list
    walks = []
    monkeypatch.setattr(frame_params, "_walk", lambda *a: walks.append(a) or None)
    resolved = frame_params.resolve(values, preset("CT-Bone"))
    described = FrameValues.of(resolved.request, resolved.window, resolved.encoding)
    frame_text(described, RefinementState(1, 8), volume_id="v")
    assert walks == [] and described.values["tf_shift"] == 10.0 and described.values["width"] == 64
