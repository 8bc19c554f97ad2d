"""The volume store: uploads validated, written atomically, reloaded at start-up.

Layout of the data directory::

    data_dir/<id>/volume.npy   the loaded volume's voxels (patient frame, physical units)
    data_dir/<id>/meta.json    id, name, created, format, geometry, `voxlight info` fields
    data_dir/.incoming/<ws>/   work space of an upload in progress (its zip is unpacked there
                               too); <ws>/.owner names the owning process and is locked by it
    data_dir/.idempotency/     which volume an upload's Idempotency-Key stored
    data_dir/.trash/           deleted volumes on their way out
    data_dir/.series/<key>.json   which volume holds a DICOM series (its Series Instance UID and
                               instances: voxlight.io.dicom.series_key), however it came;
                               alias-<id>.json: a DICOMweb id whose series was stored already
    data_dir/.illumination/<id>/  converged illumination states of a volume (voxlight/illumination_store.py,
                               written by the renderer); made here when the volume is first used and
                               removed with it, so a state written after a delete finds no folder

A volume directory appears only by `rename` of a complete, fsynced directory,
so after a crash a volume is either all there or not there at all; an
acknowledged upload (201) has been fsynced, directory entry included.

Several replicas may share one data directory (deploy/README.md states the
rules): `lookup()` sees the others' uploads, deletions and replacements (by
the identity of meta.json), voxels are read on a volume's first use rather
than at start-up, and when two replicas store the same id at once the first
complete directory wins.  A work space holds an flock on its `.owner` file
while its process lives, so a crashed upload's files (a patient's unpacked
DICOM series) are removed at the next start-up or upload on that machine,
while another replica's upload in progress is left alone; a work space of
another machine (or without an owner file) goes once idle for
STALE_WORKSPACE_S.

An upload with an `Idempotency-Key` records which volume the key stored
before that volume's directory appears, so a retry (after a crash between
the rename and the 201, or a lost answer) gets the first upload's record
instead of a second copy.

A series fetched over DICOMweb (service/dicomweb/) is served from memory as
soon as it is complete and written to disk just after (`add_fetched`, then
`persist_fetched`): it is a copy of what the PACS holds, so the viewer does not
wait for the fsync.

Nothing here logs names: file names and DICOM tags may identify a patient.
"""

from __future__ import annotations

import errno
import fcntl
import hashlib
import json
import logging
import os
import re
import secrets
import shutil
import socket
import threading
import time
import zipfile
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Callable

import numpy as np

from ..illumination_store import FINGERPRINT, STORE_DIR, remove_volume_states, volume_fingerprint
from ..io import formats
from ..shared_array import shared_file
from ..volume import Volume, VolumeError

log = logging.getLogger("voxlight.service.store")

DEMO_ID = "demo"
ID_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
_ID_RE = re.compile(ID_PATTERN)

MAX_ZIP_MEMBERS = 20000  # the loader itself refuses unsafe paths and links
# An upload work space untouched this long belongs to an upload that died (a live
# upload writes its file or output continuously); only such ones are swept at start-up.
STALE_WORKSPACE_S = 3600.0
OWNER_FILE = ".owner"
IDEMPOTENCY_TTL_S = 24 * 3600.0  # how long a retry with the same Idempotency-Key gets the first upload
NO_SPACE = (errno.ENOSPC, errno.EDQUOT)


SERIES_DIR = ".series"
UPLOADED_SERIES_PREFIX = "se-"  # an uploaded DICOM series' id: derived from its series key


class AlreadyStored(Exception):
    """An upload of a DICOM series that is stored already (the same Series Instance UID and
    instances, uploaded or fetched over DICOMweb): `record` is that volume."""

    def __init__(self, record: "VolumeRecord") -> None:
        super().__init__(record.id)
        self.record = record


class UploadError(Exception):
    """A rejected upload; `status` is the HTTP status to answer."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail


def upload_format(filename: str, what: str = "file") -> tuple[str, str]:
    """(suffix, format: a loader's name or "zip") of an uploaded `what` named `filename`; UploadError
    415 for a type no loader reads alone (one that needs its companion files, say, in one .zip)."""
    suffix = formats.suffix_of(filename)
    fmt = formats.format_of(filename)
    if fmt is not None and fmt.companions:
        raise UploadError(415, f"{fmt.companions}: upload them together in one .zip")
    if suffix not in formats.single_file_suffixes():
        raise UploadError(415, f"unsupported {what} type {suffix or '(no extension)'!r}; accepted: "
                               f"{formats.summary()}")
    return suffix, (fmt.name if fmt is not None else "zip")


def move_to_trash(data_dir: Path, d: Path, name: str) -> bool:
    """Take the folder `d` out of the store by one rename into data_dir/.trash/ (as `name` and a
    random tail: the delete marker every replica sees) and remove it there; False when it was gone
    already (another replica deleted it at the same moment)."""
    trash = data_dir / ".trash"
    trash.mkdir(exist_ok=True)
    moved = trash / f"{name}-{secrets.token_hex(4)}"
    try:
        os.rename(d, moved)
    except FileNotFoundError:
        return False
    _fsync_dir(d.parent)
    shutil.rmtree(moved, ignore_errors=True)
    return True


@dataclass(frozen=True, eq=False)
class VolumeRecord:
    id: str
    volume: Volume | None
    """None until first used (`lookup` reads the voxels); the demo's is always there."""
    meta: dict
    stamp: tuple | None = None
    """Identity of the stored meta.json (a replacement by another replica changes it)."""
    removed: threading.Event = field(default_factory=threading.Event, compare=False, repr=False)
    """Set once the volume is deleted or replaced: its frames, streams and sockets end."""

    def describe(self) -> dict:
        return {"id": self.id, "state": "ready", **{k: v for k, v in self.meta.items() if k != "geometry"}}


@contextmanager
def _space_for(what: str):
    """A full data directory (or quota) is the service's 507, not a 500: the upload is refused whole."""
    try:
        yield
    except OSError as exc:
        if exc.errno not in NO_SPACE:
            raise
        raise UploadError(507, f"the service's data directory is full: there is no space to {what}; nothing "
                               f"was stored (retry once the operator has freed space)") from None


def valid_id(volume_id: str) -> bool:
    return bool(_ID_RE.match(volume_id))


def _free_bytes(path: Path) -> int:
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def _need_space(path: Path, nbytes: int) -> None:
    """ENOSPC now rather than after writing most of `nbytes` (others may take space meanwhile: the
    writes are checked too)."""
    if _free_bytes(path) < nbytes:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _stamp(d: Path) -> tuple | None:
    """Identity of a stored volume directory's meta.json, None when there is none."""
    try:
        st = os.stat(d / "meta.json")
    except OSError:
        return None
    return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


def _newest_mtime(path: Path) -> float:
    newest = path.lstat().st_mtime
    for root, dirs, files in os.walk(path):
        for n in dirs + files:
            try:
                newest = max(newest, os.lstat(os.path.join(root, n)).st_mtime)
            except OSError:
                pass
    return newest


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


class VolumeStore:
    def __init__(self, data_dir: Path, *, max_voxels: int, max_extracted_bytes: int,
                 on_removed: Callable[[str], None] | None = None, ingest_timeout_s: float | None = None) -> None:
        self.data_dir = Path(data_dir)
        self.ingest_timeout_s = ingest_timeout_s
        self.max_voxels = max_voxels
        self.max_extracted_bytes = max_extracted_bytes
        self.on_removed = on_removed
        """Called with the id of a volume deleted or replaced (here or by another replica)."""
        self._records: dict[str, VolumeRecord] = {}
        self._unpersisted: set[str] = set()  # DICOMweb series served before they are on disk
        self._lock = threading.Lock()
        self._owned: dict[Path, int] = {}  # this process's work spaces -> their locked .owner file

    # --- start-up ---------------------------------------------------------
    def load_all(self) -> int:
        """Know every complete volume directory (voxels are read on first use); returns how many."""
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._sweep()
        n = 0
        for d in sorted(self.data_dir.iterdir()):
            if not d.is_dir() or d.name.startswith(".") or not valid_id(d.name):
                continue
            try:
                rec = self._read_meta(d)
            except Exception as exc:  # noqa: BLE001 - one bad directory must not stop the service
                log.error("skipping stored volume %s: %s", d.name, type(exc).__name__)
                continue
            with self._lock:
                self._records[rec.id] = rec
            n += 1
        log.info("found %d stored volume(s)", n)
        return n

    def _sweep(self) -> None:
        """Remove what dead uploads and deletions left (not another replica's live upload)."""
        shutil.rmtree(self.data_dir / ".trash", ignore_errors=True)  # only ever removed
        self._sweep_incoming()
        self._sweep_states()
        series = self.data_dir / SERIES_DIR
        if series.is_dir():  # entries whose volume is gone
            for entry in series.glob("*.json"):
                try:
                    vid = json.loads(entry.read_text(encoding="utf-8")).get("id", "")
                    if not valid_id(str(vid)) or _stamp(self.data_dir / str(vid)) is None:
                        entry.unlink()
                except (OSError, ValueError):
                    pass
        keys = self.data_dir / ".idempotency"
        if keys.is_dir():
            cutoff = time.time() - IDEMPOTENCY_TTL_S
            for marker in keys.iterdir():
                try:
                    if marker.lstat().st_mtime < cutoff:
                        marker.unlink()
                except OSError:
                    pass

    def _sweep_states(self) -> None:
        """Remove the illumination states of volumes that are gone (deleted while a replica was
        writing one of their states)."""
        states = self.data_dir / STORE_DIR
        if not states.is_dir():
            return
        for d in states.iterdir():
            if d.name != DEMO_ID and _stamp(self.data_dir / d.name) is None:
                shutil.rmtree(d, ignore_errors=True)

    def _sweep_incoming(self) -> None:
        incoming = self.data_dir / ".incoming"
        if not incoming.is_dir():
            return
        for ws in incoming.iterdir():
            try:
                if self._abandoned(ws):
                    shutil.rmtree(ws, ignore_errors=True)
            except OSError:
                pass

    def _abandoned(self, ws: Path) -> bool:
        """Whether a work space's process has died: on this machine its owner lock is free;
        of another machine, or without an owner file, untouched for STALE_WORKSPACE_S."""
        with self._lock:
            if ws in self._owned:
                return False
        marker = ws / OWNER_FILE
        try:
            _pid, host = marker.read_text(encoding="ascii").split()
        except (OSError, ValueError):
            host = None
        if host == socket.gethostname():
            try:
                fd = os.open(marker, os.O_RDONLY)
            except OSError:
                return False
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True  # nobody holds it: its process is gone
            except OSError:
                return False  # a live process holds it
            finally:
                os.close(fd)
        return _newest_mtime(ws) < time.time() - STALE_WORKSPACE_S

    def _read_meta(self, d: Path) -> VolumeRecord:
        stamp = _stamp(d)
        meta = json.loads((d / "meta.json").read_text(encoding="utf-8"))
        return VolumeRecord(d.name, None, meta, stamp)

    def _read_volume(self, d: Path, rec: VolumeRecord) -> VolumeRecord:
        data = shared_file(d / "volume.npy")  # mapped: its pages are read as the render process uses them
        g = rec.meta["geometry"]
        vol = Volume(data=data, spacing=tuple(g["spacing"]), modality=g["modality"],
                     direction=np.asarray(g["direction"], float), origin=tuple(g["origin"]),
                     source_orientation=g["source_orientation"], name=rec.meta.get("name", d.name),
                     header=rec.meta.get("header", {}), corrected=rec.meta.get("corrected", {}))
        if "range" in rec.meta:  # computed when it was stored: not a pass over every voxel again
            object.__setattr__(vol, "_range", tuple(float(v) for v in rec.meta["range"]))
        if "fingerprint" in g:
            object.__setattr__(vol, FINGERPRINT, g["fingerprint"])
        self._allow_states(rec.id)
        return VolumeRecord(rec.id, vol, rec.meta, rec.stamp, rec.removed)

    def _allow_states(self, volume_id: str) -> None:
        """The folder the renderer stores the volume's illumination states in (it never makes one:
        a volume deleted meanwhile gets none)."""
        try:
            (self.data_dir / STORE_DIR / volume_id).mkdir(parents=True, exist_ok=True)
        except OSError:
            pass  # a full disk: its states are computed, not stored

    def add_demo(self, volume: Volume) -> None:
        meta = {"name": "demo", "format": "generated", "source": "demo", "created": None,
                **volume.info()}
        with self._lock:
            self._records[DEMO_ID] = VolumeRecord(DEMO_ID, volume, meta)
        self._allow_states(DEMO_ID)

    # --- queries ----------------------------------------------------------
    def get(self, volume_id: str) -> VolumeRecord | None:
        """The record in memory (no disk access)."""
        with self._lock:
            return self._records.get(volume_id)

    def lookup(self, volume_id: str) -> VolumeRecord | None:
        """Like get(), but sees the data directory and reads the voxels (blocking: call from a thread).

        Replicas that share one data directory (see deploy/) learn of each
        other's uploads, deletions and replacements here; a volume deleted or
        replaced elsewhere is handed to `on_removed` (its GPU copies go).
        """
        rec = self.get(volume_id)
        if volume_id == DEMO_ID or not valid_id(volume_id):
            return rec
        if rec is not None and volume_id in self._unpersisted:
            return rec  # a fetched series not written yet: this replica serves it from memory
        d = self.data_dir / volume_id
        stamp = _stamp(d)
        if rec is not None and rec.stamp != stamp:
            self._forget(rec)  # deleted or replaced by another replica
            rec = None
        if stamp is None:
            return None
        if rec is not None and rec.volume is not None:
            return rec
        try:
            rec = self._read_volume(d, rec if rec is not None else self._read_meta(d))
        except Exception as exc:  # noqa: BLE001 - vanished meanwhile, or damaged: treat as absent
            if _stamp(d) is not None:
                log.error("stored volume %s cannot be read: %s", volume_id, type(exc).__name__)
            return None
        if rec.stamp != stamp:
            return None  # replaced while being read: the next lookup reads the new one
        with self._lock:
            cur = self._records.get(volume_id)
            if cur is not None and cur.stamp == rec.stamp and cur.volume is not None:
                return cur  # another thread read it first
            self._records[volume_id] = rec
        return rec

    def still_there(self, rec: VolumeRecord) -> bool:
        """Whether a volume in use is still the one stored (blocking: one stat).  The streams and sockets
        of every replica ask between frames, so a deletion or replacement by any replica sharing the
        data directory (its directory renamed away: the store's marker) ends them within a frame."""
        if rec.removed.is_set():
            return False
        if rec.stamp is None or rec.id in self._unpersisted:  # the demo; a fetched series not written yet
            return True
        if _stamp(self.data_dir / rec.id) == rec.stamp:
            return True
        self._forget(rec)  # its frames fail with VolumeGone, its GPU state goes
        return False

    def _forget(self, rec: VolumeRecord) -> None:
        with self._lock:
            if self._records.get(rec.id) is not rec:
                return  # replaced meanwhile (a fetched series written to disk): not a deletion
            del self._records[rec.id]
        rec.removed.set()
        if self.on_removed is not None:
            self.on_removed(rec.id)

    def refresh(self) -> None:
        """Pick up volumes added, removed or replaced by other replicas (blocking; reads no voxels)."""
        try:
            names = {d.name for d in self.data_dir.iterdir() if valid_id(d.name) and d.name != DEMO_ID}
        except OSError:
            return
        with self._lock:
            known = dict(self._records)
        for vid, rec in list(known.items()):
            if vid != DEMO_ID and vid not in self._unpersisted and rec.stamp != _stamp(self.data_dir / vid):
                self._forget(rec)
                del known[vid]
        for vid in names - known.keys():
            try:
                rec = self._read_meta(self.data_dir / vid)
            except Exception:  # noqa: BLE001 - half-visible or damaged: treat as absent
                continue
            if rec.stamp is not None:
                with self._lock:
                    self._records.setdefault(vid, rec)

    def list(self) -> list[VolumeRecord]:
        with self._lock:
            recs = list(self._records.values())
        return sorted(recs, key=lambda r: (r.id != DEMO_ID, r.meta.get("created") or 0))

    # --- uploads (blocking: call from a worker thread) ------------------------
    def workspace(self) -> Path:
        """A new work space owned by this process (release it with `release_workspace`);
        what crashed uploads on this machine left is removed first."""
        self._sweep_incoming()
        ws = self.data_dir / ".incoming" / secrets.token_hex(8)
        with _space_for("receive an upload"):
            ws.mkdir(parents=True)
            try:
                fd = os.open(ws / OWNER_FILE, os.O_CREAT | os.O_WRONLY, 0o600)
                with self._lock:
                    self._owned[ws] = fd
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                os.write(fd, f"{os.getpid()} {socket.gethostname()}\n".encode("ascii"))
            except OSError:
                self.release_workspace(ws)
                raise
        return ws

    def receive(self, file, ws: Path) -> tuple[Path, str]:
        """An upload's file object copied into the work space `ws` (blocking): its path and SHA-256."""
        target = ws / "upload.bin"
        digest = hashlib.sha256()
        file.seek(0)
        with _space_for("receive the upload"), open(target, "wb") as out:
            while chunk := file.read(1 << 20):
                out.write(chunk)
                digest.update(chunk)
        return target, digest.hexdigest()

    def release_workspace(self, ws: Path) -> None:
        shutil.rmtree(ws, ignore_errors=True)
        with self._lock:
            fd = self._owned.pop(ws, None)
        if fd is not None:
            os.close(fd)

    def ingest(self, upload: Path, filename: str, name: str | None = None, *,
               idempotency_key: str | None = None, content_sha256: str | None = None) -> VolumeRecord:
        """Validate the uploaded file at `upload` and store it; raises UploadError.

        `upload` lies inside a `workspace()` directory, which this removes.  With an
        `idempotency_key` that an earlier upload of the same file (`content_sha256`, computed
        when not given) already stored, that upload's record is returned instead.
        """
        ws = upload.parent
        try:
            if idempotency_key is None:
                return self._ingest(ws, upload, filename, name)
            if content_sha256 is None:
                content_sha256 = _sha256_file(upload)
            with self._key_lock(idempotency_key):  # a concurrent retry, on any replica, waits for the first
                first = self._idempotent(idempotency_key, content_sha256)
                if first is not None:
                    return first
                return self._ingest(ws, upload, filename, name, (idempotency_key, content_sha256))
        finally:
            self.release_workspace(ws)

    @contextmanager
    def _key_lock(self, key: str):
        """One upload with this Idempotency-Key at a time, in this process and every replica sharing the
        data directory: an flock on .idempotency/<key hash>.lock (flock holds between open files, so
        between threads as well as processes)."""
        path = self._idempotency_marker(key).with_suffix(".lock")
        with _space_for("receive an upload"):
            path.parent.mkdir(exist_ok=True)
            fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # and with it the lock

    def _idempotency_marker(self, key: str) -> Path:
        return self.data_dir / ".idempotency" / (hashlib.sha256(key.encode()).hexdigest() + ".json")

    def _idempotent(self, key: str, content_sha256: str) -> VolumeRecord | None:
        """The volume an earlier upload with this key stored (None: none, or it is gone)."""
        marker = self._idempotency_marker(key)
        try:
            if marker.stat().st_mtime < time.time() - IDEMPOTENCY_TTL_S:
                return None
            first = json.loads(marker.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        rec = self.lookup(first.get("id", "")) if valid_id(str(first.get("id", ""))) else None
        if rec is None:
            return None  # deleted since, or the first upload died before its rename
        if first.get("sha256") != content_sha256:
            raise UploadError(422, "this Idempotency-Key was used for a different file; send a new key "
                                   "for a new upload")
        log.info("upload retried with its Idempotency-Key: answered with volume %s", rec.id)
        return rec

    def _ingest(self, ws: Path, upload: Path, filename: str, name: str | None,
                idempotency: tuple[str, str] | None = None) -> VolumeRecord:
        from ..io import load_volume  # import here: the loaders pull in nibabel, pydicom, ...

        suffix, fmt_name = upload_format(filename)
        # Under the uploader's own file name: the loader guesses the modality from it too
        # ("MR.nii.gz"), and its messages then name the file the uploader sent.
        path = ws / _upload_name(filename, suffix)
        upload.rename(path)
        if fmt_name == "zip":
            fmt_name = self._check_zip(path)
        from ..io._common import ReadTimeout, private, time_limit

        try:
            with time_limit(self.ingest_timeout_s), private({path.name}):  # no member names, no values
                volume = load_volume(path, workdir=ws)
        except ReadTimeout as exc:
            raise UploadError(413, f"cannot read the {fmt_name} volume: {exc}") from None
        except VolumeError as exc:
            raise UploadError(400, _scrub(f"cannot read the {fmt_name} volume: {exc}", ws)) from None
        except MemoryError:
            raise UploadError(413, "the volume does not fit in memory") from None
        except Exception as exc:  # noqa: BLE001 - a broken file must give a 400, not a 500
            raise UploadError(400, f"cannot read the {fmt_name} volume ({type(exc).__name__})") from None
        nvox = int(volume.data.size)
        if nvox > self.max_voxels:
            raise UploadError(413, f"volume has {nvox} voxels {list(volume.shape)}; "
                                   f"the limit is {self.max_voxels}")
        # The listed name: the client's, else the header's label -- never the file name,
        # which may identify a patient ("Doe^Jane_12345.zip").
        key = volume.header.get("series_key")
        if key:  # a DICOM series: one volume however often and however it comes
            same = self.stored_series(key)
            if same is not None:
                raise AlreadyStored(same)
            return self._persist(ws, volume, fmt_name, name or volume.label(), idempotency=idempotency,
                                 volume_id=UPLOADED_SERIES_PREFIX + key[:40])
        return self._persist(ws, volume, fmt_name, name or volume.label(), idempotency=idempotency)

    def stored_series(self, key: str) -> VolumeRecord | None:
        """The stored volume of the DICOM series with this key (voxlight.io.dicom.series_key), if any
        (blocking: reads the data directory)."""
        try:
            vid = str(json.loads(self._series_entry(key).read_text(encoding="utf-8")).get("id", ""))
        except (OSError, ValueError):
            return None
        rec = self.lookup(vid) if valid_id(vid) else None
        if rec is None or rec.meta.get("header", {}).get("series_key") != key:
            return None  # deleted, or replaced by another series
        return rec

    def _series_entry(self, key: str) -> Path:
        return self.data_dir / SERIES_DIR / f"{key[:40]}.json"

    def _index_series(self, rec: VolumeRecord) -> None:
        """Record which volume holds its DICOM series (after the volume is stored; an entry whose
        volume is gone is ignored, and removed at start-up)."""
        key = rec.meta.get("header", {}).get("series_key")
        if key:
            self._write_entry(self._series_entry(key), rec.id)

    def add_alias(self, volume_id: str, target: str) -> None:
        """`volume_id` (a DICOMweb series' id) names volume `target`, which held the series already."""
        self._write_entry(self.data_dir / SERIES_DIR / f"alias-{volume_id}.json", target)

    def _alias_target(self, volume_id: str) -> str | None:
        """The id `volume_id` names by `add_alias` (stored or not), or None (blocking)."""
        if not valid_id(volume_id):
            return None
        try:
            target = str(json.loads((self.data_dir / SERIES_DIR / f"alias-{volume_id}.json")
                                    .read_text(encoding="utf-8")).get("id", ""))
        except (OSError, ValueError):
            return None
        return target if valid_id(target) else None

    def alias(self, volume_id: str) -> VolumeRecord | None:
        """The volume `volume_id` names by `add_alias`, if it is still stored (blocking)."""
        target = self._alias_target(volume_id)
        return self.lookup(target) if target else None

    def stored(self, volume_id: str) -> VolumeRecord | None:
        """The volume stored under `volume_id`, or the one it names as an alias (blocking: reads the voxels)."""
        return self.lookup(volume_id) or self.alias(volume_id)

    def stored_id(self, volume_id: str) -> str | None:
        """The id `volume_id` is stored under: itself, or the volume its alias names; None when neither
        is stored (blocking: a file read and a stat or two, no voxels)."""
        if volume_id in self._unpersisted or (valid_id(volume_id) and _stamp(self.data_dir / volume_id)):
            return volume_id
        target = self._alias_target(volume_id)
        return target if target and _stamp(self.data_dir / target) is not None else None

    def _write_entry(self, entry: Path, volume_id: str) -> None:
        tmp = entry.with_suffix(f".{secrets.token_hex(4)}.tmp")
        try:
            entry.parent.mkdir(exist_ok=True)
            _write_synced(tmp, json.dumps({"id": volume_id}).encode())
            os.rename(tmp, entry)
        except OSError as exc:  # without it the series is stored again (or fetched again): no loss
            log.warning("cannot record the series of volume %s (%s)", volume_id, exc.strerror)
        finally:
            tmp.unlink(missing_ok=True)

    def add_fetched(self, volume_id: str, volume: Volume, *, name: str, dicomweb: dict) -> VolumeRecord:
        """Serve a series fetched over DICOMweb under its derived id at once; `persist_fetched` then
        writes it to disk (blocking).  Until then it lives in this replica's memory only: it is a
        copy of what the PACS holds, so a crash loses nothing that cannot be fetched again."""
        meta = self._meta(volume, "dicomweb", name, source="dicomweb", extra={"dicomweb": dicomweb})
        rec = VolumeRecord(volume_id, volume, meta)
        with self._lock:
            self._records[volume_id] = rec
            self._unpersisted.add(volume_id)
        self._allow_states(volume_id)
        return rec

    def persist_fetched(self, rec: VolumeRecord) -> None:
        """Write a record of `add_fetched` to the data directory (where other replicas see it)."""
        ws = self.workspace()
        try:
            self._write_dir(ws, rec.id, rec.volume, rec.meta)  # or another replica's copy won: the same series
        except OSError as exc:  # kept in memory (still unpersisted) until a restart
            log.error("cannot store volume %s (%s); it is served from memory", rec.id, exc.strerror)
            return
        finally:
            self.release_workspace(ws)
        stamp = _stamp(self.data_dir / rec.id)
        with self._lock:
            self._unpersisted.discard(rec.id)
            current = self._records.get(rec.id) is rec
            if current:
                self._records[rec.id] = VolumeRecord(rec.id, rec.volume, rec.meta, stamp)
        if not current:  # deleted while it was being written
            self._remove_dir(rec.id)
            return
        self._index_series(rec)
        log.info("stored volume %s (dicomweb, %d voxels)", rec.id, rec.volume.data.size)

    def save(self, volume: Volume, *, fmt: str, name: str, source: str,
             volume_id: str | None = None) -> VolumeRecord:
        """Store a volume that did not come as an upload file (blocking).

        With `volume_id` given (an id derived from where the volume came from),
        several replicas may store it at once: the first complete one wins and
        the others answer with it.
        """
        ws = self.workspace()
        try:
            return self._persist(ws, volume, fmt, name, source=source, volume_id=volume_id)
        finally:
            self.release_workspace(ws)

    def _check_zip(self, upload: Path) -> str:
        """Size checks before anything is unpacked (the loader unpacks); returns the format."""
        if not zipfile.is_zipfile(upload):
            raise UploadError(400, "the .zip upload is not a valid zip archive")
        try:
            with zipfile.ZipFile(upload) as zf:
                members = [m for m in zf.infolist() if not m.is_dir()]
        except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError) as exc:
            raise UploadError(400, f"cannot read the zip ({type(exc).__name__})") from None
        if not members:
            raise UploadError(400, "the zip holds no files")
        if len(members) > MAX_ZIP_MEMBERS:
            raise UploadError(413, f"zip holds {len(members)} files; the limit is {MAX_ZIP_MEMBERS}")
        total = sum(m.file_size for m in members)
        if total > self.max_extracted_bytes:
            raise UploadError(413, f"zip expands to {total} bytes; the limit is {self.max_extracted_bytes}")
        found = [formats.format_of(m.filename) for m in members
                 if not PurePosixPath(m.filename).name.startswith(".")]
        kinds = {f.name for f in found if f is not None and f.primary}
        if "raw+json" in kinds and len(kinds) > 1:
            kinds.discard("raw+json")  # a metadata .json beside a real volume file
        return kinds.pop() if len(kinds) == 1 else "dicom" if not kinds else "zip"

    def _meta(self, volume: Volume, fmt: str, name: str, *, source: str, extra: dict | None = None) -> dict:
        return {
            "name": name,
            "format": fmt,
            "source": source,
            "created": round(time.time(), 3),
            **(extra or {}),
            **volume.info(),
            "geometry": {
                "spacing": [float(s) for s in volume.spacing],
                "modality": volume.modality,
                "direction": np.asarray(volume.direction, float).tolist(),
                "origin": [float(o) for o in volume.origin],
                "source_orientation": volume.source_orientation,
            },
        }

    def _persist(self, ws: Path, volume: Volume, fmt: str, name: str, *, source: str = "upload",
                 volume_id: str | None = None, idempotency: tuple[str, str] | None = None) -> VolumeRecord:
        if volume_id is None:
            volume_id = secrets.token_hex(8)
        elif not valid_id(volume_id) or volume_id == DEMO_ID:
            raise ValueError(f"invalid volume id {volume_id!r}")
        meta = self._meta(volume, fmt, name, source=source)
        marker = None
        try:
            with _space_for("store the volume"):
                if idempotency is not None:  # before the volume appears: a crash after its rename keeps the key
                    keys = self.data_dir / ".idempotency"
                    keys.mkdir(exist_ok=True)
                    marker = self._idempotency_marker(idempotency[0])
                    tmp = marker.with_suffix(f".{secrets.token_hex(4)}.tmp")
                    try:
                        _write_synced(tmp, json.dumps({"id": volume_id, "sha256": idempotency[1]}).encode())
                        os.rename(tmp, marker)
                    finally:
                        tmp.unlink(missing_ok=True)
                    _fsync_dir(keys)
                stored = self._write_dir(ws, volume_id, volume, meta)
        except UploadError:
            if marker is not None:
                marker.unlink(missing_ok=True)  # it names a volume that never appeared
            raise
        if not stored:
            rec = self.lookup(volume_id)
            if rec is None:
                raise UploadError(503, f"volume {volume_id!r} is being replaced; retry") from None
            return rec
        volume = _mapped(volume, self.data_dir / volume_id / "volume.npy")
        rec = VolumeRecord(volume_id, volume, meta, _stamp(self.data_dir / volume_id))
        with self._lock:
            self._records[volume_id] = rec
        self._allow_states(volume_id)
        self._index_series(rec)
        log.info("stored volume %s (%s, %d voxels)", volume_id, fmt, volume.data.size)
        return rec

    def _write_dir(self, ws: Path, volume_id: str, volume: Volume, meta: dict) -> bool:
        """data_dir/<id>/ by rename of a complete, fsynced directory; False when another replica
        stored this id first (its directory appeared complete, by rename, so it is the volume)."""
        # What its stored illumination is valid for, hashed here (the volume keeps it, and an upload
        # reaches the render process with it) rather than on the render thread at its first lit frame
        # (0.5 s for 512x512x1100 int16); a fetched series is served before it is written.
        meta["geometry"]["fingerprint"] = volume_fingerprint(volume)
        out = ws / "out"
        out.mkdir()
        data = np.ascontiguousarray(volume.data)
        _need_space(out, data.nbytes)
        with open(out / "volume.npy", "wb") as f:
            try:
                np.save(f, data, allow_pickle=False)
            except OSError as exc:  # numpy says a short write as "N requested and M written", no errno
                if exc.errno is None and _free_bytes(out) < data.nbytes:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)) from None
                raise
            f.flush()
            os.fsync(f.fileno())
        _write_synced(out / "meta.json", json.dumps(meta, indent=1).encode())
        _fsync_dir(out)
        try:
            os.rename(out, self.data_dir / volume_id)
        except OSError as exc:
            if exc.errno not in (errno.EEXIST, errno.ENOTEMPTY):
                raise
            log.info("volume %s was stored by another replica meanwhile", volume_id)
            return False
        _fsync_dir(self.data_dir)
        return True

    def delete(self, volume_id: str) -> bool:
        """Remove from memory and disk; False if unknown. The demo cannot be deleted.

        The volume may have been stored by another replica and never used here.
        """
        if volume_id == DEMO_ID or not valid_id(volume_id):
            return False
        found = self._remove_dir(volume_id)
        remove_volume_states(self.data_dir, volume_id)  # its illumination states go with it
        with self._lock:
            self._unpersisted.discard(volume_id)
        rec = self.get(volume_id)
        if rec is not None:
            self._forget(rec)
            found = True
        if found:
            log.info("deleted volume %s", volume_id)
        return found

    def _remove_dir(self, volume_id: str) -> bool:
        d = self.data_dir / volume_id
        return d.is_dir() and move_to_trash(self.data_dir, d, volume_id)


def _mapped(volume: Volume, path: Path) -> Volume:
    """`volume` around its voxels as just stored in `path`, mapped (voxlight.shared_array.shared_file):
    the service keeps no heap copy, and the volume reaches the render process as a reference, not
    through its pipe (512x512x1100 int16: 2.6 s).  What was computed of the voxels (their range,
    the fingerprint) goes with it."""
    try:
        data = shared_file(path)
    except OSError as exc:  # removed meanwhile (a delete on another replica): serve the copy in hand
        log.warning("stored volume %s cannot be mapped (%s)", path.parent.name, exc.strerror)
        return volume
    mapped = replace(volume, data=data)
    for name, value in volume.__dict__.items():
        if name.startswith("_"):
            object.__setattr__(mapped, name, value)
    return mapped


def _upload_name(filename: str, suffix: str) -> str:
    """The uploaded file's own name (no folders, at most 200 characters), or upload<suffix>."""
    base = PurePosixPath(str(filename).replace("\\", "/")).name.replace("\x00", "")
    if base.startswith(".") or not base.lower().endswith(suffix) or len(base) > 200:
        return f"upload{suffix}"
    return base


def _scrub(text: str, workspace: Path) -> str:
    """A message about an uploaded file, without the server's paths (a library may name the
    file by its full path)."""
    return text.replace(str(workspace.resolve()) + os.sep, "").replace(str(workspace) + os.sep, "")


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()
