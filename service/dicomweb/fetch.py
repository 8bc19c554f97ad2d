"""Series fetches: the metadata checked by the upload loader's `plan_series` before any pixel is
transferred, the planned instances retrieved in parallel and decoded into the HU `SliceStack` as they
arrive, `build_volume` making the LPS volume.  The stack is in shared memory (voxlight.shared_array), so
the volume reaches the render process as a reference, not copied through its pipe; while the
instances arrive, the frames of the volume are cast from that stack (`Preview`: the slices in so far,
the others air), not refused with a 503 until the last one is in.  One fetch per
series at a time, across the replicas that share the data directory (`FetchMarkers`: a fetch another
replica runs is joined, not repeated).
"""

from __future__ import annotations

import asyncio
import io
import json
import logging
import os
import threading
import time
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

from ...volume import VolumeError
from .client import ByteBudget, PacsClient
from .errors import DicomwebError, FetchCancelled
from .sources import Source, valid_uid, volume_id

if TYPE_CHECKING:
    from . import Dicomweb

log = logging.getLogger("voxlight.service.dicomweb")

FAILED_KEPT_S = 900.0
"""How long a failed fetch is reported (its error the answer to its volume's requests) before an open
starts it again."""

VOLUME_MODALITIES = ("CT", "MR", "PT", "NM")
"""Cross-sectional modalities whose series are slice stacks (projection X-ray, ultrasound,
documents, ... are not volumes)."""

# Header attributes the planning and the volume's labels (Series and Study Description, Study/Series
# Instance UIDs: voxlight.io.dicom.series_header) need; WADO-RS metadata carries them all;
# the rest, names and dates among it, is dropped at once.
_PLAN_TAGS = ("00080008", "00080016", "00080018", "00080060", "0008103E", "00081030", "0020000D", "0020000E",
              "00200013",
              "00200032", "00200037", "00280030", "00181164", "00180088", "00180050", "00280010", "00280011",
              "00280002", "00280008")



def series_verdict(modality: str | None, instances: int | None) -> str | None:
    """Why a series (by its QIDO attributes) is not a volume voxlight renders, or None."""
    mod = (modality or "").upper()
    if mod and mod not in VOLUME_MODALITIES:
        return f"modality {mod} is not a cross-sectional stack (voxlight renders {', '.join(VOLUME_MODALITIES)})"
    if instances is not None and instances < 2:
        return "the series holds a single image, not a stack of slices"
    return None


def _header(meta: dict):
    import pydicom

    return pydicom.Dataset.from_json({k: v for k, v in meta.items() if k in _PLAN_TAGS})


def plan_from_metadata(metadata: list[dict]):
    """WADO-RS metadata -> the upload loader's SeriesPlan; DicomwebError 422 if it is not a volume."""
    from ...io.dicom import is_localizer, plan_series

    try:
        headers = [(f"instance {i + 1}", _header(m)) for i, m in enumerate(metadata)]
    except Exception as exc:  # noqa: BLE001 - malformed DICOM JSON
        raise DicomwebError(502, f"the series metadata cannot be read ({type(exc).__name__})") from None
    if headers and all(is_localizer(ds) for _, ds in headers):
        raise DicomwebError(422, "the series is not a volume: it holds only localizer (scout) images")
    try:
        plan = plan_series(headers, "series")
    except VolumeError as exc:
        raise DicomwebError(422, f"the series is not a volume: {_unprefixed(exc)}") from None
    why = series_verdict(plan.modality, plan.n)
    if why:
        raise DicomwebError(422, f"the series is not a volume: {why}")
    for label, hdr in plan.items:  # each goes into a path: refused before any instance is requested
        if not valid_uid(str(hdr.get("SOPInstanceUID", ""))):
            raise DicomwebError(502, f"the series metadata names {label} by a SOP Instance UID that is not a "
                                     f"DICOM UID; voxlight does not request it")
    return plan


PREVIEW_EVERY_S = 1.0
"""How often a fetch under way publishes a new preview of the instances in so far (each one a new
volume, which the renderer opens again)."""
PREVIEW_AIR = {"CT": -1024}
"""What a slice that has not arrived shows as in a preview, by modality (HU air; others 0)."""
PREVIEW_VOXELS = 1 << 23
"""The most voxels of a preview (a large volume's first level has as many, gpu/levels.py): a larger
series is previewed at every 2nd, 4th ... voxel along its axes with the most, so that a preview costs
the renderer a small upload and cast, not a first level box-filtered from the whole stack each time
(a 512x512x400 series, 105 M voxels, is previewed at 6.6 M)."""


class Preview:
    """The volume of a fetch's instances in so far, served while the others arrive (service/deps.py
    `get_frame_record`): the decoded stack (the slices not in yet air) as `build_volume` makes it, at
    most PREVIEW_VOXELS of it, copied into shared memory, normalised by the range of the slices in so
    far.  The complete volume, with its own range, replaces it when the fetch ends.

    Offered only for a series whose volume is a view of its stack (a regular stack, whatever its
    orientation): one that is resampled (a gantry tilt, irregular gaps) would be resampled again at
    every preview."""

    def __init__(self, plan, stack) -> None:
        self.plan, self.stack = plan, stack
        air = PREVIEW_AIR.get(str(plan.modality).upper(), 0)
        if air:
            stack.data[...] = air  # each slice overwrites its part as it is decoded
        self._lock = threading.Lock()
        self._lo, self._hi = float("inf"), float("-inf")
        self.arrived = 0
        self._published = 0
        self._next = 0.0
        self.possible = True

    def add(self, k: int) -> None:
        """Slice `k` is decoded into the stack (a download thread)."""
        part = self.stack.data[k]
        lo, hi = float(part.min()), float(part.max())
        with self._lock:
            self._lo, self._hi = min(self._lo, lo), max(self._hi, hi)
            self.arrived += 1

    def volume(self):
        """(a new preview volume, the instances in it) if slices arrived since the last one and
        PREVIEW_EVERY_S has passed, else None; `possible` turns False for a series that cannot have one."""
        import numpy as np

        from ...illumination_store import FINGERPRINT
        from ...io.dicom import build_volume
        from ...shared_array import shared_copy

        with self._lock:
            arrived, lo, hi = self.arrived, self._lo, self._hi
        now = time.monotonic()
        if not self.possible or arrived == self._published or now < self._next:
            return None
        data = self.stack.data
        try:
            full = build_volume(self.plan, data, "dicomweb")
        except VolumeError:
            full = None
        if full is None or not np.shares_memory(full.data, data):  # resampled (or turned float): a copy
            self.possible = False
            return None
        strides = preview_strides(full.data.shape)
        part = shared_copy(np.ascontiguousarray(full.data[::strides[0], ::strides[1], ::strides[2]]))
        nz, ny, nx = part.shape
        volume = replace(full, data=part, spacing=tuple(e / n for e, n in zip(full.extent_mm, (nx, ny, nz))))
        object.__setattr__(volume, "_range", (lo, hi))  # the slices in so far (the volume's own at the end)
        object.__setattr__(volume, FINGERPRINT, f"preview-{os.urandom(8).hex()}")  # nothing stored is for it
        self._published, self._next = arrived, now + PREVIEW_EVERY_S
        return volume, arrived


def preview_strides(shape) -> tuple[int, int, int]:
    """Strides per array axis (powers of two) that leave at most PREVIEW_VOXELS of `shape`: the axis
    with the most voxels halved first."""
    strides = [1, 1, 1]
    cells = list(shape)
    while cells[0] * cells[1] * cells[2] > PREVIEW_VOXELS:
        a = max(range(3), key=lambda a: cells[a])
        strides[a] *= 2
        cells[a] = -(-shape[a] // strides[a])
    return tuple(strides)


def _unprefixed(exc: Exception) -> str:
    text = str(exc)
    return text[len("series: "):] if text.startswith("series: ") else text


class FetchJob:
    """One series fetch; its state is what GET /volumes/{id} reports while there is no volume yet."""

    def __init__(self, vid: str, source: Source, study: str, series: str) -> None:
        self.id = vid
        self.source = source
        self.study = study
        self.series = series
        self.state = "fetching"
        self.phase = "queued"
        self.total = 0
        self.done = 0
        self.bytes = 0
        self.status: int | None = None
        self.reason: str | None = None
        self.started = time.time()
        self.finished: float | None = None
        self.cancel = threading.Event()
        self.slot: threading.BoundedSemaphore | None = None  # the source's fetch slot while it runs
        self.timings_ms: dict[str, float] = {}
        self.volume_id = vid
        """The volume the fetch ends with: its own id, or that of the same series stored already."""
        self.preview = None
        """(volume, instances in) of the latest `Preview` while the instances arrive, else None."""
        self._t_phase = time.perf_counter()
        self._lock = threading.Lock()
        self._waiters: list = []

    def enter(self, phase: str) -> None:
        """Start the next phase; the one that ends gets its duration in `timings_ms`."""
        now = time.perf_counter()
        self.timings_ms[self.phase] = round((now - self._t_phase) * 1e3, 1)
        self.phase, self._t_phase = phase, now

    def describe(self) -> dict:
        out = {"id": self.id, "state": self.state, "source": "dicomweb",
               "dicomweb": {"source": self.source.name, "study": self.study, "series": self.series},
               "progress": {"phase": self.phase, "instances_done": self.done, "instances_total": self.total,
                            "bytes": self.bytes, "seconds": round((self.finished or time.time()) - self.started, 3),
                            "timings_ms": dict(self.timings_ms)}}
        if self.state == "failed":
            out["reason"] = self.reason
            out["status"] = self.status
        return out

    def error(self) -> DicomwebError:
        return fetch_error(self)

    def preview_record(self):
        """The record the frames of this fetch are cast from while it runs (its latest preview), or None."""
        from ..store import VolumeRecord

        preview = self.preview
        if self.state != "fetching" or preview is None:
            return None
        volume, arrived = preview
        note = (f"a preview while the series is fetched: {arrived} of {self.total} instances in, the others "
                f"empty; repeat the request for the rest")
        return VolumeRecord(self.id, volume, {"name": volume.label(), "preview": note,
                                              "preview_instances": [arrived, self.total]})

    def count(self, nbytes: int) -> None:
        with self._lock:
            self.done += 1
            self.bytes += nbytes

    def finish(self, status: int | None = None, reason: str | None = None) -> None:
        with self._lock:
            self.state = "ready" if status is None else "failed"
            self.status, self.reason = status, reason
            self.preview = None  # its shared memory goes with the last frame cast from it
            self.finished = time.time()
            waiters, self._waiters = self._waiters, []
        for loop, fut in waiters:
            loop.call_soon_threadsafe(_resolve, fut)

    async def wait(self, timeout: float) -> None:
        """Until the fetch ends or `timeout` seconds pass (without holding a thread)."""
        if timeout <= 0:
            return
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        with self._lock:
            if self.state != "fetching":
                return
            self._waiters.append((loop, fut))
        try:
            await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            pass


def fetch_error(job) -> DicomwebError:
    """The answer to a request for the frames of a volume that a fetch (FetchJob or RemoteFetch)
    has not delivered: 503 + Retry-After while it runs, the fetch's own error once it failed."""
    if job.state == "fetching":
        return DicomwebError(503, f"volume {job.id!r} is still being fetched ({job.done}/{job.total} "
                                  f"instances); its slices come after the fetch (its frames meanwhile from the "
                                  f"instances in, where the series can be previewed): retry after the "
                                  f"Retry-After seconds or poll GET /volumes/{job.id} until its state is "
                                  f"'ready'", retry_after=1)
    return DicomwebError(job.status or 502, f"fetching the series failed: {job.reason}; open it again "
                                            f"(POST /dicomweb/...) to retry")


def _resolve(fut) -> None:
    if not fut.done():
        fut.set_result(None)


class FetchMarkers:
    """data_dir/.fetching/<id>.json: the state of each fetch, for the replicas that share the data
    directory (behind the router a series' open and its frames may reach different replicas).

    A marker is written when a fetch starts, refreshed with its progress twice a second
    while instances arrive, says `failed` (with the reason) or `storing` when it ends and is
    removed once the volume is on disk.  A `fetching` marker not refreshed for `stale_s` seconds
    (longer than one request may take) belongs to a replica that died.
    """

    def __init__(self, data_dir: Path, stale_s: float) -> None:
        self.dir = Path(data_dir) / ".fetching"
        self.stale_s = stale_s
        cutoff = time.time() - 3600  # markers of long-gone fetches
        for f in self.dir.glob("*.json") if self.dir.is_dir() else ():
            try:
                if f.stat().st_mtime < cutoff:
                    f.unlink()
            except OSError:
                pass

    def _path(self, vid: str) -> Path:
        return self.dir / f"{vid}.json"

    def read(self, vid: str) -> dict | None:
        try:
            m = json.loads(self._path(vid).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        age = time.time() - float(m.get("updated", 0))
        if m.get("state") == "failed":
            return m if age < FAILED_KEPT_S else None
        return m if age < self.stale_s else None

    def claim(self, job: "FetchJob") -> bool:
        """Mark the fetch as ours, unless another replica runs it (a fresh `fetching` marker)."""
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self._path(job.id), os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            os.close(fd)
        except FileExistsError:
            other = self.read(job.id)
            if other is not None and other.get("state") in ("fetching", "storing"):
                return False
        except OSError:
            return True  # no shared state to keep: fetch anyway
        self.write(job)
        return True

    def write(self, job: "FetchJob", state: str | None = None) -> None:
        body = {**job.describe(), "updated": time.time()}
        if state:
            body["state"] = state
        tmp = self.dir / f".{job.id}.{os.getpid()}.{threading.get_ident()}.tmp"
        try:
            tmp.write_text(json.dumps(body), encoding="utf-8")
            os.replace(tmp, self._path(job.id))
        except OSError:
            pass

    def remove(self, vid: str) -> None:
        try:
            self._path(vid).unlink()
        except OSError:
            pass


class RemoteFetch:
    """A fetch that another replica runs, as its marker tells (what FetchJob offers the routes)."""

    def __init__(self, marker: dict, source: Source, markers: FetchMarkers) -> None:
        self._m = marker
        self.id = self.volume_id = marker["id"]
        self.source = source
        self.study = marker["dicomweb"]["study"]
        self.series = marker["dicomweb"]["series"]
        self._markers = markers

    @property
    def state(self) -> str:
        return "failed" if self._m.get("state") == "failed" else "fetching"

    def describe(self) -> dict:
        return {**{k: v for k, v in self._m.items() if k != "updated"}, "state": self.state}

    def error(self) -> DicomwebError:
        return fetch_error(self)

    def preview_record(self) -> None:
        """None: the slices decoded so far are in the other replica's memory (its frames answer 503)."""
        return None

    @property
    def done(self) -> int:
        return self._m.get("progress", {}).get("instances_done", 0)

    @property
    def total(self) -> int:
        return self._m.get("progress", {}).get("instances_total", 0)

    @property
    def status(self):
        return self._m.get("status")

    @property
    def reason(self):
        return self._m.get("reason")

    MISSING_READS = 3  # a marker missing this many reads in a row is gone, not being rewritten

    async def wait(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        missing = 0
        while self.state == "fetching" and time.monotonic() < end:
            await asyncio.sleep(0.2)
            m = await asyncio.to_thread(self._markers.read, self.id)
            if m is None and self._m.get("state") == "storing":
                return  # removed once the volume is on disk: the caller looks in the store
            # ("storing": the other replica serves it from memory, its disk copy not yet written --
            # answering then found no volume on disk, a 202 to a join that asked to wait)
            if m is None:
                # Gone (stored, or its replica died) -- or read while its owner claimed or
                # refreshed it: on a loaded machine one read in the middle made a join that
                # asked to wait answer 202 at once.
                missing += 1
                if missing >= self.MISSING_READS:
                    return
                continue
            missing = 0
            self._m = m


class Fetches:
    """The series fetches of one app: this replica's jobs, and the markers it shares with the others."""

    def __init__(self, pacs: "Dicomweb", settings, store, metrics=None) -> None:
        self.pacs = pacs
        self.settings = settings
        self.store = store
        self.metrics = metrics
        self._jobs: dict[str, FetchJob] = {}
        self.markers = FetchMarkers(store.data_dir, stale_s=2 * settings.dicomweb_timeout_s + 5)
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []
        self._slots = {name: threading.BoundedSemaphore(settings.dicomweb_fetches_per_source)
                       for name in pacs.sources}

    def job(self, vid: str):
        """The fetch of a volume not stored yet: this replica's FetchJob, another replica's
        RemoteFetch (from its marker), or None."""
        with self._lock:
            job = self._jobs.get(vid)
        return job if job is not None else self._remote(vid)

    def _remote(self, vid: str) -> RemoteFetch | None:
        m = self.markers.read(vid)
        src = self.pacs.sources.get((m or {}).get("dicomweb", {}).get("source"))
        return RemoteFetch(m, src, self.markers) if m is not None and src is not None else None

    def open(self, source: Source, study: str, series: str, credential: str | None):
        """The stored record, or the fetch job (a new one unless one runs): (record | None, job | None, created).

        Blocking (reads the data directory): call from a worker thread.
        """
        vid = volume_id(source.name, study, series)
        rec = self.store.stored(vid)
        if rec is not None:
            return rec, None, False
        with self._lock:
            now = time.time()
            for k in [k for k, j in self._jobs.items()
                      if j.state != "fetching" and now - (j.finished or now) > FAILED_KEPT_S]:
                del self._jobs[k]
            job = self._jobs.get(vid)
            if job is not None and job.state == "fetching":
                return None, job, False
            rec = self.store.get(vid)  # finished between the lookup and the lock
            if rec is not None:
                return rec, None, False
            job = FetchJob(vid, source, study, series)
            if not self.markers.claim(job):  # another replica fetches it: join that fetch
                remote = self._remote(vid)
                if remote is not None:
                    return None, remote, False
            self._jobs[vid] = job
        t = threading.Thread(target=self._run, args=(job, credential), name=f"dicomweb-{vid[:12]}", daemon=True)
        self._threads = [x for x in self._threads if x.is_alive()] + [t]
        t.start()
        return None, job, True

    def _run(self, job: FetchJob, credential: str | None) -> None:
        t0 = time.perf_counter()
        client = None
        outcome = "ready"
        try:
            client = self.pacs.client(job.source, credential)
            rec = self._fetch(job, client)
            job.finish()  # served from memory from now on; written to disk next (not on the viewer's path)
            self.pacs.gates[job.source.name].outcome(None)
            self.markers.write(job, "storing")  # the replicas that joined look in the store now
            if rec.id == job.id:  # fetched now (not a series stored already under another id)
                self.store.persist_fetched(rec)
            self.markers.remove(job.id)
        except DicomwebError as exc:
            outcome = "failed"
            self.pacs.gates[job.source.name].outcome(exc.status)
            job.finish(exc.status, exc.detail)
        except FetchCancelled:
            outcome = "cancelled"
            job.finish(503, "the service is shutting down")
        except MemoryError:
            outcome = "failed"
            job.finish(413, "the series does not fit in memory")
        except Exception as exc:  # noqa: BLE001 - the job must end, the service must go on
            outcome = "failed"
            log.error("dicomweb fetch of volume %s failed: %s", job.id, type(exc).__name__)
            job.finish(500, f"internal error ({type(exc).__name__}); see the service log")
        finally:
            if job.slot is not None:
                job.slot.release()
                job.slot = None
            if client is not None:
                client.close()
            if job.state == "failed":
                self.markers.write(job)
            if job.state == "ready":
                with self._lock:
                    if self._jobs.get(job.id) is job:
                        del self._jobs[job.id]
        dt = time.perf_counter() - t0
        if self.metrics is not None:
            self.metrics.dicomweb_fetches.labels(job.source.name, outcome).inc()
            self.metrics.dicomweb_bytes.labels(job.source.name).inc(job.bytes)
            if outcome == "ready":
                self.metrics.dicomweb_seconds.labels(job.source.name).observe(dt)
        log.info("dicomweb fetch of volume %s from source %s: %s (%s), %d/%d instances, %d bytes, %.2f s",
                 job.id, job.source.name, outcome, job.status or 200, job.done, job.total, job.bytes, dt)

    def _wait_for_a_slot(self, job: FetchJob, deadline: float) -> None:
        """One of the source's VOXLIGHT_DICOMWEB_FETCHES_PER_SOURCE fetch slots (the fetch holds it while
        it runs: `_run` gives it back), waited for within the fetch's deadline."""
        slot, limit = self._slots[job.source.name], self.settings.dicomweb_fetches_per_source
        while not slot.acquire(timeout=0.5):
            self.markers.write(job)  # waiting, alive
            if job.cancel.is_set():
                raise FetchCancelled()
            if time.monotonic() > deadline:
                raise DicomwebError(503, f"source {job.source.name!r} has {limit} series fetches in progress, its "
                                         f"limit (VOXLIGHT_DICOMWEB_FETCHES_PER_SOURCE); open the series again "
                                         f"later", retry_after=10)
        job.slot = slot

    def _fetch(self, job: FetchJob, client: PacsClient) -> None:
        import pydicom

        from ...io.dicom import SliceStack, build_volume, decode_slice, series_key
        from ...shared_array import shared_copy, shared_empty, shared_ref

        s = self.settings
        deadline = time.monotonic() + s.dicomweb_fetch_timeout_s

        def late() -> DicomwebError:
            return DicomwebError(504, f"the series was not fetched within {s.dicomweb_fetch_timeout_s:g} s")

        self._wait_for_a_slot(job, deadline)
        job.enter("metadata")
        metadata = client.series_metadata(job.study, job.series, deadline, late, job.cancel,
                                          tick=lambda: self.markers.write(job))  # a heartbeat for the others
        if not metadata:
            raise DicomwebError(404, f"the series was not found on source {job.source.name!r} (no instances)")
        plan = plan_from_metadata(metadata)
        del metadata
        key = series_key(plan)
        same = self.store.stored_series(key) if key else None
        if same is not None:  # stored already (an upload, another source): that volume, nothing transferred
            job.volume_id = same.id
            self.store.add_alias(job.id, same.id)  # later opens and GET /volumes/<this id> find it
            return same
        if plan.voxels > self.store.max_voxels:
            raise DicomwebError(413, f"the series has {plan.voxels} voxels {[plan.cols, plan.rows, plan.n]}; "
                                     f"the limit is {self.store.max_voxels}")
        job.total = plan.n
        job.enter("instances")
        self.markers.write(job)
        stack = SliceStack(plan.n, plan.rows, plan.cols, empty=shared_empty)  # decoded into what the renderer maps
        preview = Preview(plan, stack)
        budget = ByteBudget(s.max_upload_bytes, job.cancel)

        def one(k: int) -> None:
            label, hdr = plan.items[k]
            sop = str(hdr.SOPInstanceUID)
            if time.monotonic() > deadline:
                raise late()
            part = client.instance(job.study, job.series, sop, budget, deadline, late)
            try:
                ds = pydicom.dcmread(io.BytesIO(part), force=True)
            except Exception:  # noqa: BLE001
                raise DicomwebError(502, f"{label} of the series is not a readable DICOM file") from None
            if str(ds.get("SOPInstanceUID", "")) != sop:
                raise DicomwebError(502, f"the PACS sent another instance than the one asked for ({label})")
            try:
                stack.put(k, *decode_slice(ds, label, plan.rows, plan.cols))
            except VolumeError as exc:
                raise DicomwebError(502, f"{exc}") from None
            preview.add(k)
            job.count(len(part))

        pool = ThreadPoolExecutor(s.dicomweb_parallel, thread_name_prefix=f"dw-{job.id[3:11]}")
        try:
            pending = {pool.submit(one, k) for k in range(plan.n)}
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_EXCEPTION)
                self.markers.write(job)  # progress, and a heartbeat for the other replicas
                shown = preview.volume() if pending else None
                if shown is not None:
                    job.preview = shown
                failed = [f for f in done if f.exception() is not None]
                overdue = pending and time.monotonic() > deadline  # (not `late`: one() calls that)
                if failed or overdue:
                    job.cancel.set()
                    for f in pending:
                        f.cancel()
                    if failed:
                        raise failed[0].exception()
                    raise late()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)
        job.enter("building")  # its preview is served until the volume is
        try:
            volume = build_volume(plan, stack.data, "dicomweb")
        except VolumeError as exc:
            raise DicomwebError(422, f"the series is not a volume: {_unprefixed(exc)}") from None
        del stack
        if shared_ref(volume.data) is None:  # reoriented (sagittal, coronal) or resampled: a copy to share too
            volume = replace(volume, data=shared_copy(volume.data))
        if volume.data.size > self.store.max_voxels:
            raise DicomwebError(413, f"the resampled series has {volume.data.size} voxels; the limit is "
                                     f"{self.store.max_voxels}")
        job.enter("done")
        name = volume.label()  # the series description, else modality and size: nothing that names a patient
        info = {"source": job.source.name, "study": job.study, "series": job.series, "instances": plan.n,
                "bytes": job.bytes, "localizers_skipped": plan.localizers, "passthrough": job.source.passthrough}
        info["timings_ms"] = dict(job.timings_ms)
        return self.store.add_fetched(job.id, volume, name=name, dicomweb=info)

    def shutdown(self, timeout: float = 10.0) -> None:
        with self._lock:
            jobs = list(self._jobs.values())
        for j in jobs:
            j.cancel.set()
        end = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, end - time.monotonic()))
