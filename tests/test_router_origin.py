"""A signed-in browser behind the router: the replicas compare a cookie request's Origin with
the origin the browser reached, scheme, host and port (issue 22, row 1).  nginx's `Host $host`
drops the port, so the router passes the browser's Host with its port as X-Forwarded-Host;
without it every cookie write through the router was refused 403 (and the viewer's socket
closed 1008) once an API key was set.  One replica behind a real nginx (deploy/cluster.py)."""

from __future__ import annotations

import httpx
import pytest

from test_cluster import Cluster

KEY = "router-origin-key-0123456789"


@pytest.fixture(scope="module")
def keyed_cluster(tmp_path_factory):
    import shutil
    from pathlib import Path

    if shutil.which("nginx") is None and not Path("/usr/sbin/nginx").exists():
        pytest.skip("nginx is not installed (deploy/install-system-deps.sh --cluster)")
    c = Cluster(tmp_path_factory.mktemp("keyed"), replicas=1, env={"VOXLIGHT_API_KEY": KEY}).start()
    yield c
    c.stop()


def test_a_cookie_write_through_the_router_from_its_own_origin_is_allowed(keyed_cluster):
    url = keyed_cluster.url
    with httpx.Client(base_url=url, timeout=30) as c:
        r = c.post("/session", json={"api_key": KEY}, headers={"Origin": url})
        assert r.status_code in (200, 201, 204), (r.status_code, r.text)
        cookie = r.cookies["voxlight_session"]
        jar = {"Cookie": f"voxlight_session={cookie}"}
        host, port = url.split("://", 1)[1].rsplit(":", 1)
        other = c.delete("/volumes/no-such-volume", headers={**jar, "Origin": f"http://{host}:{int(port) + 1}"})
        assert other.status_code == 403, (other.status_code, other.text)
        own = c.delete("/volumes/no-such-volume", headers={**jar, "Origin": url})
        assert own.status_code == 404, (own.status_code, own.text)  # past the origin check
