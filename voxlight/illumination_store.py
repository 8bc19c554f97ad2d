"""Converged illumination parts on disk, shared by every replica of a data directory.

An illumination part (the LAO atlas, a shadow volume, a scattering atlas) is
view-independent and costly (seconds to converge on a GPU, a minute on
llvmpipe), so once it has converged its texels are written here, and a
renderer that misses the part in its GPU cache (after a restart, or when
the router hands it a dead replica's volume) reads them back before it
computes anything.

Layout (inside the service's data directory, `STORE_DIR`)::

    .illumination/<volume id>/<digest>.npz   one converged part: its texels, zlib-compressed,
                                             and a JSON header (what it is, for which volume)

`<digest>` is a hash of the part's typed key (voxlight/cache_keys.py) with the
volume's in-process identity replaced by a fingerprint of its voxels and
geometry (`volume_fingerprint`), so a state is never installed for another
volume stored under the same id, nor for other parameters.  Files appear by
`rename` of a complete, fsynced temporary file (the store's atomic-write
rule): a reader sees a whole file or none.  A file that cannot be read, or
whose header does not match what the reader expects, is ignored and removed
(the part is then computed as if nothing were stored).  The directory is
kept under a byte budget by removing the least recently used files (a read
touches its file's mtime).  A part is written only into its volume's folder
if that exists: service/store.py makes it when the volume is first used and
removes it with the volume, so a part converged just before a delete (on any
replica) is not written after it.

Plain Python and numpy: no GL (gpu/illumination/persist.py reads the
textures out and installs them).
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import os
import queue
import re
import secrets
import shutil
import threading
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

log = logging.getLogger("voxlight.illumination_store")

STORE_DIR = ".illumination"
"""The folder of the data directory that holds the stored parts."""
FORMAT = 1
"""Bumped when what a file holds changes meaning: files of another format are ignored."""
SUFFIX = ".npz"
STALE_TMP_S = 600.0  # a temporary file this old belongs to a writer that died
WRITE_QUEUE = 8  # parts waiting for the writer thread; beyond that a part is not written (it is recomputed)
_SAFE_DIR = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


FINGERPRINT = "_fingerprint"
"""The attribute a volume keeps its fingerprint in once computed (it pickles with the volume, so the
render process gets the one the service computed at ingest, off the frame path)."""
LEVEL_OF = "_level_of"
"""(source volume, strides) of a level of detail (gpu/levels.py): its fingerprint follows from the
source's, as its voxels do, so no level is hashed on the render thread."""


def volume_fingerprint(volume) -> str:
    """A hash of a volume's voxels and geometry: what a stored part is valid for.  Hashing every
    voxel takes 0.5 s for a 512x512x1100 int16 CT on these cores, so it is computed once per
    volume (the service does it when a volume is stored or fetched) and kept on it."""
    known = volume.__dict__.get(FINGERPRINT)
    if known is not None:
        return known
    h = hashlib.blake2b(digest_size=16)
    level_of = volume.__dict__.get(LEVEL_OF)
    h.update(repr((tuple(volume.data.shape), volume.data.dtype.str, tuple(float(s) for s in volume.spacing),
                   tuple(float(o) for o in volume.origin),
                   np.asarray(volume.direction, float).round(9).tolist())).encode())
    if level_of is not None:
        source, strides = level_of
        h.update(repr(("level", volume_fingerprint(source), tuple(int(s) for s in strides))).encode())
    else:
        h.update(memoryview(np.ascontiguousarray(volume.data)).cast("B"))
    known = h.hexdigest()
    object.__setattr__(volume, FINGERPRINT, known)
    return known


def stable_key(key, volume_token: str):
    """`key` (a frozen cache key or a BakedKey, the keys inside it included) with its `volume`
    field replaced by `volume_token`: the in-process key names the volume by an object id, which
    a restarted process does not share."""
    def stable(value):
        if hasattr(value, "__dataclass_fields__") and hasattr(value, "volume"):
            return stable_key(value, volume_token)
        if isinstance(value, tuple):
            return tuple(stable(v) for v in value)
        return value

    changes = {"volume": volume_token}
    for f in fields(key):
        if f.name != "volume":
            changes[f.name] = stable(getattr(key, f.name))
    return replace(key, **changes)


@dataclass(frozen=True)
class StoredPart:
    """What a file holds: its header (`meta`) and its named arrays."""

    meta: dict
    arrays: dict[str, np.ndarray]


class IlluminationStore:
    """The stored parts under `root` (data_dir/.illumination), at most `budget_bytes` on disk.

    `save()` hands a part to a writer thread (compression and the fsync happen off the
    render thread); `load()` reads one back, or None."""

    def __init__(self, root: Path | str, budget_bytes: int) -> None:
        self.root = Path(root)
        self.budget_bytes = int(budget_bytes)
        self.counts = {"read": 0, "written": 0, "ignored": 0, "evicted": 0, "dropped": 0}
        self._queue: queue.Queue = queue.Queue(WRITE_QUEUE)
        self._writer: threading.Thread | None = None

    # --- names --------------------------------------------------------------
    def path(self, volume_key: str, key_text: str) -> Path:
        folder = volume_key if _SAFE_DIR.match(volume_key) else hashlib.sha256(volume_key.encode()).hexdigest()[:32]
        return self.root / folder / (hashlib.sha256(key_text.encode()).hexdigest()[:40] + SUFFIX)

    # --- reading ------------------------------------------------------------
    def load(self, path: Path, expected: dict) -> StoredPart | None:
        """The part in `path` if its header has every item of `expected`; None when there is
        none, or it is damaged or another part's (then it is removed: it would be ignored
        again by every replica)."""
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            log.warning("stored illumination %s cannot be read (%s)", path.name, exc.strerror)
            return None
        try:
            with np.load(io.BytesIO(raw), allow_pickle=False) as z:
                meta = json.loads(bytes(z["meta"]).decode("utf-8"))
                arrays = {name: z[name] for name in z.files if name != "meta"}
            wrong = [k for k, v in expected.items() if meta.get(k) != v]
        except Exception as exc:  # noqa: BLE001 - truncated, corrupt or not ours: computed afresh
            self._ignore(path, f"unreadable ({type(exc).__name__})")
            return None
        if wrong or meta.get("format") != FORMAT:
            self._ignore(path, f"does not match ({', '.join(wrong) or 'format'})")
            return None
        try:
            os.utime(path)  # recently used: the budget removes the least recently used first
        except OSError:
            pass
        self.counts["read"] += 1
        return StoredPart(meta, arrays)

    def _ignore(self, path: Path, why: str) -> None:
        log.warning("stored illumination %s ignored: %s; it is computed again", path.name, why)
        self.counts["ignored"] += 1
        try:
            path.unlink()
        except OSError:
            pass

    # --- writing ------------------------------------------------------------
    def save(self, path: Path, meta: dict, arrays: dict[str, np.ndarray]) -> bool:
        """Queue a part for the writer thread; False when the queue is full (not written)."""
        if self._writer is None or not self._writer.is_alive():
            self._writer = threading.Thread(target=self._write_loop, name="voxlight-illumination-store",
                                            daemon=True)
            self._writer.start()
        try:
            self._queue.put_nowait((path, meta, arrays))
            return True
        except queue.Full:
            self.counts["dropped"] += 1
            return False

    def flush(self, timeout: float | None = None) -> bool:
        """Wait until every queued part is written (tests, shutdown); False on timeout."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self._queue.unfinished_tasks:
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return True

    def _write_loop(self) -> None:
        while True:
            path, meta, arrays = self._queue.get()
            try:
                self.write(path, meta, arrays)
            except Exception as exc:  # noqa: BLE001 - a full disk costs a recomputation, nothing else
                log.warning("illumination state not stored: %s", getattr(exc, "strerror", None) or
                            type(exc).__name__)
            finally:
                self._queue.task_done()

    def write(self, path: Path, meta: dict, arrays: dict[str, np.ndarray]) -> None:
        """Write a part now (blocking): a complete, fsynced temporary file renamed into place,
        then the budget enforced."""
        buf = io.BytesIO()
        header = json.dumps({**meta, "format": FORMAT}).encode()
        np.savez_compressed(buf, meta=np.frombuffer(header, np.uint8), **arrays)
        if not path.parent.is_dir():  # the volume was deleted (or its store keeps none): nothing to write
            self.counts["dropped"] += 1
            return
        tmp = path.with_name(f"{path.name}.{secrets.token_hex(4)}.tmp")
        try:
            with open(tmp, "wb") as f:
                f.write(buf.getbuffer())
                f.flush()
                os.fsync(f.fileno())
            os.rename(tmp, path)
        except FileNotFoundError:  # deleted while it was written
            self.counts["dropped"] += 1
            return
        finally:
            tmp.unlink(missing_ok=True)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        self.counts["written"] += 1
        self.enforce_budget()

    # --- the budget -----------------------------------------------------------
    def files(self) -> list[tuple[float, int, Path]]:
        """(mtime, bytes, path) of every stored part, oldest first; removes dead writers' files."""
        out = []
        now = time.time()
        try:
            folders = [d for d in self.root.iterdir() if d.is_dir()]
        except OSError:
            return out
        for d in folders:
            try:
                entries = list(os.scandir(d))
            except OSError:
                continue
            for e in entries:
                try:
                    st = e.stat()
                except OSError:
                    continue
                if e.name.endswith(".tmp"):
                    if st.st_mtime < now - STALE_TMP_S:
                        Path(e.path).unlink(missing_ok=True)
                elif e.name.endswith(SUFFIX):
                    out.append((st.st_mtime, st.st_size, Path(e.path)))
        out.sort()
        return out

    def nbytes(self) -> int:
        return sum(n for _, n, _ in self.files())

    def enforce_budget(self) -> None:
        """Remove the least recently used parts until they fit the budget (every replica does
        this after its writes; a part another replica is reading at that moment is read as
        missing there and computed again)."""
        stored = self.files()
        total = sum(n for _, n, _ in stored)
        for _, n, path in stored:
            if total <= self.budget_bytes:
                break
            try:
                path.unlink()
                self.counts["evicted"] += 1
            except OSError:
                pass
            total -= n

    def stats(self) -> dict:
        return dict(self.counts)


def remove_volume_states(data_dir: Path, volume_id: str) -> bool:
    """Remove a volume's stored parts (with the volume: service/store.py)."""
    d = Path(data_dir) / STORE_DIR / volume_id
    if not d.is_dir():
        return False
    shutil.rmtree(d, ignore_errors=True)
    return True
