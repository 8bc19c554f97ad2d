"""Batch client of a running voxlight service (`voxlight render --server URL ...`).

    render_via_server("http://127.0.0.1:8000", "scan.nii.gz", "out.png", {"mode": "lao", "converge": True})

The parameters are the service's render JSON: the flat names of the request
model's field list (voxlight/params.py), which are also `voxlight render`'s
flags (cli.frame_values gives them from a command line).

The input is a volume id known to the service (e.g. ``demo``) or a local
file/folder, which is uploaded first (a folder, e.g. a DICOM series, is sent
as a zip).  Frames are requested with ``POST /volumes/{id}/render``; a 503
(queue full) is retried after its Retry-After.  Each written frame prints one
JSON line, like the in-process `voxlight render`.  The API key comes from
``api_key=`` or the environment variable ``VOXLIGHT_API_KEY``.
"""

from __future__ import annotations

import io
import json
import os
import sys
import time
import zipfile
from pathlib import Path

import httpx



class ServerError(RuntimeError):
    """The service refused a request; the message carries its `detail`."""


def _detail(resp: httpx.Response) -> str:
    try:
        return str(resp.json().get("detail", resp.text))
    except ValueError:
        return resp.text[:300]


def turntable_frames(path: str, n: int, azimuth: float) -> list[tuple[Path, float]]:
    """(output path, azimuth) of each frame: one frame, or n around the volume
    named OUT_000.png ... (shared by local and `--server` rendering)."""
    out = Path(path)
    if n <= 1:
        return [(out, azimuth)]
    return [(out.with_name(f"{out.stem}_{i:03d}{out.suffix}"), azimuth + 360.0 * i / n) for i in range(n)]


def write_animation(path: str, data: bytes, frames: int) -> None:
    """Write a turntable's encoded animation and say so (one JSON line, as a frame's;
    shared by local and `--server` rendering)."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(data)
    print(json.dumps({"output": str(out), "frames": frames, "bytes": len(data)}))


class Client:
    def __init__(self, url: str, api_key: str | None = None, timeout: float = 600.0) -> None:
        key = api_key if api_key is not None else os.environ.get("VOXLIGHT_API_KEY")
        headers = {"Authorization": f"Bearer {key}"} if key else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout)

    def close(self) -> None:
        self.http.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _request(self, method: str, path: str, retries: int = 60, **kw) -> httpx.Response:
        for _ in range(retries):
            try:
                resp = self.http.request(method, path, **kw)
            except httpx.TransportError as exc:
                raise ServerError(f"cannot reach the service at {self.http.base_url}: {exc}") from None
            if resp.status_code == 503 and "retry-after" in resp.headers:
                time.sleep(min(10.0, float(resp.headers["retry-after"] or 1)))
                continue
            if resp.status_code >= 400:
                raise ServerError(f"{method} {path}: {resp.status_code} {_detail(resp)}")
            return resp
        raise ServerError(f"{method} {path}: the service stayed busy (503)")

    def volumes(self) -> list[dict]:
        return self._request("GET", "/volumes").json()

    def upload(self, path: str | os.PathLike) -> tuple[dict, bool]:
        """(the volume's record, whether this upload stored it): a DICOM series the service holds
        already answers with that volume (200), which is not this client's to delete."""
        resp = self._upload(Path(path))
        return resp.json(), resp.status_code == 201

    def delete(self, volume_id: str) -> None:
        self._request("DELETE", f"/volumes/{volume_id}", retries=3)

    def _upload(self, p: Path) -> httpx.Response:
        if p.is_dir():  # a DICOM series (or a header + data file): send the folder as one zip
            buf = io.BytesIO()
            with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
                for f in sorted(p.rglob("*")):
                    if f.is_file():
                        zf.write(f, f.relative_to(p).as_posix())
            files = {"file": (p.name + ".zip", buf.getvalue(), "application/zip")}
            return self._request("POST", "/volumes", retries=1, files=files)
        with open(p, "rb") as f:
            return self._request("POST", "/volumes", retries=1,
                                 files={"file": (p.name, f, "application/octet-stream")})

    def attach_labels(self, volume_id: str, path: str | os.PathLike) -> dict:
        """Attach a label map file to a volume (POST /volumes/{id}/segmentations); its record."""
        with open(path, "rb") as f:
            return self._request("POST", f"/volumes/{volume_id}/segmentations", retries=1,
                                 files={"file": (Path(path).name, f, "application/octet-stream")}).json()

    def render(self, volume_id: str, params: dict) -> tuple[bytes, dict]:
        """One frame; returns (image bytes, refinement/timing headers)."""
        resp = self._request("POST", f"/volumes/{volume_id}/render", json=params)
        h = resp.headers
        info = {"step": int(h.get("x-refinement-step", 0)), "total": int(h.get("x-refinement-total", 0)),
                "converged": h.get("x-converged") == "true", "server_timing": h.get("server-timing", "")}
        return resp.content, info


def render_via_server(url: str, source, out_path: str, params: dict | None = None, *,
                      api_key: str | None = None, turntable: int = 0, keep: bool = False,
                      label_map: str | None = None, animation: str | None = None, fps: int = 12) -> int:
    """Render `source` (a volume id or a local file/folder to upload) to `out_path`.  A copy this
    call uploaded is deleted from the service after its frames unless `keep` (a series the service
    held already stays: it is not this call's); so is the segmentation it attached from `label_map`
    (a label map file on the volume's grid, drawn with it).

    With `animation` (gif | webp | mp4) the turntable's frames are encoded into one animation at
    `out_path`, `fps` frames a second, by the encoder of the service's /turntable.

    Returns an exit code (0 ok); errors raise ServerError (a RuntimeError) or
    EncodeError for an output name that is not .png/.jpg/.webp.
    """
    from .camera import DEFAULT_VIEW
    from .encode import decode_image, encode_animation, format_of

    params = {**(params or {}), "format": "png" if animation else format_of(out_path)}
    frames = []
    with Client(url, api_key=api_key) as client:
        src = Path(str(source))
        uploaded = False
        if src.exists():
            record, uploaded = client.upload(src)
            volume_id = record["id"]
        else:
            volume_id = str(source)
        segmentation = None
        try:
            if label_map is not None:
                segmentation = client.attach_labels(volume_id, label_map)["id"]
                params["segmentation"] = segmentation
            start = float(params.get("azimuth", DEFAULT_VIEW["azimuth"]))  # the front ends' view, not the model's 0
            for out, azimuth in turntable_frames(out_path, turntable, start):
                p = {**params, "azimuth": azimuth}
                body, info = client.render(volume_id, p)
                if animation:
                    frames.append(decode_image(body))
                    continue
                out.parent.mkdir(parents=True, exist_ok=True)
                out.write_bytes(body)
                print(json.dumps({"output": str(out), "volume": volume_id, **info}), file=sys.stdout)
            if animation:
                write_animation(out_path, encode_animation(frames, fps, animation), len(frames))
        finally:
            if uploaded and not keep:
                client.delete(volume_id)  # its segmentations go with it
            elif segmentation is not None and not keep:
                client._request("DELETE", f"/volumes/{volume_id}/segmentations/{segmentation}", retries=3)
    return 0
