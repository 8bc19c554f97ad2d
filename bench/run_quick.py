"""`make bench`: the quick benchmark set, one after the other (they share the
machine's cores), each printing JSON into bench/results/*_quick.json or its
own result file.  Meant to finish in under 10 minutes on 2 llvmpipe cores.
(On an NVIDIA machine: bench/gpu_quick.sh.)

    .venv/bin/python bench/run_quick.py [--skip NAME ...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
PY = sys.executable

QUICK_SET = [
    ("sampling_rate", [PY, str(HERE / "sampling_rate.py")]),
    ("frame", [PY, str(HERE / "frame.py"), "--quick", "--repeat", "3", "--out", "frame_cpu_quick"]),
    ("frame_cost", [PY, str(HERE / "frame_cost.py"), "--quick"]),
    ("illumination", [PY, str(HERE / "illumination.py"), "--quick"]),
    ("scaling", [PY, str(HERE / "scaling.py"), "--quick"]),
    ("vtk_peer", [PY, str(HERE / "vtk_peer.py"), "--quick"]),
    ("http_latency", [PY, str(HERE / "http_latency.py"), "--quick"]),
    ("loadtest", [PY, str(HERE / "loadtest" / "run.py"), "--quick"]),
    ("dicomweb_fetch", [PY, str(HERE / "dicomweb_fetch.py"), "--quick", "--repeat", "2"]),
    # FLIP / SSIM against reference renders: the references are cached in bench/.cache, so only
    # a first run (or one after a change to the rendering code) renders them (~2-3 min here)
    ("quality", [PY, str(HERE / "quality.py"), "--quick"]),
]
TIMEOUT_S = {"quality": 480}  # the others: 300


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--skip", nargs="*", default=[], help="names to leave out")
    args = p.parse_args(argv)
    summary = {}
    for name, cmd in QUICK_SET:
        if name in args.skip or not Path(cmd[1]).exists():
            summary[name] = {"status": "skipped"}
            continue
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S.get(name, 300))
        summary[name] = {"status": "ok" if proc.returncode == 0 else f"failed ({proc.returncode})",
                         "seconds": round(time.perf_counter() - t, 1)}
        if proc.returncode != 0:
            summary[name]["stderr_tail"] = proc.stderr[-2000:]
        print(f"{name}: {summary[name]['status']} in {summary[name]['seconds']} s", file=sys.stderr, flush=True)
    print(json.dumps(summary, indent=2))
    return 0 if all(v["status"] in ("ok", "skipped") for v in summary.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
