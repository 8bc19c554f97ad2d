"""Access to volumes from `passthrough` sources: the caller's own credentials are forwarded, and such a
volume is served only to callers whose credentials the PACS accepts for that series (a cheap QIDO
request, its answer cached for VOXLIGHT_DICOMWEB_AUTH_CACHE_S)."""

from __future__ import annotations

import hashlib
import time
from typing import TYPE_CHECKING

from .client import first_value
from .errors import DicomwebError
from .sources import PACS_AUTH_HEADER, PACS_AUTH_QUERY, Source

if TYPE_CHECKING:
    from . import Dicomweb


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


class AccessChecks:
    """The passthrough checks of one app and the cache of the PACS's answers."""

    def __init__(self, pacs: "Dicomweb", settings, metrics=None) -> None:
        self.pacs = pacs
        self.settings = settings
        self.metrics = metrics
        self._checks: dict[tuple, tuple[float, DicomwebError | None]] = {}

    async def check(self, conn, source: Source, study: str, series: str, credential: str | None) -> None:
        """For a passthrough source: does the PACS show this series to this caller? (cached)"""
        if not source.passthrough:
            return
        if not credential:
            self.pacs.client(source, None)  # raises the 401 that says what to send
        key = (source.name, study, series, hashlib.sha256(credential.encode()).hexdigest())
        now = time.monotonic()
        hit = self._checks.get(key)
        if hit is not None and hit[0] > now:
            self._count_check(source, "cached")
            if hit[1] is not None:
                raise hit[1]
            return
        try:
            found = await self.pacs.request(
                conn, source, credential, lambda c: c.search_series(study, {"SeriesInstanceUID": series}, ["0020000E"]))
            err = None if any(first_value(m, "0020000E") == series for m in found) else \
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

    async def check_volume(self, conn, meta: dict, credential: str | None) -> None:
        """The passthrough check for a stored volume that came from a DICOMweb source."""
        info = meta.get("dicomweb") if isinstance(meta, dict) else None
        if not info:
            return
        src = self.pacs.sources.get(info.get("source"))
        if src is None:
            if info.get("passthrough"):
                raise DicomwebError(403, "this volume came from a DICOMweb source that is no longer configured; "
                                         "its access cannot be checked")
            return
        await self.check(conn, src, info["study"], info["series"], credential)

    def restricted(self, meta: dict) -> bool:
        """True for volumes that only callers the PACS accepts may see (left out of GET /volumes)."""
        info = meta.get("dicomweb") if isinstance(meta, dict) else None
        if not info:
            return False
        src = self.pacs.sources.get(info.get("source"))
        return bool(info.get("passthrough")) if src is None else src.passthrough

    def _count_check(self, source: Source, result: str) -> None:
        if self.metrics is not None:
            self.metrics.dicomweb_checks.labels(source.name, result).inc()
