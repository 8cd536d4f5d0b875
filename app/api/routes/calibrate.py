"""Admin refits from uploaded labelled scans: ``POST /calibrate/modes``, ``/fused`` and ``/q``.

Uploads are multipart forms. Parts are parsed by starlette's multipart parser with a per-part
byte limit enforced while the part streams in; file parts spool to temporary files that are
closed (and so deleted) when the request ends, whatever happens. Decoding and the fit itself
run in a child process (:mod:`app.api.refits`): a refit takes seconds to minutes, and the
worker must keep answering meanwhile.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from pathlib import PurePosixPath
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from app.api import SafeJSONResponse, refits
from app.api.deps import AdminDep, ServiceDep
from app.api.limits import describe_bytes
from app.api.metrics import show_profiles
from app.api.refits import RawPart, RefitJob
from app.api.routes.segment import OCTET, media_type_of
from app.api.schemas import (
    FusedRefit,
    ModesRefit,
    QRefit,
    error_responses,
    multipart_request_body,
)
from app.errors import (
    BadInput,
    InvalidParameter,
    NotFound,
    PayloadTooLarge,
    StoreWriteError,
    UnsupportedMediaType,
)
from app.formats import (
    EXTENSIONS,
    MEDIA_TYPE_ALIASES,
    MEDIA_TYPES,
    media_type_for_format,
)
from app.formats._common import as_clause, quoted
from app.service import LidarSegService, RefitKind

router = APIRouter(prefix="/calibrate", tags=["admin"], dependencies=[AdminDep])

MODE_PARTS: tuple[str, ...] = ("scan", "labels")
Q_PARTS: tuple[str, ...] = ("ouster_scan", "ouster_labels", "velodyne_scan", "velodyne_labels")
#: Generous caps on the number of parts, so a hostile form cannot open thousands of temp files.
MAX_FILES = 256
MAX_FIELDS = 16


class _LimitedMultiPartParser(MultiPartParser):
    """Starlette's parser with a byte limit on every part (files too), checked as it streams."""

    def __init__(self, *args: Any, part_limit: int, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._part_limit = part_limit
        self._part_bytes = 0
        #: The closing boundary was parsed (python-multipart's finalize does not check it).
        self.ended = False

    def on_end(self) -> None:
        self.ended = True
        super().on_end()

    def on_part_begin(self) -> None:
        self._part_bytes = 0
        super().on_part_begin()

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        self._part_bytes += end - start
        if self._part_bytes > self._part_limit:
            raise PayloadTooLarge(
                f"part {quoted(self._current_part.field_name)} exceeds the per-part limit of "
                f"{describe_bytes(self._part_limit)}; upload smaller files or raise "
                "LIDARSEG_MAX_PART_BYTES on the server"
            )
        super().on_part_data(data, start, end)


async def read_form(request: Request, part_limit: int) -> FormData:
    """Parse a multipart body (415 for any other content type, 400 when malformed)."""
    if media_type_of(request.headers.get("content-type")) != "multipart/form-data":
        raise UnsupportedMediaType(
            "calibration uploads must be sent as multipart/form-data with one file per part"
        )
    parser = _LimitedMultiPartParser(
        request.headers,
        request.stream(),
        max_files=MAX_FILES,
        max_fields=MAX_FIELDS,
        max_part_size=part_limit,
        part_limit=part_limit,
    )
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise BadInput(f"the multipart body is malformed: {as_clause(exc.message)}") from exc
    except OSError as exc:
        # Parts over 1 MiB spool to temporary files: a full or write-limited disk lands here
        # (the parser has closed, so deleted, what it spooled). The server's fault, not the
        # client's, but no model was touched.
        reason = os.strerror(exc.errno) if exc.errno else str(exc)
        raise StoreWriteError(
            f"the server could not buffer the upload on its disk ({reason}); nothing was "
            "changed, retry when the server has free space"
        ) from exc
    if not parser.ended:
        # A body cut short (a client that stopped sending, a truncated file) would otherwise
        # look like a form missing its later parts: a 422 about the wrong thing.
        await form.close()
        raise BadInput(
            "the multipart body ends before its closing boundary (--boundary--): the upload "
            "was cut short; send the whole body"
        )
    return form


def _display_name(upload: UploadFile) -> str:
    name = PurePosixPath((upload.filename or "").replace("\\", "/")).name
    return repr(name[:60]) if name else "without a filename"


def part_media_type(upload: UploadFile) -> str:
    """A scan part's media type: a specific part Content-Type, else its file extension."""
    declared = media_type_of(upload.content_type)
    if declared != OCTET and (declared in MEDIA_TYPES or declared in MEDIA_TYPE_ALIASES):
        return declared
    suffix = PurePosixPath((upload.filename or "").replace("\\", "/")).suffix.lower()
    if suffix in EXTENSIONS:
        return media_type_for_format(EXTENSIONS[suffix])
    if declared in ("", OCTET):
        return OCTET  # generic binary without a telling extension: KITTI float32 rows
    raise UnsupportedMediaType(
        f"scan part {_display_name(upload)} has content type {quoted(declared)}; send one of "
        f"{', '.join(sorted(MEDIA_TYPES))} or use a .bin/.npy/.ply/.pcd file name"
    )


def collect_sets(form: FormData, names: Sequence[str]) -> list[list[UploadFile]]:
    """The uploads grouped into complete sets of ``names``, in upload order (422 otherwise)."""
    expected = ", ".join(names)
    for key, value in form.multi_items():
        if key not in names:
            raise InvalidParameter(
                f"unexpected form part {quoted(key)}; this endpoint takes {expected}"
            )
        if not isinstance(value, UploadFile):
            raise InvalidParameter(
                f"form part {quoted(key)} must be a file upload (give it a filename)"
            )
    columns = {name: [v for v in form.getlist(name) if isinstance(v, UploadFile)] for name in names}
    counts = {name: len(col) for name, col in columns.items()}
    n_sets = max(counts.values())
    if n_sets == 0:
        raise InvalidParameter(f"the form has no file parts; upload one or more sets of {expected}")
    short = [name for name in names if counts[name] < n_sets]
    if short:
        have = ", ".join(f"{counts[name]} {name!r}" for name in names)
        raise InvalidParameter(
            f"incomplete upload: missing {', '.join(repr(s) for s in short)} parts (got {have}); "
            f"upload complete sets of {expected}, in order"
        )
    return [[columns[name][i] for name in names] for i in range(n_sets)]


async def _read_raw(
    request: Request, service: LidarSegService, sensor: str, names: Sequence[str]
) -> list[list[RawPart]]:
    """The uploaded parts of ``names`` sets, not decoded (404 first for an unknown profile)."""
    if not service.store.has_profile(sensor):
        # Fail before accepting megabytes of uploads for a profile that does not exist.
        raise NotFound(
            f"unknown sensor profile {quoted(sensor)}; see GET /profiles for the list"
        )
    form = await read_form(request, service.settings.max_part_bytes)
    try:
        return await form_parts(form, names)
    finally:
        await form.close()  # closes (and so deletes) the spooled temporary files


async def form_parts(form: FormData, names: Sequence[str]) -> list[list[RawPart]]:
    """Per set, the (name for messages, scan media type or None, bytes) of each of ``names``
    parts of a parsed form; the caller closes the form."""
    raw = []
    for parts in collect_sets(form, names):
        row: list[RawPart] = []
        for name, upload in zip(names, parts, strict=True):
            media = part_media_type(upload) if name.endswith("scan") else None
            row.append((_display_name(upload), media, await upload.read()))
        raw.append(row)
    return raw


async def _refit(
    request: Request, service: LidarSegService, kind: RefitKind, sensor: str, activate: bool,
    ontology: str = "rellis",
) -> SafeJSONResponse:
    """Read the uploads, decode and fit them in a child process (:mod:`app.api.refits`),
    publish the new version, answer 201. 503 at once when LIDARSEG_MAX_REFITS refits already
    run in this worker; a client that leaves before the fit is done gets nothing published
    (its child is killed)."""
    names = Q_PARTS if kind == "q" else MODE_PARTS
    request_id = str(getattr(request.state, "request_id", "") or "")
    with refits.slot(service.settings):
        raw = await _read_raw(request, service, sensor, names)
        bases = await run_in_threadpool(service.refit_bases, kind, sensor)
        job = RefitJob(kind, bases, raw, names, service.settings.max_points, ontology,
                       request_id)
        try:
            fitted = await refits.refit(service.settings, job, request.receive)
        except refits.RefitAbandoned as exc:
            return refits.abandoned_response(request_id, exc)
        body = await run_in_threadpool(
            functools.partial(service.publish_refit, kind, sensor, fitted, activate=activate))
    _after_publish(service)
    return SafeJSONResponse(body, status_code=201)


def _after_publish(service: LidarSegService) -> None:
    show_profiles({n: s.version for n, s in service.registry.serving().items()})


ActivateQuery = Annotated[bool, Query(description="make the new version serve immediately")]
SensorQuery = Annotated[str, Query(description="profile to refit")]


OntologyQuery = Annotated[
    Literal["rellis", "semantickitti"],
    Query(description="the label files' ids: RELLIS-3D (default) or SemanticKITTI (mapped to "
                      "RELLIS-3D ids, app/datasets/semantickitti.py)"),
]


#: What a refit can answer besides 201.
REFIT_ERRORS = error_responses(400, 401, 403, 404, 409, 415, 422, 503, 507)


@router.post("/modes", status_code=201, response_class=SafeJSONResponse,
             summary="Refit a profile's mode table from labelled scans",
             responses={201: {"model": ModesRefit}, **REFIT_ERRORS},
             openapi_extra=multipart_request_body(MODE_PARTS))
async def calibrate_modes(
    request: Request, service: ServiceDep, sensor: SensorQuery, activate: ActivateQuery = False,
    ontology: OntologyQuery = "rellis",
) -> SafeJSONResponse:
    return await _refit(request, service, "modes", sensor, activate, ontology)


@router.post("/fused", status_code=201, response_class=SafeJSONResponse,
             summary="Refit a profile's fused intensity+geometry classifier from labelled scans",
             responses={201: {"model": FusedRefit}, **REFIT_ERRORS},
             openapi_extra=multipart_request_body(MODE_PARTS))
async def calibrate_fused(
    request: Request, service: ServiceDep, sensor: SensorQuery, activate: ActivateQuery = False,
    ontology: OntologyQuery = "rellis",
) -> SafeJSONResponse:
    return await _refit(request, service, "fused", sensor, activate, ontology)


@router.post("/q", status_code=201, response_class=SafeJSONResponse,
             summary="Refit a profile's Q(r) from paired labelled Ouster/Velodyne scans",
             responses={201: {"model": QRefit}, **REFIT_ERRORS},
             openapi_extra=multipart_request_body(Q_PARTS))
async def calibrate_q(
    request: Request, service: ServiceDep, sensor: SensorQuery, activate: ActivateQuery = False
) -> SafeJSONResponse:
    return await _refit(request, service, "q", sensor, activate)
