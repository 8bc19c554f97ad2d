"""Time from the first request to the first rendered frame of a series opened from a PACS.

    .venv/bin/python bench/dicomweb_fetch.py [--quick] [--repeat 3] [--parallel 8] [--out NAME]

A real Orthanc (Debian's orthanc + orthanc-dicomweb, on a free loopback port)
holds the CT head written as a DICOM series (113 slices 256x256, uncompressed)
and a synthetic 512x512x400 CT series (``--quick``: the CT head only).  A real
``voxlight serve`` (the GPU renderer; llvmpipe here) has it as source ``pacs``.
For each series, in the same run and alternating, ``--repeat`` times:

* ``bare_transfer``: plain parallel GETs of the series' instances (WADO-RS, as
  stored, ``--parallel`` at once, httpx, bodies read and dropped: no parsing,
  no decoding) -- the least a fetch can cost;
* ``decode``: pydicom reading and decoding those instances with voxlight's
  ``decode_slice`` into its HU ``SliceStack``, one after the other in this process;
* ``cold``: POST /dicomweb/pacs/studies/S/series/S?wait=120 on a series that
  is not in the store (it is deleted before each run), then the first frame
  (GET .../render, ``diffuse``, 512x512 PNG) -- what a viewer waits for;
  ``fetch_timings_ms`` are the service's own phases of that fetch;
* ``streamed_first_frame``: POST ...?wait=0 on a series not in the store, then GET .../render
  repeated until it answers 200: since issue 20 the first frame comes from the instances in so
  far (a preview, while the others arrive); ``streamed_complete_frame``: from the same POST until
  the first frame of the complete volume (no preview note).  Alternated with ``cold``;
* ``warm``: the same two requests once the series is stored and has been
  rendered (the open answers 200 from the store; the frame is another view);
* ``uploaded``: the same frame request for an uploaded copy of the same voxels
  (a NIfTI written from the fetched volume), fetched its record with GET
  /volumes/{id} first -- warm should cost the same;
* ``upload_first_frame``: the first frame of that uploaded copy right after its
  upload (the GPU upload and the first ray cast), the part of ``cold`` that is
  rendering rather than fetching.

Also, per series: the instances retrieved with dicomweb-client's
``retrieve_instance`` and with httpx + pydicom (both parse the DICOM, neither
decodes pixels), the comparison behind the service's choice of httpx for
instances.  Targets (issue 11): cold <= 1.5 x (bare_transfer + decode); warm =
uploaded.  The load average before and after says how busy the shared machine was.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import CT_HEAD, ServiceProcess, emit, machine  # noqa: E402 (puts tests/ on the path too)
from dicom_series import series_from_nifti, synthetic_series  # noqa: E402
from orthanc import Orthanc  # noqa: E402

ACCEPT = 'multipart/related; type="application/dicom"; transfer-syntax=*'
FRAME = {"mode": "diffuse", "width": 512, "height": 512, "format": "png"}


def median(xs):
    return round(statistics.median(xs), 1) if xs else None


def instances(orthanc_dw: str, s: dict) -> list[str]:
    import httpx

    meta = httpx.get(f"{orthanc_dw}/studies/{s['study']}/series/{s['series']}/metadata", timeout=60).json()
    return [m["00080018"]["Value"][0] for m in meta]


def bare_transfer(orthanc_dw: str, s: dict, sops: list[str], parallel: int) -> tuple[float, list[bytes]]:
    import httpx

    base = f"{orthanc_dw}/studies/{s['study']}/series/{s['series']}/instances/"
    with httpx.Client(limits=httpx.Limits(max_connections=parallel, max_keepalive_connections=parallel),
                      timeout=60) as c:
        t = time.perf_counter()
        with ThreadPoolExecutor(parallel) as pool:
            bodies = list(pool.map(lambda u: c.get(base + u, headers={"Accept": ACCEPT}).content, sops))
        return (time.perf_counter() - t) * 1e3, bodies


def decode(bodies: list[bytes]) -> float:
    import pydicom

    from voxlight.io.dicom import SliceStack, decode_slice

    t = time.perf_counter()
    stack = None
    for k, b in enumerate(bodies):
        start = b.find(b"\r\n\r\n") + 4
        end = b.rfind(b"\r\n--", 0, len(b) - 4)
        ds = pydicom.dcmread(io.BytesIO(b[start:end]), force=True)
        stack = stack or SliceStack(len(bodies), int(ds.Rows), int(ds.Columns))
        stack.put(k, *decode_slice(ds, "instance", int(ds.Rows), int(ds.Columns)))
    return (time.perf_counter() - t) * 1e3


def client_comparison(orthanc_dw: str, s: dict, sops: list[str], parallel: int) -> dict:
    """dicomweb-client retrieve_instance vs httpx GET + pydicom, both parsing the DICOM."""
    import httpx
    import pydicom
    from dicomweb_client.api import DICOMwebClient

    from voxlight.service.dicomweb.client import single_part

    dw = DICOMwebClient(orthanc_dw)
    dw.set_http_retry_params(retry=False)
    t = time.perf_counter()
    with ThreadPoolExecutor(parallel) as pool:
        list(pool.map(lambda u: dw.retrieve_instance(s["study"], s["series"], u, media_types=(("application/dicom", "*"),)),
                      sops))
    t_dw = (time.perf_counter() - t) * 1e3
    base = f"{orthanc_dw}/studies/{s['study']}/series/{s['series']}/instances/"
    with httpx.Client(limits=httpx.Limits(max_connections=parallel, max_keepalive_connections=parallel),
                      timeout=60) as c:
        def one(u):
            r = c.get(base + u, headers={"Accept": ACCEPT})
            return pydicom.dcmread(io.BytesIO(single_part(r.content, r.headers["content-type"], "bench")), force=True)

        t = time.perf_counter()
        with ThreadPoolExecutor(parallel) as pool:
            list(pool.map(one, sops))
        t_httpx = (time.perf_counter() - t) * 1e3
    return {"dicomweb_client_ms": round(t_dw, 1), "httpx_ms": round(t_httpx, 1)}


def streamed(c, path: str, rep: int, runs: dict) -> str:
    """A viewer's open that does not wait for the fetch: the first frame (a preview while instances
    arrive) and the first of the complete volume, both from the POST; the volume's id."""
    t = time.perf_counter()
    r = c.post(path, params={"wait": 0})
    assert r.status_code in (201, 202), r.text
    vid = r.json()["id"]
    first = None
    while True:
        f = c.get(f"/volumes/{vid}/render", params={**FRAME, "azimuth": 10 * rep + 5})
        if f.status_code == 200:
            first = first or time.perf_counter()
            if "x-voxlight-degraded" not in f.headers or "preview" not in f.headers["x-voxlight-degraded"]:
                break
        else:
            assert f.status_code == 503, f.text
            time.sleep(0.05)
    runs["streamed_first_frame"].append((first - t) * 1e3)
    runs["streamed_complete_frame"].append((time.perf_counter() - t) * 1e3)
    return vid


def run_series(name: str, s: dict, orthanc: Orthanc, server: ServiceProcess, repeat: int, parallel: int,
               workdir: Path) -> dict:
    import httpx
    import nibabel as nib
    import numpy as np

    sops = instances(orthanc.dicomweb, s)
    path = f"/dicomweb/pacs/studies/{s['study']}/series/{s['series']}"
    c = httpx.Client(base_url=server.url, timeout=600)
    runs = {k: [] for k in ("bare_transfer", "decode", "cold", "cold_open", "streamed_first_frame",
                            "streamed_complete_frame", "warm", "uploaded", "upload_first_frame")}
    fetch_timings = []
    nbytes = 0
    vid = uploaded = None
    for rep in range(repeat):
        ms, bodies = bare_transfer(orthanc.dicomweb, s, sops, parallel)
        runs["bare_transfer"].append(ms)
        nbytes = sum(len(b) for b in bodies)
        runs["decode"].append(decode(bodies))
        del bodies

        for kind in (("cold", "streamed") if rep % 2 == 0 else ("streamed", "cold")):
            if vid is not None:
                assert c.delete(f"/volumes/{vid}").status_code == 204
            if kind == "streamed":
                vid = streamed(c, path, rep, runs)
                continue
            t = time.perf_counter()
            r = c.post(path, params={"wait": 120})
            t_open = time.perf_counter()
            assert r.status_code == 201, r.text
            vid = r.json()["id"]
            f = c.get(f"/volumes/{vid}/render", params={**FRAME, "azimuth": 10 * rep})
            assert f.status_code == 200, f.text
            runs["cold"].append((time.perf_counter() - t) * 1e3)
            runs["cold_open"].append((t_open - t) * 1e3)
            fetch_timings.append(r.json()["dicomweb"].get("timings_ms", {}))

        if uploaded is None:  # an uploaded copy of the same voxels, for the warm comparison
            d = server.data_dir / vid
            data = np.load(d / "volume.npy")
            g = json.loads((d / "meta.json").read_text())["geometry"]
            aff = np.diag([-g["spacing"][0], -g["spacing"][1], g["spacing"][2], 1.0])  # LPS -> RAS
            aff[:3, 3] = [-g["origin"][0], -g["origin"][1], g["origin"][2]]
            nii = workdir / f"{name}.nii"
            nib.save(nib.Nifti1Image(np.ascontiguousarray(data.transpose(2, 1, 0)), aff), nii)
            with open(nii, "rb") as fh:
                up = c.post("/volumes", files={"file": (nii.name, fh)})
            assert up.status_code == 201, up.text
            uploaded = up.json()["id"]
            t = time.perf_counter()
            assert c.get(f"/volumes/{uploaded}/render", params=FRAME).status_code == 200
            runs["upload_first_frame"].append((time.perf_counter() - t) * 1e3)

        order = [("warm", vid), ("uploaded", uploaded)]
        for label, target in (order if rep % 2 == 0 else order[::-1]):  # alternate: drift is shared
            for az in (40 + rep, 80 + rep):
                t = time.perf_counter()
                first = c.post(path) if label == "warm" else c.get(f"/volumes/{target}")
                f = c.get(f"/volumes/{target}/render", params={**FRAME, "azimuth": az})
                assert first.status_code == 200 and f.status_code == 200
                runs[label].append((time.perf_counter() - t) * 1e3)
    c.delete(f"/volumes/{uploaded}")
    c.close()
    med = {k: median(v) for k, v in runs.items()}
    base = med["bare_transfer"] + med["decode"]
    return {
        "instances": len(sops), "bytes": nbytes, "median_ms": med,
        "runs_ms": {k: [round(x, 1) for x in v] for k, v in runs.items()},
        "fetch_timings_ms": fetch_timings,
        "cold_over_transfer_plus_decode": round(med["cold"] / base, 2),
        "streamed_first_frame_over_transfer_plus_decode": round(med["streamed_first_frame"] / base, 2),
        "streamed_complete_frame_over_transfer_plus_decode": round(med["streamed_complete_frame"] / base, 2),
        "cold_minus_first_frame_over_transfer_plus_decode":
            round((med["cold"] - med["upload_first_frame"]) / base, 2),
        "warm_over_uploaded": round(med["warm"] / med["uploaded"], 2),
        "clients": client_comparison(orthanc.dicomweb, s, sops, parallel),
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="the CT head only")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--parallel", type=int, default=8, help="VOXLIGHT_DICOMWEB_PARALLEL and the bare GETs'")
    p.add_argument("--out", default=None, help="result name under bench/results (default dicomweb_fetch_cpu)")
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="voxlight-dwbench-") as tmp:
        tmp = Path(tmp)
        series = {"ct_head": series_from_nifti(CT_HEAD, tmp / "head", seed="bench-head")}
        if not args.quick:
            series["synthetic_512x512x400"] = synthetic_series(tmp / "synthetic", 512, 512, 400, seed="bench-syn")
        orthanc = Orthanc(tmp / "orthanc", verbose=False).start()
        server = None
        try:
            for s in series.values():
                orthanc.upload(s["files"])
            server = ServiceProcess(tmp / "data", tmp / "server.log", idle_refine="false",
                                    dicomweb_parallel=args.parallel,
                                    dicomweb_sources=json.dumps({"pacs": {"url": orthanc.dicomweb}})).start()
            results = {name: run_series(name, s, orthanc, server, args.repeat, args.parallel, tmp)
                       for name, s in series.items()}
        finally:
            if server is not None:
                server.stop()
            orthanc.stop()
    result = {
        "benchmark": "dicomweb_fetch", "machine": machine(), "frame": FRAME, "parallel": args.parallel,
        "repeat": args.repeat, "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in os.getloadavg()], "series": results,
        "targets": {"cold_over_transfer_plus_decode": 1.5, "streamed_first_frame_over_transfer_plus_decode": 1.5,
                    "warm_over_uploaded": 1.0},
        "wall_s": round(time.perf_counter() - t_start, 1),
    }
    emit(result, args.out or ("dicomweb_fetch_cpu_quick" if args.quick else "dicomweb_fetch_cpu"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
