"""The errors of the DICOMweb package: the one answer type, and a fetch's cancellation."""

from __future__ import annotations


class DicomwebError(Exception):
    """A request about a DICOMweb series that cannot be served: `status` and `detail` are the answer."""

    def __init__(self, status: int, detail: str, retry_after: int | None = None) -> None:
        super().__init__(detail)
        self.status = status
        self.detail = detail
        self.retry_after = retry_after


class FetchCancelled(Exception):
    """The fetch was cancelled (the service shuts down, or a parallel request of it failed)."""
