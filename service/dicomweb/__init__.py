"""Series from a PACS over DICOMweb: configured sources (`sources.py`), the client and multipart
parsing (`client.py`), fetches coordinated across replicas (`fetch.py`) and access checks (`access.py`).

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

import logging
from urllib.parse import urlsplit

from .access import AccessChecks, caller_credential
from .client import AnswerLimits, PacsClient, SourceGate, qido_value, qido_values, unless_hung_up
from .errors import DicomwebError
from .fetch import Fetches, series_verdict
from .sources import (PACS_AUTH_HEADER, SOURCE_PATTERN, UID_MAX, UID_PATTERN, Source, SourceConfigError,
                      load_sources, valid_uid, volume_id)

# what the rest of the service uses (the routes, deps, errors, app)
__all__ = ["Dicomweb", "DicomwebError", "PACS_AUTH_HEADER", "SOURCE_PATTERN", "Source", "SourceConfigError",
           "UID_MAX", "UID_PATTERN", "caller_credential", "qido_value", "qido_values", "series_verdict",
           "valid_uid", "volume_id"]


log = logging.getLogger("voxlight.service.dicomweb")


def describe_sources(sources: dict[str, Source]) -> str:
    """The configured sources for the start-up log: name, host and auth mode, never a credential
    (those come from the environment; a URL may hold none: sources.py)."""
    def host(url: str) -> str:
        u = urlsplit(url)
        return f"{u.scheme}://{u.hostname}" + (f":{u.port}" if u.port else "")

    return ", ".join(f"{s.name} ({host(s.url)}, auth {s.auth})" for s in sources.values()) or "none"


class Dicomweb:
    """The configured sources of one app, their clients and gates; its fetches (`fetches`) and its
    passthrough checks (`access`)."""

    def __init__(self, settings, store, metrics=None) -> None:
        self.settings = settings
        self.sources = load_sources(settings.dicomweb_sources, settings.dicomweb_sources_file)
        self.limits = AnswerLimits(qido=settings.dicomweb_max_qido_bytes,
                                   metadata=settings.dicomweb_max_metadata_bytes)
        self.gates = {name: SourceGate(name, settings.dicomweb_source_concurrency, settings.dicomweb_timeout_s)
                      for name in self.sources}
        self.fetches = Fetches(self, settings, store, metrics)
        self.access = AccessChecks(self, settings, metrics)
        log.info("DICOMweb sources: %s", describe_sources(self.sources))
        if self.sources:  # import the decoders now, not in the first fetch a viewer waits for
            import pydicom.pixels  # noqa: F401

            from ..render_process import release_large_frees

            # A PACS's answers are read up to their limits (tens of MB) and let go when refused: with
            # glibc's rising mmap threshold they came from the heap and stayed (RSS +52 MB after a
            # 32 MiB instance flood); with a fixed one they go back to the system when freed.
            release_large_frees()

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

    def shutdown(self, timeout: float = 10.0) -> None:
        self.fetches.shutdown(timeout)
