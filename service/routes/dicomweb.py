"""/dicomweb: browse a configured PACS (QIDO-RS) and open a series as a volume (WADO-RS).

Errors are DicomwebError, answered as JSON by the handler in `service.errors`:
404 unknown source/UIDs, 401/403 (passthrough: the PACS refused the caller),
413 too large, 422 not a volume, 502 the PACS failed or sent something broken,
503 the source is at its concurrency limit, 504 the PACS was too slow.
"""

from __future__ import annotations

from typing import Annotated

import anyio
from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse, Response

from ..deps import StateDep
from ..dicomweb import (PACS_AUTH_HEADER, SOURCE_PATTERN, UID_MAX, UID_PATTERN, DicomwebError,
                        caller_credential, qido_value, qido_values, series_verdict, valid_uid, volume_id)

router = APIRouter(prefix="/dicomweb", tags=["dicomweb"])

SourceName = Annotated[str, Path(pattern=SOURCE_PATTERN, description="a configured source's name (GET /dicomweb)")]
Uid = Annotated[str, Path(pattern=UID_PATTERN, max_length=UID_MAX, description="a DICOM UID (digits and dots)")]
Text = Annotated[str | None, Query(max_length=64, pattern=r"^[^\x00-\x1f]*$")]
DateQ = Annotated[str | None, Query(max_length=17, pattern=r"^([0-9]{8})?(-([0-9]{8})?)?$",
                                    description="YYYYMMDD or a range YYYYMMDD-YYYYMMDD")]

_STUDY_FIELDS = ["0020000D", "00080020", "00080030", "00081030", "00080050", "00100010", "00100020",
                 "00080061", "00201206", "00201208"]
_SERIES_FIELDS = ["0020000E", "00080060", "0008103E", "00200011", "00201209"]
_ERRORS = {404: {"description": "unknown source, study or series"},
           401: {"description": "passthrough source: the PACS did not accept the caller's credentials"},
           403: {"description": "passthrough source: the PACS denies the caller this series"},
           502: {"description": "the PACS failed, refused voxlight, or sent a broken or too large answer"},
           503: {"description": "the source is at its concurrency limit (VOXLIGHT_DICOMWEB_SOURCE_CONCURRENCY, "
                                "VOXLIGHT_DICOMWEB_FETCHES_PER_SOURCE); Retry-After"},
           504: {"description": "the PACS did not answer in time"}}


def _credential(request: Request, state) -> str | None:
    return caller_credential(request, state.settings.api_key)


@router.get("", summary="The configured DICOMweb sources (names and how they authenticate; no URLs)")
async def sources(state: StateDep) -> list[dict]:
    return [s.describe() for s in state.dicomweb.sources.values()]


@router.get("/{source}/studies", summary="Search a source's studies (QIDO-RS)", responses=_ERRORS,
            description="Filters are DICOM attribute keywords; `PatientName` and `StudyDescription` "
                        "take `*` wildcards. Each study lists its modalities and numbers of series "
                        "and instances.")
async def studies(source: SourceName, state: StateDep, request: Request,
                  PatientID: Text = None, PatientName: Text = None, StudyDate: DateQ = None,
                  AccessionNumber: Text = None, ModalitiesInStudy: Text = None, StudyDescription: Text = None,
                  StudyInstanceUID: Annotated[str | None, Query(pattern=UID_PATTERN, max_length=UID_MAX)] = None,
                  limit: Annotated[int, Query(ge=1, le=500)] = 50,
                  offset: Annotated[int, Query(ge=0)] = 0) -> list[dict]:
    src = state.dicomweb.source(source)
    filters = {k: v for k, v in {"PatientID": PatientID, "PatientName": PatientName, "StudyDate": StudyDate,
                                 "AccessionNumber": AccessionNumber, "ModalitiesInStudy": ModalitiesInStudy,
                                 "StudyDescription": StudyDescription,
                                 "StudyInstanceUID": StudyInstanceUID}.items() if v}
    found = await state.dicomweb.request(request, src, _credential(request, state),
                                         lambda c: c.search_studies(filters, _STUDY_FIELDS, limit, offset))
    return [{"study": qido_value(m, "0020000D"), "date": qido_value(m, "00080020"),
             "time": qido_value(m, "00080030"), "description": qido_value(m, "00081030"),
             "accession": qido_value(m, "00080050"), "patient_name": qido_value(m, "00100010"),
             "patient_id": qido_value(m, "00100020"), "modalities": qido_values(m, "00080061"),
             "series": qido_value(m, "00201206"), "instances": qido_value(m, "00201208")}
            for m in found if valid_uid(qido_value(m, "0020000D"))]


@router.get("/{source}/studies/{study}/series", summary="A study's series, and which are volumes (QIDO-RS)",
            responses=_ERRORS,
            description="`volume` says whether voxlight renders the series (`reason` when not: a projection "
                        "modality, a single image); `volume_id` is the id it has or will have (a series stored "
                        "already, uploaded or from another source: that volume's id), `state` is null until "
                        "it is opened.")
async def series(source: SourceName, study: Uid, state: StateDep, request: Request) -> list[dict]:
    src = state.dicomweb.source(source)
    found = await state.dicomweb.request(request, src, _credential(request, state),
                                         lambda c: c.search_series(study, {}, _SERIES_FIELDS))
    if not found:
        raise DicomwebError(404, f"the study was not found on source {src.name!r} (no series)")
    # a series without a valid UID is not one voxlight could open (nor put in a path)
    found = [m for m in found if valid_uid(qido_value(m, "0020000E"))]
    vids = [volume_id(src.name, study, qido_value(m, "0020000E")) for m in found]
    stored = await anyio.to_thread.run_sync(lambda: [state.store.stored_id(v) for v in vids])
    out = []
    for m, vid, stored_as in zip(found, vids, stored):
        modality, n = qido_value(m, "00080060"), qido_value(m, "00201209")
        n = int(n) if isinstance(n, (int, float)) or (isinstance(n, str) and n.isdigit()) else None
        why = series_verdict(modality, n)
        job = state.dicomweb.fetches.job(vid) if stored_as is None else None
        out.append({"series": qido_value(m, "0020000E"), "modality": modality,
                    "description": qido_value(m, "0008103E"), "number": qido_value(m, "00200011"),
                    "instances": n, "volume": why is None, "reason": why,
                    "volume_id": stored_as or vid,  # a series stored already under another id: that id
                    "state": "ready" if stored_as else job.state if job is not None else None})
    return sorted(out, key=lambda s: (s["number"] is None, s["number"] or 0))


@router.post("/{source}/studies/{study}/series/{series}", summary="Open a series as a volume",
             status_code=201, responses={
                 200: {"description": "already stored (or fetched by an earlier request): the volume record"},
                 201: {"description": "fetched within this request: the volume record"},
                 202: {"description": "fetching: the record with `state: fetching` and `progress`; poll "
                                      "GET /volumes/{id} (renders answer 503 + Retry-After until ready)"},
                 413: {"description": "the series exceeds the voxel or byte limit"},
                 422: {"description": "the series is not a volume (the detail says why)"}, **_ERRORS},
             description="The volume id is derived from the source and the two UIDs, so every viewer of a "
                         "series gets the same id, cache and replica. Concurrent requests for one series "
                         f"share one fetch. For a `passthrough` source send the PACS credentials in "
                         f"`{PACS_AUTH_HEADER}` (or `Authorization` when voxlight has no API key).")
async def open_series(source: SourceName, study: Uid, series: Uid, state: StateDep, request: Request,
                      wait: Annotated[float | None, Query(ge=0, le=120, description="seconds to wait for the "
                                                          "fetch before answering 202 (default "
                                                          "VOXLIGHT_DICOMWEB_OPEN_WAIT_S)")] = None):
    dw = state.dicomweb
    src = dw.source(source)
    cred = _credential(request, state)
    await dw.access.check(request, src, study, series, cred)
    record, job, created = await anyio.to_thread.run_sync(dw.fetches.open, src, study, series, cred)
    if job is not None:  # ours, joined, or run by another replica sharing the data directory
        await job.wait(state.settings.dicomweb_open_wait_s if wait is None else wait)
        # stored under job.volume_id, or (another replica's fetch found the series stored already)
        # under the id its alias names
        record = await anyio.to_thread.run_sync(state.store.stored, job.volume_id)
        if record is None and job.state == "failed":
            raise DicomwebError(job.status or 502, job.reason or "the fetch failed")
        if record is None and job.state == "ready":
            raise DicomwebError(404, f"volume {job.id!r} was deleted as it arrived; open the series again")
        if record is None:
            return JSONResponse(job.describe(), status_code=202, headers={"Location": f"/volumes/{job.id}",
                                                                           "Retry-After": "1"})
    return JSONResponse(record.describe(), status_code=201 if created else 200,
                        headers={"Location": f"/volumes/{record.id}"})


@router.get("/{source}/studies/{study}/series/{series}/thumbnail",
            summary="A series' thumbnail, from the PACS's rendered endpoint (WADO-RS)",
            responses={200: {"description": "the image the PACS rendered (JPEG, PNG or GIF)",
                             "content": {"image/jpeg": {}, "image/png": {}, "image/gif": {}}},
                       404: {"description": "unknown source, study or series, or the PACS offers no rendered "
                                            "image of the series (no thumbnail)"},
                       **{k: v for k, v in _ERRORS.items() if k != 404}},
            description="voxlight asks the PACS for `.../series/{series}/rendered?viewport=size,size` and passes "
                        "the image on, so a browser never talks to the PACS nor sees its credentials.")
async def thumbnail(source: SourceName, study: Uid, series: Uid, state: StateDep, request: Request,
                    size: Annotated[int, Query(ge=16, le=256, description="the image's largest edge in pixels")] = 96):
    dw = state.dicomweb
    src = dw.source(source)
    cred = _credential(request, state)
    await dw.access.check(request, src, study, series, cred)
    found = await dw.request(request, src, cred, lambda c: c.rendered(study, series, size))
    if found is None:
        raise DicomwebError(404, f"the PACS of source {src.name!r} offers no rendered image of this series")
    image, ctype = found
    return Response(image, media_type=ctype, headers={"Cache-Control": "private, max-age=300",
                                                      "X-Content-Type-Options": "nosniff"})
