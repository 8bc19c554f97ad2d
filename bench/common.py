"""Shared benchmark helpers: test volumes and robust timing."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# The harness that starts `voxlight serve` on a free port (tests/service_process.py) is
# shared with the tests and is not part of the installed package.
sys.path.insert(0, str(ROOT / "tests"))
from service_process import ServiceProcess  # noqa: E402,F401
SHARED_DATA = Path(os.environ.get("VOXLIGHT_SHARED_DATA", ROOT.parent / "shared" / "data"))
CT_HEAD = SHARED_DATA / "ct_head_cthead" / "cthead.nii.gz"


def ct_head():
    from voxlight.io import load_volume

    return load_volume(CT_HEAD)


def lit(azimuth: float, elevation: float) -> dict:
    """The request's light, as this tree spells it (one `Light` since issue 21; two angle fields before),
    so that an older tree's package renders the same frames."""
    try:
        from voxlight.camera import Light
    except ImportError:
        return {"light_azimuth": azimuth, "light_elevation": elevation}
    return {"light": Light(azimuth, elevation)}

def synthetic_ct(size: int):
    """A CT-like head phantom of size^3 voxels (bench/phantom.py: the demo head the earlier
    figures were measured on)."""
    from phantom import ct_phantom

    return ct_phantom(size)


def timed(fn, repeat: int = 5, warmup: int = 1) -> dict:
    """Median/min/max wall time in ms of fn() after warm-up runs."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    return {"median_ms": round(statistics.median(times), 2), "min_ms": round(min(times), 2),
            "max_ms": round(max(times), 2), "runs": repeat}


def machine(ctx=None) -> dict:
    info = {"python": sys.version.split()[0], "platform": platform.platform(), "cpus": os.cpu_count()}
    if ctx is not None:
        info["gl_renderer"] = ctx.info.get("GL_RENDERER")
        info["gl_version"] = ctx.info.get("GL_VERSION")
    return info


def emit(result: dict, name: str | None = None, echo: bool = True) -> None:
    """Print the result as JSON (unless not `echo`) and write it to bench/results/<name>.json."""
    text = json.dumps(result, indent=2)
    if echo:
        print(text)
    if name:
        out = ROOT / "bench" / "results" / f"{name}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
