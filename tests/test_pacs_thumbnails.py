"""Series thumbnails in the PACS panel (issue 24 item 5): GET /dicomweb/{source}/studies/{study}/
series/{series}/thumbnail passes on the image the PACS renders (WADO-RS `.../series/{uid}/rendered`),
so the browser never talks to the PACS and never sees its credentials; a PACS without a rendered
endpoint (tests/hostile_pacs.py's stand-in answers it with JSON) gives a 404 that says so, and the
service keeps serving.

You should see: a JPEG of at most 64x64 pixels from a real Orthanc with basic auth (its password in
no answer header or body), a 404 "offers no rendered image" from the stand-in, and a 422 for a size
out of range.
"""

from __future__ import annotations

import base64
import io
import json

import httpx
import pytest

from dicom_series import small_stack
from hostile_pacs import HostilePacs
from orthanc import Orthanc
from service_process import ServiceProcess
from test_dicomweb import _need_orthanc

pytestmark = pytest.mark.http
USER, PASSWORD = "thumbs", "pw-never-in-an-answer"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    return small_stack(tmp_path_factory.mktemp("thumbs"), seed="thumbnails", n=4)


@pytest.fixture(scope="module")
def orthanc(stack, tmp_path_factory):
    _need_orthanc()
    o = Orthanc(tmp_path_factory.mktemp("orthanc-thumbs"), users={USER: PASSWORD}).start()
    try:
        o.upload(stack["files"])
        yield o
    finally:
        o.stop()


def test_a_thumbnail_comes_from_the_pacs_rendered_endpoint(tmp_path, stack, orthanc, monkeypatch):
    from PIL import Image

    monkeypatch.setenv("VOXTEST_THUMB_USER", USER)
    monkeypatch.setenv("VOXTEST_THUMB_PASSWORD", PASSWORD)
    hostile = HostilePacs(stack)
    sources = {"pacs": {"url": orthanc.dicomweb, "auth": "basic", "user_env": "VOXTEST_THUMB_USER",
                        "password_env": "VOXTEST_THUMB_PASSWORD"},
               "plain": {"url": hostile.url}}
    path = f"/dicomweb/{{}}/studies/{stack['study']}/series/{stack['series']}/thumbnail"
    try:
        with ServiceProcess(tmp_path / "data", tmp_path / "server.log", fake_renderer=True,
                            dicomweb_sources=json.dumps(sources)) as s, \
                httpx.Client(base_url=s.url, timeout=60) as c:
            r = c.get(path.format("pacs"), params={"size": 64})
            assert r.status_code == 200, r.text
            assert r.headers["content-type"] in ("image/jpeg", "image/png"), r.headers
            image = Image.open(io.BytesIO(r.content))
            assert max(image.size) <= 64, image.size
            secret = base64.b64encode(f"{USER}:{PASSWORD}".encode())
            assert PASSWORD.encode() not in r.content and secret not in r.content
            assert not any(PASSWORD in v or secret.decode() in v for v in r.headers.values())

            none = c.get(path.format("plain"))  # the stand-in has no rendered endpoint
            assert none.status_code == 404 and "offers no rendered image" in none.json()["detail"], none.text
            assert any(p.endswith("/rendered") for p in hostile.paths)
            assert c.get(path.format("pacs"), params={"size": 4096}).status_code == 422
            assert c.get(path.format("nope")).status_code == 404
            assert c.get("/healthz").status_code == 200
    finally:
        hostile.stop()
