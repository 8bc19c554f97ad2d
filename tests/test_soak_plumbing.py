"""The cluster soak's PACS side (bench/soak_cluster.py, `make soak`) in a few seconds: its hostile
sources (tests/hostile_pacs.py) against one server with the tests' renderer and short PACS
timeouts, each kind of HOSTILE asked once through the soak's own code. Not the soak; its plumbing.

You should see: every hostile kind answered with the status the soak expects of it and a JSON
detail, the well source's search 200 and its series opened, rendered and deleted, the answers
counted by kind, nothing requested outside the PACS's DICOMweb root, and no error recorded.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from test_service import Server

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import soak_cluster  # noqa: E402  (bench/soak_cluster.py)

pytestmark = pytest.mark.http


def test_every_hostile_kind_is_answered_as_the_soak_expects(tmp_path):
    pacs = soak_cluster.Pacs(tmp_path)
    srv = Server(tmp_path / "data", tmp_path / "server.log", fake_renderer=True, idle_refine="false",
                 dicomweb_sources=pacs.config(), dicomweb_timeout_s=1, dicomweb_fetch_timeout_s=2,
                 dicomweb_source_concurrency=1, dicomweb_max_metadata_bytes=4 << 20,
                 dicomweb_max_qido_bytes=1 << 20, max_upload_bytes=4 << 20)
    try:
        srv.start()
        addr = f"127.0.0.1:{srv.port}"
        one_replica = SimpleNamespace(url=srv.url, servers=[addr], info={"replicas": [{"addr": addr,
                                                                                       "pid": srv.proc.pid}]})
        run = soak_cluster.ClusterSoak(one_replica, pacs, time.monotonic())
        kinds = [threading.Thread(target=run.hostile, args=(kind,)) for kind in soak_cluster.HOSTILE]
        kinds.append(threading.Thread(target=run.hostile, args=("search_wedged",)))  # beyond its limit of 1
        for t in kinds:
            t.start()
        run.well_search()
        run.well_series()
        for t in kinds:
            t.join(30)
        assert run.errors == []
        for kind, (_, _, expected, _) in soak_cluster.HOSTILE.items():
            answered = run.pacs_answers.get(kind, {})
            assert answered and {int(code) for code in answered} <= expected, (kind, answered)
        assert run.pacs_answers["search_well"] == {"200": 1} and run.pacs_answers["series_well"] == {"201": 1}
        assert run.counts["well_series_opened"] == 1
        assert pacs.outside_root() == []
    finally:
        srv.stop()
        pacs.stop()
