"""Requests to a PACS: the client (QIDO-RS searches, WADO-RS metadata and instances), each answer
streamed against a byte limit and a deadline; the multipart framing of an instance; the gate that
bounds one source's route requests; cancelling a request when its caller hangs up; DICOM JSON values.
"""

from __future__ import annotations

import asyncio
import email.message
import json
import logging
import ssl
import threading
import time
from contextlib import asynccontextmanager, contextmanager
from dataclasses import dataclass
from functools import lru_cache

import anyio
import httpx

from .errors import DicomwebError, FetchCancelled
from .sources import Source, valid_uid

# httpx logs every request URL (UIDs, query values: patient IDs) at info level.
for _name in ("httpx", "httpcore"):
    logging.getLogger(_name).setLevel(logging.WARNING)

ACCEPT_INSTANCE = 'multipart/related; type="application/dicom"; transfer-syntax=*'
ACCEPT_JSON = "application/dicom+json, application/json"
RENDERED_TYPES = ("image/jpeg", "image/png", "image/gif")  # what a thumbnail may be (never HTML or SVG)
ACCEPT_RENDERED = "image/jpeg"  # one type: Orthanc's DICOMweb plugin (1.7) answers a list with 400
RENDERED_MAX_BYTES = 1 << 20  # a thumbnail; a larger answer is not one
_PARSE_LIMITER = anyio.CapacityLimiter(2)  # large QIDO answers parsed at once, beside the event loop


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
            raise FetchCancelled()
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


class _NotAThumbnail(Exception):
    """A rendered image over RENDERED_MAX_BYTES."""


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

    async def rendered(self, study: str, series: str, size: int) -> tuple[bytes, str] | None:
        """The series' WADO-RS rendered image (`.../series/{uid}/rendered`) fitted in size x size pixels:
        (bytes, content type), or None where the PACS offers none (any answer but an image of
        RENDERED_TYPES within RENDERED_MAX_BYTES: a PACS without the endpoint, or one that sends
        something else). A refused passthrough credential is still the caller's 401/403."""
        deadline = time.monotonic() + self.timeout
        body = _Body(_limit(RENDERED_MAX_BYTES, _NotAThumbnail), deadline, self.timeout_error)
        with self._transport_errors():
            async with httpx.AsyncClient(headers=self._headers, follow_redirects=False, trust_env=False,
                                         verify=_tls()) as http:
                # the comma as it is: Orthanc does not decode a %2C in viewport=
                async with http.stream("GET", self.url(study, series, tail=f"/rendered?viewport={size},{size}"),
                                       headers={"Accept": ACCEPT_RENDERED},
                                       timeout=self._request_timeout(deadline)) as r:
                    ctype = r.headers.get("content-type", "").split(";")[0].strip().lower()
                    if r.status_code in (401, 403):
                        raise self.http_error(r.status_code, "the series")
                    if r.status_code != 200 or ctype not in RENDERED_TYPES:
                        return None
                    try:
                        body.start(r, self, "the series' rendered image")
                        async for chunk in r.aiter_bytes():
                            body.add(chunk)
                    except _NotAThumbnail:
                        return None
        return bytes(body.data), ctype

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
            raise FetchCancelled()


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
    from ..frames import ClientGone, _disconnected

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


def first_value(meta: dict, tag: str):
    """The first value of an attribute of a DICOM JSON data set, or None."""
    v = (meta.get(tag) or {}).get("Value") or [None]
    return v[0]


def qido_value(meta: dict, tag: str):
    """One attribute of a QIDO result (DICOM JSON): the first value, person names as text."""
    v = first_value(meta, tag)
    if isinstance(v, dict):  # PN
        return v.get("Alphabetic") or v.get("Ideographic") or ""
    return v


def qido_values(meta: dict, tag: str) -> list:
    return list((meta.get(tag) or {}).get("Value") or [])
