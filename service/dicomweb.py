"""Series from a PACS over DICOMweb: configured sources, the client, fetches and access checks.

* **Sources** are named by the operator (VOXLIGHT_DICOMWEB_SOURCES, and/or the
  JSON file VOXLIGHT_DICOMWEB_SOURCES_FILE): name -> base URL + how to
  authenticate.  A request names a source, never a URL; voxlight never
  follows a redirect and never reads proxy or .netrc settings from the
  environment, so no request can make it contact a host the operator did not
  configure.
* **Client**: `httpx` for everything (QIDO-RS, the series metadata, the
  instances; the same instances came 1.4-2.1x faster than with dicomweb-client,
  BENCHMARKS.md, "Series from a PACS").  Every answer is streamed against a
  byte limit (QIDO and metadata answers their own, a series' instances the
  upload limit) and a deadline that a trickle cannot outlast (a read timeout
  restarts with every byte); every UID is checked before it goes into a path;
  a multipart body that lacks its closing boundary is refused.
* **The PACS cannot take the service down**: the routes' requests (searches,
  access checks) are async, so a slow PACS holds no thread; each source has a
  concurrency limit (VOXLIGHT_DICOMWEB_SOURCE_CONCURRENCY: beyond it a request
  waits up to VOXLIGHT_DICOMWEB_TIMEOUT_S for a slot, then 503); a client that
  hangs up cancels its PACS request; `/readyz` says `degraded` while a source
  times out or is at its limit.  Fetches run on threads of their own.
* **Fetch**: the metadata is checked by the same `plan_series` as uploads
  (slice-normal order, one orientation, localizers left out) before any pixel
  is transferred; then the planned instances are retrieved with a bounded
  number of parallel requests, each decoded (`decode_slice`: every transfer
  syntax pydicom reads) into the HU `SliceStack` as it arrives, and `build_volume` makes the
  LPS volume (tilt and irregular gaps resampled).  One fetch per series at a
  time; the volume id comes from source + UIDs, so every viewer of a series
  shares one volume, one illumination cache and one replica.
* **Access**: for a `passthrough` source the caller's own credentials are
  forwarded, and a volume from it is served only to callers whose credentials
  the PACS accepts for that series (a cheap QIDO request, its answer cached
  for VOXLIGHT_DICOMWEB_AUTH_CACHE_S).

Patient data: header values (names, IDs, dates, UIDs) never go into a log
line, a metric or an error message; logs name the volume id and the source.
"""

from __future__ import annotations

import asyncio
import base64
import email.message
import hashlib
import io
import json
import logging
import os
import re
import ssl
import threading
import time
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from urllib.parse import urlsplit

import anyio
import httpx

from ..volume import VolumeError

log = logging.getLogger("voxlight.service.dicomweb")
# httpx logs every request URL (UIDs, query values: patient IDs) at info level.
for _name in ("httpx", "httpcore"):
    logging.getLogger(_name).setLevel(logging.WARNING)

SOURCE_PATTERN = r"^[A-Za-z0-9_-]{1,32}$"
UID_PATTERN = r"^[0-9]+(\.[0-9]+)*$"
UID_MAX = 64
AUTH_MODES = ("none", "basic", "bearer", "passthrough")
PACS_AUTH_HEADER = "X-PACS-Authorization"
PACS_AUTH_QUERY = "pacs_auth"
ACCEPT_INSTANCE = 'multipart/related; type="application/dicom"; transfer-syntax=*'
VOLUME_MODALITIES = ("CT", "MR", "PT", "NM")
"""Cross-sectional modalities whose series are slice stacks (projection X-ray, ultrasound,
documents, ... are not volumes)."""

# Header attributes the planning and the volume's labels (Series Description, Study/Series
# Instance UIDs: voxlight.io.dicom.series_header) need; WADO-RS metadata carries them all;
# the rest, names and dates among it, is dropped at once.
_PLAN_TAGS = ("00080008", "00080016", "00080018", "00080060", "0008103E", "0020000D", "0020000E", "00200013",
              "00200032", "00200037", "00280030", "00181164", "00180088", "00180050", "00280010", "00280011",
              "00280002", "00280008")


class SourceConfigError(ValueError):
    """The operator's source configuration is wrong (raised at start-up)."""


class DicomwebError(Exception):
    """A request about a DICOMweb series that cannot be served: `status` and `detail` are the answer."""

    def __init__(self, status: int, detail: str, retry_after: int | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.retry_after = retry_after


# --------------------------------------------------------------------------- sources
@dataclass(frozen=True)
class Source:
    name: str
    url: str
    auth: str = "none"
    basic: tuple[str, str] | None = field(default=None, repr=False)
    token: str | None = field(default=None, repr=False)

    @property
    def passthrough(self) -> bool:
        return self.auth == "passthrough"

    def headers(self, credential: str | None) -> dict[str, str]:
        """The Authorization header of a request to this PACS."""
        if self.auth == "basic":
            user, pw = self.basic
            return {"Authorization": "Basic " + base64.b64encode(f"{user}:{pw}".encode()).decode()}
        if self.auth == "bearer":
            return {"Authorization": f"Bearer {self.token}"}
        if self.auth == "passthrough" and credential:
            return {"Authorization": credential}
        return {}

    def describe(self) -> dict:
        return {"name": self.name, "auth": self.auth}


def _env(cfg: dict, key: str, name: str) -> str:
    var = cfg.get(key)
    if not isinstance(var, str) or not var:
        raise SourceConfigError(f"DICOMweb source {name!r}: auth {cfg.get('auth')!r} needs {key!r}, "
                                f"the name of an environment variable")
    value = os.environ.get(var)
    if not value:
        raise SourceConfigError(f"DICOMweb source {name!r}: environment variable {var} ({key}) is not set")
    return value


def parse_source(name: str, cfg) -> Source:
    if not re.match(SOURCE_PATTERN, name):
        raise SourceConfigError(f"DICOMweb source name {name!r}: use 1-32 letters, digits, '-' or '_'")
    if isinstance(cfg, str):
        cfg = {"url": cfg}
    if not isinstance(cfg, dict):
        raise SourceConfigError(f"DICOMweb source {name!r}: expected an object with 'url' and 'auth'")
    unknown = set(cfg) - {"url", "auth", "user_env", "password_env", "token_env"}
    if unknown:
        raise SourceConfigError(f"DICOMweb source {name!r}: unknown keys {sorted(unknown)}")
    url = cfg.get("url")
    parts = urlsplit(url) if isinstance(url, str) else None
    if parts is None or parts.scheme not in ("http", "https") or not parts.hostname:
        raise SourceConfigError(f"DICOMweb source {name!r}: 'url' must be an http(s) URL, got {url!r}")
    if parts.username or parts.password or parts.query or parts.fragment:
        raise SourceConfigError(f"DICOMweb source {name!r}: the URL must not hold credentials, a query "
                                f"or a fragment (credentials come from the environment: see 'auth')")
    auth = cfg.get("auth", "none")
    if auth not in AUTH_MODES:
        raise SourceConfigError(f"DICOMweb source {name!r}: auth must be one of {list(AUTH_MODES)}, got {auth!r}")
    basic = (_env(cfg, "user_env", name), _env(cfg, "password_env", name)) if auth == "basic" else None
    token = _env(cfg, "token_env", name) if auth == "bearer" else None
    return Source(name, url.rstrip("/"), auth, basic, token)


def load_sources(inline: str | None, path: Path | None) -> dict[str, Source]:
    """Sources from the JSON text of VOXLIGHT_DICOMWEB_SOURCES and the file VOXLIGHT_DICOMWEB_SOURCES_FILE."""
    merged: dict[str, Source] = {}
    for what, text in (("VOXLIGHT_DICOMWEB_SOURCES", inline),
                       ("VOXLIGHT_DICOMWEB_SOURCES_FILE", _read(path) if path else None)):
        if not text:
            continue
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SourceConfigError(f"{what}: not valid JSON ({exc})") from None
        if not isinstance(obj, dict):
            raise SourceConfigError(f"{what}: expected a JSON object of name -> source")
        for name, cfg in obj.items():
            if name in merged:
                raise SourceConfigError(f"DICOMweb source {name!r} is defined twice")
            merged[name] = parse_source(name, cfg)
    return merged


def _read(path: Path) -> str:
    try:
        return Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        raise SourceConfigError(f"VOXLIGHT_DICOMWEB_SOURCES_FILE: cannot read it ({exc.strerror})") from None


def volume_id(source: str, study: str, series: str) -> str:
    """The same series from the same source is the same volume, for every viewer and replica."""
    return "dw-" + hashlib.sha256(f"{source}\n{study}\n{series}".encode()).hexdigest()[:40]


# --------------------------------------------------------------------------- client
_UID_RE = re.compile(UID_PATTERN)


def valid_uid(uid) -> bool:
    """A DICOM UID (digits and dots, at most 64 characters): the only thing voxlight puts in a PACS path."""
    return isinstance(uid, str) and len(uid) <= UID_MAX and bool(_UID_RE.match(uid))


@dataclass(frozen=True)
class AnswerLimits:
    """Bytes one PACS answer may take (VOXLIGHT_DICOMWEB_MAX_*_BYTES); a series' instances together are
    bounded by the upload limit (ByteBudget)."""
    qido: int
    metadata: int


class _Body:
    """An answer's bytes as they arrive, against a byte limit and a deadline (one place for the sync and
    the async reads): a flood cannot outgrow the limit, a trickle cannot outlast the deadline (a read
    timeout alone restarts with every byte)."""

    def __init__(self, take, deadline: float, late, cancel: threading.Event | None = None, tick=None) -> None:
        self.data = bytearray()  # one block, given back to the system as a whole when the answer goes
        self._take, self._deadline, self.late, self._cancel = take, deadline, late, cancel
        self._charged = False
        self._tick, self._ticked = tick, time.monotonic()  # tick(): twice a second while it arrives

    def start(self, response: httpx.Response, client: "PacsClient", what: str) -> "_Body":
        if response.status_code not in (200, 204):
            raise client.http_error(response.status_code, what)
        length = response.headers.get("content-length", "")
        if length.isdigit():  # a declared size over the limit is refused before a byte is read
            self._take(int(length))
            self._charged = True
        return self

    def add(self, chunk: bytes) -> None:
        if not self._charged:
            self._take(len(chunk))
        self.data += chunk
        if self._cancel is not None and self._cancel.is_set():
            raise _Cancelled()
        now = time.monotonic()
        if now > self._deadline:
            raise self.late()
        if self._tick is not None and now - self._ticked > 0.5:
            self._ticked = now
            self._tick()


def _limit(n: int, error) -> "callable":
    """A `take` for _Body: counts bytes and raises `error()` past `n`."""
    used = [0]

    def take(k: int) -> None:
        used[0] += k
        if used[0] > n:
            raise error()
    return take


class PacsClient:
    """Requests to one source on behalf of one caller (whose credentials `passthrough` forwards).

    Every answer is streamed against a byte limit and a deadline; every UID is checked before it
    goes into a path; no redirect is followed and no proxy or .netrc setting is read."""

    def __init__(self, source: Source, credential: str | None, *, timeout: float, limits: AnswerLimits,
                 parallel: int = 4) -> None:
        self.source = source
        self.timeout = timeout
        self.limits = limits
        self._headers = source.headers(credential)
        self._parallel = parallel
        self._http: httpx.Client | None = None
        self._http_lock = threading.Lock()

    def url(self, study: str | None = None, series: str | None = None, sop: str | None = None,
            tail: str = "") -> str:
        """The source's URL of a study, series or instance; a UID that is not one is refused, never sent."""
        path = ""
        for segment, uid in (("studies", study), ("series", series), ("instances", sop)):
            if uid is None:
                break
            if not valid_uid(uid):
                raise DicomwebError(502, f"the PACS of source {self.source.name!r} named a {segment[:-1]} by "
                                         f"something that is not a DICOM UID; voxlight does not request it")
            path += f"/{segment}/{uid}"
        return self.source.url + path + tail

    def _request_timeout(self, deadline: float) -> httpx.Timeout:
        return httpx.Timeout(max(0.05, min(self.timeout, deadline - time.monotonic())))

    # --- QIDO-RS (async: a route's request, cancelled when its client hangs up)
    async def search(self, what: str, url: str, params: dict) -> list[dict]:
        """One QIDO-RS answer, within VOXLIGHT_DICOMWEB_TIMEOUT_S as a whole and the QIDO byte limit."""
        deadline = time.monotonic() + self.timeout
        body = _Body(_limit(self.limits.qido, lambda: self.too_large_error(what, self.limits.qido)),
                     deadline, self.timeout_error)
        with self._transport_errors():
            async with httpx.AsyncClient(headers=self._headers, follow_redirects=False, trust_env=False,
                                         verify=_tls()) as http:
                async with http.stream("GET", url, params=params, headers={"Accept": ACCEPT_JSON},
                                       timeout=self._request_timeout(deadline)) as r:
                    body.start(r, self, what)
                    async for chunk in r.aiter_bytes():
                        body.add(chunk)
        if len(body.data) > 1 << 20:  # a large answer is parsed beside the event loop
            return await anyio.to_thread.run_sync(self.json, body.data, what, limiter=_PARSE_LIMITER)
        return self.json(body.data, what)

    async def search_studies(self, filters: dict, fields: list[str], limit: int, offset: int) -> list[dict]:
        return await self.search("the study search", self.url(tail="/studies"),
                                 {**filters, "includefield": fields, "limit": limit, "offset": offset})

    async def search_series(self, study: str, filters: dict | None = None,
                            fields: list[str] | None = None) -> list[dict]:
        return await self.search("the study", self.url(study, tail="/series"),
                                 {**(filters or {}), **({"includefield": fields} if fields else {})})

    # --- WADO-RS (sync: a fetch's threads)
    def _client(self) -> httpx.Client:
        with self._http_lock:  # one client (one connection pool) for the parallel requests
            if self._http is None:
                self._http = httpx.Client(
                    headers=self._headers, timeout=httpx.Timeout(self.timeout), follow_redirects=False,
                    trust_env=False, verify=_tls(), limits=httpx.Limits(max_connections=self._parallel,
                                                                         max_keepalive_connections=self._parallel))
            return self._http

    def _get(self, url: str, accept: str, what: str, body: _Body, deadline: float) -> httpx.Headers:
        with self._transport_errors(deadline, body.late):
            with self._client().stream("GET", url, headers={"Accept": accept},
                                       timeout=self._request_timeout(deadline)) as r:
                body.start(r, self, what)
                for chunk in r.iter_bytes():
                    body.add(chunk)
                return r.headers

    def series_metadata(self, study: str, series: str, deadline: float, late,
                        cancel: threading.Event | None = None, tick=None) -> list[dict]:
        """The series' WADO-RS metadata, within `deadline` (raising `late()`) and the metadata byte limit;
        `tick()` twice a second while it arrives."""
        limit = self.limits.metadata
        body = _Body(_limit(limit, lambda: DicomwebError(
            413, f"the series metadata is larger than the limit of {limit} bytes "
                 f"(VOXLIGHT_DICOMWEB_MAX_METADATA_BYTES)")), deadline, late, cancel, tick)
        self._get(self.url(study, series, tail="/metadata"), ACCEPT_JSON, "the series", body, deadline)
        return self.json(body.data, "the series")

    def instance(self, study: str, series: str, sop: str, budget: "ByteBudget", deadline: float, late) -> bytes:
        body = _Body(budget.take, deadline, late)
        headers = self._get(self.url(study, series, sop), ACCEPT_INSTANCE, "an instance of the series", body,
                            deadline)
        return single_part(body.data, headers.get("content-type", ""), self.source.name)

    def json(self, data: bytes, what: str) -> list[dict]:
        """A DICOM JSON answer: a list of data sets (some servers send a lone one unwrapped)."""
        if not data.strip():
            return []
        try:
            found = json.loads(data)
        except ValueError:
            found = None
        found = [found] if isinstance(found, dict) else found
        if not isinstance(found, list) or not all(isinstance(m, dict) for m in found):
            raise DicomwebError(502, f"the PACS of source {self.source.name!r} sent an answer voxlight cannot "
                                     f"read for {what} (not DICOM JSON)")
        return found

    @contextmanager
    def _transport_errors(self, deadline: float | None = None, late=None):
        try:
            yield
        except httpx.TimeoutException:
            if late is not None and time.monotonic() >= deadline - 0.1:
                raise late() from None  # the read timeout was cut to what was left of the deadline
            raise self.timeout_error() from None
        except (httpx.RemoteProtocolError, httpx.ReadError):
            raise self.broken_error() from None
        except httpx.TransportError:
            raise self.unreachable_error() from None
        except httpx.InvalidURL:
            raise DicomwebError(502, f"the PACS of source {self.source.name!r} sent a value voxlight cannot "
                                     f"put in a request") from None

    # error answers
    def http_error(self, status: int, what: str) -> DicomwebError:
        name = self.source.name
        if status == 404:
            return DicomwebError(404, f"{what} was not found on source {name!r}")
        if status in (401, 403):
            if self.source.passthrough:
                return (DicomwebError(401, f"the PACS of source {name!r} did not accept your credentials")
                        if status == 401 else
                        DicomwebError(403, f"the PACS of source {name!r} denies you access to {what}"))
            return DicomwebError(502, f"the PACS of source {name!r} refused voxlight's credentials ({status}); "
                                      f"check the source's auth settings")
        if 300 <= status < 400:
            return DicomwebError(502, f"the PACS of source {name!r} answered with a redirect; voxlight does "
                                      f"not follow redirects (configure the final URL)")
        return DicomwebError(502, f"the PACS of source {name!r} answered {status} for {what}")

    def timeout_error(self) -> DicomwebError:
        return DicomwebError(504, f"the PACS of source {self.source.name!r} did not answer within "
                                  f"{self.timeout:g} s")

    def too_large_error(self, what: str, limit: int) -> DicomwebError:
        return DicomwebError(502, f"the PACS of source {self.source.name!r} answered {what} with more than "
                                  f"{limit} bytes, the limit (VOXLIGHT_DICOMWEB_MAX_QIDO_BYTES); narrow the "
                                  f"search")

    def unreachable_error(self) -> DicomwebError:
        return DicomwebError(502, f"cannot reach the PACS of source {self.source.name!r} (connection failed)")

    def broken_error(self) -> DicomwebError:
        return DicomwebError(502, f"the connection to the PACS of source {self.source.name!r} broke during a "
                                  f"transfer (truncated answer)")

    def close(self) -> None:
        if self._http is not None:
            self._http.close()


_PARSE_LIMITER = anyio.CapacityLimiter(2)  # large QIDO answers parsed at once, beside the event loop
ACCEPT_JSON = "application/dicom+json, application/json"


@lru_cache(maxsize=1)
def _tls() -> ssl.SSLContext:
    """One TLS context for every PACS client (making one reads the CA bundle: milliseconds each)."""
    import certifi

    return ssl.create_default_context(cafile=certifi.where())


def single_part(body: bytes, content_type: str, source: str) -> bytes:
    """The one DICOM part of a WADO-RS instance answer (multipart/related, PS3.18 8.6.1.2).

    A body without its closing boundary was cut short: refused, never decoded.
    """
    msg = email.message.Message()
    msg["content-type"] = content_type or "application/octet-stream"
    if msg.get_content_type() == "application/dicom":
        return body  # some servers answer a single instance unwrapped
    boundary = msg.get_param("boundary")
    if msg.get_content_type() != "multipart/related" or not boundary:
        raise DicomwebError(502, f"the PACS of source {source!r} answered {msg.get_content_type()!r} for an "
                                 f"instance, not multipart/related")
    delim = b"--" + str(boundary).encode()
    start = body.find(delim)
    head_end = body.find(b"\r\n\r\n", start) if start >= 0 else -1
    end = body.find(b"\r\n" + delim, head_end + 4) if head_end >= 0 else -1
    closed = body.rstrip(b"\r\n\t ").endswith(delim + b"--")
    if end < 0 or not closed:
        raise DicomwebError(502, f"the PACS of source {source!r} sent a truncated multipart body (no closing "
                                 f"boundary)")
    return body[head_end + 4:end]


class ByteBudget:
    """The series' transferred bytes, shared by the parallel requests, against the upload byte limit."""

    def __init__(self, limit: int, cancel: threading.Event) -> None:
        self.limit = limit
        self.used = 0
        self.cancel = cancel
        self._lock = threading.Lock()

    def take(self, n: int) -> None:
        with self._lock:
            self.used += n
            over = self.used > self.limit
        if over:
            raise DicomwebError(413, f"the series is larger than the limit of {self.limit} bytes")
        if self.cancel.is_set():
            raise _Cancelled()


class _Cancelled(Exception):
    pass


# --------------------------------------------------------------------------- what is a volume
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
    from ..io.dicom import is_localizer, plan_series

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


def _unprefixed(exc: Exception) -> str:
    text = str(exc)
    return text[len("series: "):] if text.startswith("series: ") else text


# --------------------------------------------------------------------------- fetches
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

    def count(self, nbytes: int) -> None:
        with self._lock:
            self.done += 1
            self.bytes += nbytes

    def finish(self, status: int | None = None, reason: str | None = None) -> None:
        with self._lock:
            self.state = "ready" if status is None else "failed"
            self.status, self.reason = status, reason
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
                                  f"instances); retry after the Retry-After seconds or poll GET /volumes/"
                                  f"{job.id} until its state is 'ready'", retry_after=1)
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
            return m if age < Dicomweb.FAILED_KEPT_S else None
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
        self.id = marker["id"]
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
            if m is not None and m.get("state") == "storing":
                return  # done: the caller looks in the store again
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


class SourceGate:
    """The route requests (searches, access checks) in progress to one source: at most `limit` at once,
    the others wait up to `wait_s` for a slot (holding no thread) and are then refused with 503; and how
    the source answered lately, for /readyz."""

    RECENT_S = 60.0  # a timeout or a refusal this recent (and no answer since) makes the source degraded

    def __init__(self, name: str, limit: int, wait_s: float) -> None:
        self.name, self.limit, self.wait_s = name, limit, wait_s
        self.in_flight = 0
        self.waiting = 0
        self._sem: anyio.Semaphore | None = None  # made in the event loop, on first use
        self._lock = threading.Lock()  # outcomes also come from fetch threads
        self._last_ok = 0.0
        self._last_trouble: tuple[float, str] | None = None

    @asynccontextmanager
    async def slot(self):
        if self._sem is None:
            self._sem = anyio.Semaphore(self.limit)
        acquired = False
        self.waiting += 1
        try:
            with anyio.move_on_after(self.wait_s):
                await self._sem.acquire()
                acquired = True
        finally:
            self.waiting -= 1
        if not acquired:
            self.outcome(503)
            raise DicomwebError(503, f"source {self.name!r} has {self.limit} requests in progress, its limit "
                                     f"(VOXLIGHT_DICOMWEB_SOURCE_CONCURRENCY), and none ended within "
                                     f"{self.wait_s:g} s; retry later", retry_after=5)
        self.in_flight += 1
        try:
            yield
        finally:
            self.in_flight -= 1
            self._sem.release()

    def outcome(self, status: int | None) -> None:
        """How a request to the source ended: None answered; 503 (no slot), 502 (unreachable, broken)
        or 504 (too slow) trouble; anything else is an answer about the request, not the source."""
        now = time.monotonic()
        with self._lock:
            if status is None or status not in (502, 503, 504):
                self._last_ok = now
            else:
                why = {503: "at its concurrency limit", 504: "not answering in time"}.get(status, "failing")
                self._last_trouble = (now, why)

    def health(self) -> dict:
        now = time.monotonic()
        with self._lock:
            trouble = self._last_trouble
            recent = trouble is not None and trouble[0] > self._last_ok and now - trouble[0] < self.RECENT_S
        out = {"state": "degraded" if recent or self.waiting else "ok", "in_flight": self.in_flight,
               "waiting": self.waiting, "limit": self.limit}
        if out["state"] == "degraded":
            out["detail"] = trouble[1] if recent else "at its concurrency limit"
        return out


async def unless_hung_up(conn, work):
    """Await `work` (a coroutine); when the client of the HTTP request `conn` hangs up first, cancel it
    (its PACS request ends with it) and raise ClientGone.  A request whose body is unread is not
    watched (watching reads it)."""
    from .frames import ClientGone, _disconnected

    bodyless = conn is not None and conn.scope["type"] == "http" and not (
        conn.headers.get("transfer-encoding") or conn.headers.get("content-length", "0") not in ("", "0"))
    if not bodyless:
        return await work
    task = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_disconnected(conn))
    try:
        await asyncio.wait({task, watcher}, return_when=asyncio.FIRST_COMPLETED)
    except asyncio.CancelledError:
        task.cancel()
        raise
    finally:
        watcher.cancel()
    if task.done():
        return task.result()
    task.cancel()
    await asyncio.gather(task, return_exceptions=True)
    raise ClientGone()


class Dicomweb:
    """The sources, the fetches in progress and the passthrough check cache of one app."""

    FAILED_KEPT_S = 900.0

    def __init__(self, settings, store, metrics=None) -> None:
        self.settings = settings
        self.store = store
        self.metrics = metrics
        self.sources = load_sources(settings.dicomweb_sources, settings.dicomweb_sources_file)
        self._jobs: dict[str, FetchJob] = {}
        self.markers = FetchMarkers(store.data_dir, stale_s=2 * settings.dicomweb_timeout_s + 5)
        self._lock = threading.Lock()
        self._checks: dict[tuple, tuple[float, DicomwebError | None]] = {}
        self._threads: list[threading.Thread] = []
        self.limits = AnswerLimits(qido=settings.dicomweb_max_qido_bytes,
                                   metadata=settings.dicomweb_max_metadata_bytes)
        self.gates = {name: SourceGate(name, settings.dicomweb_source_concurrency, settings.dicomweb_timeout_s)
                      for name in self.sources}
        self._fetch_slots = {name: threading.BoundedSemaphore(settings.dicomweb_fetches_per_source)
                             for name in self.sources}
        if self.sources:  # import the decoders now, not in the first fetch a viewer waits for
            import pydicom.pixels  # noqa: F401

            from ..render_process import _release_large_frees

            # A PACS's answers are read up to their limits (tens of MB) and let go when refused: with
            # glibc's rising mmap threshold they came from the heap and stayed (RSS +52 MB after a
            # 32 MiB instance flood); with a fixed one they go back to the system when freed.
            _release_large_frees()

    # --- sources and clients
    def source(self, name: str) -> Source:
        src = self.sources.get(name)
        if src is None:
            known = ", ".join(sorted(self.sources)) or "none are configured (VOXLIGHT_DICOMWEB_SOURCES)"
            raise DicomwebError(404, f"unknown DICOMweb source {name!r}; configured sources: {known}")
        return src

    def client(self, source: Source, credential: str | None) -> PacsClient:
        if source.passthrough and not credential:
            raise DicomwebError(401, f"source {source.name!r} forwards your own credentials to the PACS: send "
                                     f"them in the {PACS_AUTH_HEADER} header (or Authorization when voxlight "
                                     f"has no API key of its own)")
        return PacsClient(source, credential, timeout=self.settings.dicomweb_timeout_s, limits=self.limits,
                          parallel=self.settings.dicomweb_parallel)

    async def request(self, conn, source: Source, credential: str | None, call):
        """A route's request to a source, `await call(client)`: through the source's gate (its
        concurrency limit), and cancelled when the client of `conn` hangs up."""
        client = self.client(source, credential)
        gate = self.gates[source.name]

        async def through_gate():
            async with gate.slot():
                try:
                    found = await call(client)
                except DicomwebError as exc:
                    gate.outcome(exc.status)
                    raise
                gate.outcome(None)
                return found

        return await unless_hung_up(conn, through_gate())

    def readiness(self) -> dict:
        """What /readyz adds: each source's state; `degraded` names those timing out or at their limit
        (the service still renders, so it stays ready)."""
        if not self.sources:
            return {}
        states = {name: gate.health() for name, gate in self.gates.items()}
        bad = [f"DICOMweb source {n!r} is {h['detail']}" for n, h in states.items() if h["state"] != "ok"]
        return {"dicomweb": states, **({"degraded": "; ".join(bad)} if bad else {})}

    # --- access
    async def check_access(self, conn, source: Source, study: str, series: str, credential: str | None) -> None:
        """For a passthrough source: does the PACS show this series to this caller? (cached)"""
        if not source.passthrough:
            return
        if not credential:
            self.client(source, None)  # raises the 401 that says what to send
        key = (source.name, study, series, hashlib.sha256(credential.encode()).hexdigest())
        now = time.monotonic()
        hit = self._checks.get(key)
        if hit is not None and hit[0] > now:
            self._count_check(source, "cached")
            if hit[1] is not None:
                raise hit[1]
            return
        try:
            found = await self.request(conn, source, credential,
                                       lambda c: c.search_series(study, {"SeriesInstanceUID": series}, ["0020000E"]))
            err = None if any(_value(m, "0020000E") == series for m in found) else \
                DicomwebError(403, f"the PACS of source {source.name!r} does not show you this series")
        except DicomwebError as exc:
            if exc.status == 404:
                err = DicomwebError(403, f"the PACS of source {source.name!r} does not show you this series")
            elif exc.status in (401, 403):
                err = exc
            else:
                raise  # the PACS is down or broken: not an answer about the caller, not cached
        if len(self._checks) > 4096:
            self._checks = {k: v for k, v in self._checks.items() if v[0] > now}
        self._checks[key] = (now + self.settings.dicomweb_auth_cache_s, err)
        self._count_check(source, "denied" if err else "allowed")
        if err is not None:
            raise err

    async def check_volume_access(self, conn, meta: dict, credential: str | None) -> None:
        """The passthrough check for a stored volume that came from a DICOMweb source."""
        info = meta.get("dicomweb") if isinstance(meta, dict) else None
        if not info:
            return
        src = self.sources.get(info.get("source"))
        if src is None:
            if info.get("passthrough"):
                raise DicomwebError(403, "this volume came from a DICOMweb source that is no longer configured; "
                                         "its access cannot be checked")
            return
        await self.check_access(conn, src, info["study"], info["series"], credential)

    def restricted(self, meta: dict) -> bool:
        """True for volumes that only callers the PACS accepts may see (left out of GET /volumes)."""
        info = meta.get("dicomweb") if isinstance(meta, dict) else None
        if not info:
            return False
        src = self.sources.get(info.get("source"))
        return bool(info.get("passthrough")) if src is None else src.passthrough

    def _count_check(self, source: Source, result: str) -> None:
        if self.metrics is not None:
            self.metrics.dicomweb_checks.labels(source.name, result).inc()

    # --- fetches
    def job(self, vid: str):
        """The fetch of a volume not stored yet: this replica's FetchJob, another replica's
        RemoteFetch (from its marker), or None."""
        with self._lock:
            job = self._jobs.get(vid)
        return job if job is not None else self._remote(vid)

    def _remote(self, vid: str) -> RemoteFetch | None:
        m = self.markers.read(vid)
        src = self.sources.get((m or {}).get("dicomweb", {}).get("source"))
        return RemoteFetch(m, src, self.markers) if m is not None and src is not None else None

    def open(self, source: Source, study: str, series: str, credential: str | None):
        """The stored record, or the fetch job (a new one unless one runs): (record | None, job | None, created).

        Blocking (reads the data directory): call from a worker thread.
        """
        vid = volume_id(source.name, study, series)
        rec = self.store.lookup(vid)
        if rec is not None:
            return rec, None, False
        with self._lock:
            now = time.time()
            for k in [k for k, j in self._jobs.items()
                      if j.state != "fetching" and now - (j.finished or now) > self.FAILED_KEPT_S]:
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
            client = self.client(job.source, credential)
            rec = self._fetch(job, client)
            job.finish()  # served from memory from now on; written to disk next (not on the viewer's path)
            self.gates[job.source.name].outcome(None)
            self.markers.write(job, "storing")
            self.store.persist_fetched(rec)
            self.markers.remove(job.id)
        except DicomwebError as exc:
            outcome = "failed"
            self.gates[job.source.name].outcome(exc.status)
            job.finish(exc.status, exc.detail)
        except _Cancelled:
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
        slot, limit = self._fetch_slots[job.source.name], self.settings.dicomweb_fetches_per_source
        while not slot.acquire(timeout=0.5):
            self.markers.write(job)  # waiting, alive
            if job.cancel.is_set():
                raise _Cancelled()
            if time.monotonic() > deadline:
                raise DicomwebError(503, f"source {job.source.name!r} has {limit} series fetches in progress, its "
                                         f"limit (VOXLIGHT_DICOMWEB_FETCHES_PER_SOURCE); open the series again "
                                         f"later", retry_after=10)
        job.slot = slot

    def _fetch(self, job: FetchJob, client: PacsClient) -> None:
        import pydicom

        from ..io.dicom import SliceStack, build_volume, decode_slice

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
        if plan.voxels > self.store.max_voxels:
            raise DicomwebError(413, f"the series has {plan.voxels} voxels {[plan.cols, plan.rows, plan.n]}; "
                                     f"the limit is {self.store.max_voxels}")
        job.total = plan.n
        job.enter("instances")
        self.markers.write(job)
        stack = SliceStack(plan.n, plan.rows, plan.cols)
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
            job.count(len(part))

        pool = ThreadPoolExecutor(s.dicomweb_parallel, thread_name_prefix=f"dw-{job.id[3:11]}")
        try:
            pending = {pool.submit(one, k) for k in range(plan.n)}
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_EXCEPTION)
                self.markers.write(job)  # progress, and a heartbeat for the other replicas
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
        job.enter("building")
        try:
            volume = build_volume(plan, stack.data, "dicomweb")
        except VolumeError as exc:
            raise DicomwebError(422, f"the series is not a volume: {_unprefixed(exc)}") from None
        del stack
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


def _value(meta: dict, tag: str):
    v = (meta.get(tag) or {}).get("Value") or [None]
    return v[0]


def qido_value(meta: dict, tag: str):
    """One attribute of a QIDO result (DICOM JSON): the first value, person names as text."""
    v = _value(meta, tag)
    if isinstance(v, dict):  # PN
        return v.get("Alphabetic") or v.get("Ideographic") or ""
    return v


def qido_values(meta: dict, tag: str) -> list:
    return list((meta.get(tag) or {}).get("Value") or [])


def caller_credential(conn, api_key: str | None) -> str | None:
    """The caller's PACS credential for a passthrough source: X-PACS-Authorization, else Authorization
    (when the service has no API key of its own, which would occupy it), else ?pacs_auth= (WebSocket and
    <img> URLs, which cannot carry headers)."""
    v = conn.headers.get(PACS_AUTH_HEADER.lower())
    if not v and not api_key:
        v = conn.headers.get("authorization")
    if not v:
        v = conn.query_params.get(PACS_AUTH_QUERY)
    return v.strip() if v and v.strip() else None
