"""First converged frame after a restart against a cold one (issue 24): illumination states
kept in the data directory (voxlight/illumination_store.py) and read back by a restarted
replica.

For each volume: a fresh `voxlight serve` on a new data directory, the volume uploaded, one
`converge=true` frame (cold: every term computed), idle time until the converged states are
on disk; the service stopped and started again on the same directory, the same frame (warm).
Prints the two wall times, their ratio, the warm frame's Server-Timing and the bytes on disk
per stored term.

    .venv/bin/python bench/warm_restart.py [--size 256] [--mode scattering] [--volume PATH ...]
"""

from __future__ import annotations

import argparse
import io
import json
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from common import CT_HEAD, SHARED_DATA, ServiceProcess, emit, machine

CT_ABDOMEN = SHARED_DATA / "ct_abdomen_totalseg" / "example_ct.nii.gz"
SETTINGS = {"max_refine_ms": 1_800_000}  # converge=true converges in one request, however long it takes


def stored_terms(folder: Path) -> list[dict]:
    out = []
    for f in sorted(folder.glob("*.npz")):
        with np.load(f, allow_pickle=False) as z:
            meta = json.loads(bytes(z["meta"]).decode())
            raw = sum(z[n].nbytes for n in z.files if n != "meta")
        out.append({"part": meta["kind"], "bytes_on_disk": f.stat().st_size, "texel_bytes": raw})
    return out


def one(path: Path, frame: dict, work: Path) -> dict:
    data = work / path.name.split(".")[0]
    with ServiceProcess(data, work / "server.log", **SETTINGS) as s, httpx.Client(base_url=s.url, timeout=1800) as c:
        r = c.post("/volumes", files={"file": (path.name, path.read_bytes())}, data={"name": "bench"})
        r.raise_for_status()
        vid = r.json()["id"]
        t = time.perf_counter()
        cold = c.get(f"/volumes/{vid}/render", params={**frame, "converge": "true"})
        cold_s = time.perf_counter() - t
        assert cold.status_code == 200 and cold.headers["x-converged"] == "true", cold.text[:200]
        folder = data / ".illumination" / vid
        deadline = time.monotonic() + 600
        t = time.perf_counter()
        while len(list(folder.glob("*.npz"))) < 5 and time.monotonic() < deadline:  # 3 terms, pre-lit, exposure
            time.sleep(0.2)
        stored_s = time.perf_counter() - t
        stored = stored_terms(folder)
    with ServiceProcess(data, work / "server.log", **SETTINGS) as s, httpx.Client(base_url=s.url, timeout=1800) as c:
        t = time.perf_counter()
        warm = c.get(f"/volumes/{vid}/render", params={**frame, "converge": "true"})
        warm_s = time.perf_counter() - t
        assert warm.status_code == 200 and warm.headers["x-converged"] == "true"
        restored = c.get("/stats").json()["renderer"]["illumination_store"]
    same = np.array_equal(_pixels(warm.content), _pixels(cold.content))
    return {"volume": path.name, "cold_s": round(cold_s, 2), "warm_s": round(warm_s, 2),
            "ratio": round(warm_s / cold_s, 3), "same_image": bool(same),
            "cold_server_timing": cold.headers["server-timing"], "warm_server_timing": warm.headers["server-timing"],
            "written_within_s": round(stored_s, 2), "stored": stored,
            "bytes_per_state": sum(t["bytes_on_disk"] for t in stored), "restored": restored}


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", type=int, default=256)
    p.add_argument("--mode", default="scattering")
    p.add_argument("--volume", type=Path, action="append")
    a = p.parse_args()
    frame = {"mode": a.mode, "preset": "CT-Bone", "width": a.size, "height": a.size, "azimuth": 30, "elevation": 10}
    volumes = a.volume or [v for v in (CT_HEAD, CT_ABDOMEN) if v.exists()]
    with tempfile.TemporaryDirectory(prefix="voxlight-warm-") as tmp:
        runs = [one(v, frame, Path(tmp)) for v in volumes]
    emit({"benchmark": "warm_restart", "frame": frame, "runs": runs, "machine": machine()}, "warm_restart")


if __name__ == "__main__":
    main()
