"""Segmentations stored beside their volume (label maps; voxlight/segmentation.py says what one is).

Layout::

    data_dir/<volume id>/segmentations/<id>/labels.npy   the label map, uint8 or uint16, [z, y, x]
    data_dir/<volume id>/segmentations/<id>/meta.json    id, name, created, format, labels
    data_dir/.demo/segmentations/<id>/                   the built-in demo volume's (it has no directory)

Inside the volume's directory, a segmentation goes with it when the volume is deleted (its
directory is renamed away whole) and is there again after a restart, on every replica that
shares the data directory.  A segmentation directory appears only by `rename` of a complete,
fsynced one, as a volume's does.  The label maps read are kept in memory for the frames
(a few at a time).
"""

from __future__ import annotations

import json
import os
import secrets
import threading
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

from ..io._common import ReadTimeout, private, time_limit, voxel_limit
from ..segmentation import COLOURS_HEADER, SegmentationError, check_labels, describe_labels, grid_difference
from ..segmentation import on_grid_of, parse_label_table, slicer_segments
from ..volume import Volume, VolumeError
from .store import (DEMO_ID, UploadError, VolumeRecord, _fsync_dir, _space_for, _write_synced,
                    move_to_trash, upload_format, valid_id)

class UnknownSegmentation(LookupError):
    """A frame names a segmentation its volume does not have (answered 404)."""


MAPS_KEPT = 4  # label maps kept in memory for frames
MAX_TABLE_BYTES = 1 << 20  # a label table (names and colours)


class SegmentationStore:
    def __init__(self, data_dir: Path, *, max_voxels: int, ingest_timeout_s: float | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.max_voxels = max_voxels
        self.ingest_timeout_s = ingest_timeout_s
        self._maps: OrderedDict[tuple[str, str], Volume] = OrderedDict()
        self._lock = threading.Lock()

    def _root(self, volume_id: str) -> Path:
        if volume_id == DEMO_ID:
            return self.data_dir / ".demo" / "segmentations"
        return self.data_dir / volume_id / "segmentations"

    # --- queries (blocking: call from a thread) -------------------------------
    def list(self, volume_id: str) -> list[dict]:
        root = self._root(volume_id)
        out = []
        if root.is_dir():
            for d in root.iterdir():
                if valid_id(d.name):
                    meta = self._meta(volume_id, d.name)
                    if meta is not None:
                        out.append(meta)
        return sorted(out, key=lambda m: m.get("created") or 0)

    def get(self, volume_id: str, seg_id: str) -> dict | None:
        return self._meta(volume_id, seg_id) if valid_id(seg_id) else None

    def _meta(self, volume_id: str, seg_id: str) -> dict | None:
        try:
            return json.loads((self._root(volume_id) / seg_id / "meta.json").read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None

    def label_map(self, record: VolumeRecord, seg_id: str) -> Volume | None:
        """The label map of one of the volume's segmentations as a Volume (its table's colours in
        its header), or None when there is no such segmentation."""
        key = (record.id, seg_id)
        with self._lock:
            cached = self._maps.get(key)
        if cached is not None:
            if valid_id(seg_id) and (self._root(record.id) / seg_id / "meta.json").exists():  # one stat: not
                with self._lock:                                               # deleted by another replica
                    self._maps[key] = self._maps.pop(key, cached)  # most recently used last
                return cached
            with self._lock:
                self._maps.pop(key, None)
            return None
        meta = self.get(record.id, seg_id)
        if meta is None:
            return None
        try:
            data = np.load(self._root(record.id) / seg_id / "labels.npy", allow_pickle=False)
        except (OSError, ValueError):
            return None
        colours = {str(lab["value"]): lab["color"] for lab in meta.get("labels", [])}
        labels = on_grid_of(record.volume, data, meta.get("name", seg_id), {COLOURS_HEADER: json.dumps(colours)})
        with self._lock:
            self._maps[key] = labels
            while len(self._maps) > MAPS_KEPT:
                self._maps.popitem(last=False)
        return labels

    # --- changes (blocking) ---------------------------------------------------
    def add(self, record: VolumeRecord, upload: Path, filename: str, *, name: str | None = None,
            table: str | None = None) -> dict:
        """Validate the label file at `upload` (inside an upload work space, which the caller
        releases) against the volume and store it; its record.  Raises UploadError."""
        from ..io import load_volume  # the loaders pull in nibabel, pydicom, ...

        if record.volume is None:
            raise UploadError(409, f"volume {record.id!r} is not loaded")
        suffix, fmt_name = upload_format(filename, "label file")
        try:
            names = parse_label_table(table) if table else {}
        except SegmentationError as exc:
            raise UploadError(422, str(exc)) from None
        path = upload.with_name("labels" + suffix)
        os.replace(upload, path)
        try:
            with voxel_limit(self.max_voxels), time_limit(self.ingest_timeout_s), private({path.name}):
                labels = load_volume(path, workdir=upload.parent)
        except ReadTimeout as exc:
            raise UploadError(413, f"cannot read the {fmt_name} label file: {exc}") from None
        except VolumeError as exc:
            raise UploadError(400, f"cannot read the {fmt_name} label file: "
                                   f"{str(exc).replace(str(upload.parent) + os.sep, '')}") from None
        except MemoryError:
            raise UploadError(413, "the label file does not fit in memory") from None
        except Exception as exc:  # noqa: BLE001 - a broken file must give a 400, not a 500
            raise UploadError(400, f"cannot read the {fmt_name} label file ({type(exc).__name__})") from None
        if fmt_name == "nrrd":  # a 3D Slicer segmentation's names and colours, the sent table over them
            names = {**_nrrd_segments(path), **names}
        differs = grid_difference(labels, record.volume)
        if differs:
            raise UploadError(422, differs)
        try:
            data = check_labels(labels.data)
        except SegmentationError as exc:
            raise UploadError(422, str(exc)) from None
        seg_id = secrets.token_hex(6)
        described = " ".join(str(labels.header.get("description", "")).split())[:64]  # never the file's name
        meta = {"id": seg_id, "volume": record.id, "name": name or described or "segmentation",
                "format": fmt_name, "created": round(time.time(), 3), "shape": list(labels.shape),
                "labels": describe_labels(data, names)}
        self._write(record.id, seg_id, data, meta, upload.parent)
        return meta

    def _write(self, volume_id: str, seg_id: str, data: np.ndarray, meta: dict, ws: Path) -> None:
        out = ws / "segmentation"
        with _space_for("store the segmentation"):
            out.mkdir()
            with open(out / "labels.npy", "wb") as f:
                np.save(f, np.ascontiguousarray(data), allow_pickle=False)
                f.flush()
                os.fsync(f.fileno())
            _write_synced(out / "meta.json", json.dumps(meta, indent=1).encode())
            _fsync_dir(out)
            root = self._root(volume_id)
            if volume_id != DEMO_ID and not (self.data_dir / volume_id / "meta.json").exists():
                raise UploadError(404, f"volume {volume_id!r} was deleted meanwhile")
            root.mkdir(parents=True, exist_ok=True)
            os.rename(out, root / seg_id)
            _fsync_dir(root)

    def delete(self, volume_id: str, seg_id: str) -> bool:
        if not valid_id(seg_id):
            return False
        d = self._root(volume_id) / seg_id
        if not (d / "meta.json").exists() or not move_to_trash(self.data_dir, d, f"seg-{seg_id}"):
            return False
        with self._lock:
            self._maps.pop((volume_id, seg_id), None)
        return True

    def forget_volume(self, volume_id: str) -> None:
        """The volume is gone: its label maps leave memory (its directory took the files)."""
        with self._lock:
            for key in [k for k in self._maps if k[0] == volume_id]:
                del self._maps[key]


def _nrrd_segments(path: Path) -> dict[int, dict]:
    """The label table in a .nrrd label map's header (3D Slicer's SegmentN_ fields), or none."""
    try:
        import nrrd

        return slicer_segments(nrrd.read_header(str(path)))
    except Exception:  # noqa: BLE001 - the loader read the file: a header it cannot parse has no table
        return {}


def read_table(upload_file) -> str:
    """A label table sent beside the label file (a multipart field or file), as text; UploadError."""
    raw = upload_file if isinstance(upload_file, (str, bytes)) else upload_file.file.read(MAX_TABLE_BYTES + 1)
    if len(raw) > MAX_TABLE_BYTES:
        raise UploadError(413, f"the label table exceeds {MAX_TABLE_BYTES} bytes")
    try:
        return raw.decode("utf-8") if isinstance(raw, bytes) else raw
    except UnicodeDecodeError:
        raise UploadError(422, "the label table is not UTF-8 text") from None
