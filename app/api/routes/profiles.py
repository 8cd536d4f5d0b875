"""Profile inspection (open), registration, and activation / rollback (admin).

``POST /profiles`` takes the registration as JSON, or as multipart: a ``metadata`` part (that
JSON as a file) followed by labelled paired scans in ``/calibrate/q``'s parts, parsed with the
calibration uploads' per-part limits and spooling (:mod:`app.api.routes.calibrate`); the new
profile's Q(r) is then fitted on them (:mod:`app.sensors.onboarding`) in a child process, as a
refit is (:mod:`app.api.refits`), so a large upload cannot stall the worker.

Names and versions come from the URL: they are handed to the service, whose store accepts only
``[a-z0-9][a-z0-9-]*`` names and positive integer versions, so nothing here can reach a path
outside the model store (``..``, ``%2F``, ``1.5``, ``-1`` are all refused with 404 or 422).
"""

from __future__ import annotations

import contextlib
import functools
import json
from typing import Annotated, Any, cast

from fastapi import APIRouter, Path, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import FormData, UploadFile

from app.api import SafeJSONResponse, refits
from app.api.deps import AdminDep, ServiceDep
from app.api.metrics import show_profiles
from app.api.refits import ProfileJob, RawPart
from app.api.routes.calibrate import Q_PARTS, form_parts, read_form
from app.api.routes.segment import media_type_of
from app.api.schemas import ActivateResult, ProfileList, error_responses, multipart_request_body
from app.errors import BadInput, InvalidParameter, PayloadTooLarge
from app.sensors.documents import check_nesting
from app.service import LidarSegService, fit_profile
from app.store import parse_version

router = APIRouter(prefix="/profiles", tags=["profiles"])

NamePath = Annotated[str, Path(description="profile name, e.g. ouster-os1-64")]


@router.get("", response_class=SafeJSONResponse, summary="List the profiles of the model store",
            responses={200: {"model": ProfileList}, **error_responses(503)})
def list_profiles(service: ServiceDep) -> dict[str, Any]:
    return {"profiles": service.profiles_summary()}


#: Largest registration body: an Ouster metadata file is 2-10 kB, a VLS-128 YAML 30 kB.
MAX_REGISTRATION_BYTES = 2 << 20

_REGISTRATION_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["name", "from"],
    "properties": {
        "name": {"type": "string", "pattern": "^[a-z0-9][a-z0-9-]{0,62}$",
                 "description": "the new profile's name"},
        "from": {"type": "string", "description": "the profile whose models it inherits"},
        "ouster_metadata": {"type": "object",
                            "description": "the sensor's metadata JSON, as ouster-sdk reads it"},
        "velodyne_calibration": {"type": "string",
                                 "description": "the ROS velodyne driver's calibration YAML"},
    },
}


async def _registration(request: Request) -> dict[str, Any]:
    """The JSON object of a registration request (400 malformed, 413 too large, 422 shape)."""
    declared = request.headers.get("content-length", "")
    if declared.isdigit() and int(declared) > MAX_REGISTRATION_BYTES:
        raise PayloadTooLarge("a registration body is at most 2 MiB")
    body = bytearray()
    async for chunk in request.stream():
        body += chunk
        if len(body) > MAX_REGISTRATION_BYTES:
            raise PayloadTooLarge("a registration body is at most 2 MiB")
    return _registration_doc(bytes(body))


def _registration_doc(body: bytes) -> dict[str, Any]:
    """The registration object of a JSON body (the request's, or its ``metadata`` part)."""
    check_nesting(body, "registration body")
    try:
        doc = json.loads(body)
    except (ValueError, UnicodeDecodeError) as exc:
        # json's own reason (e.g. "Expecting value: line 1 column 1", or an integer too long
        # to convert), then what the body must be.
        reason = exc.msg if isinstance(exc, json.JSONDecodeError) else str(exc).split(";")[0]
        raise BadInput(f"the body is not valid JSON ({reason[:120]}); it must be a JSON object "
                       "{\"name\", \"from\", \"ouster_metadata\" | \"velodyne_calibration\"}"
                       ) from exc
    if not isinstance(doc, dict):
        raise InvalidParameter("the body must be a JSON object with name, from and "
                               "ouster_metadata or velodyne_calibration")
    unknown = sorted(set(doc) - {"name", "from", "ouster_metadata", "velodyne_calibration"})
    if unknown:
        raise InvalidParameter(f"unknown field(s) {', '.join(map(repr, unknown))}; expected "
                               "name, from, ouster_metadata or velodyne_calibration")
    for key in ("name", "from"):
        if not isinstance(doc.get(key), str):
            raise InvalidParameter(f"{key!r} must be a string")
    meta = doc.get("ouster_metadata")
    if meta is not None and not isinstance(meta, dict | str):
        raise InvalidParameter("ouster_metadata must be the metadata JSON object")
    cal = doc.get("velodyne_calibration")
    if cal is not None and not isinstance(cal, str):
        raise InvalidParameter("velodyne_calibration must be the calibration YAML as a string")
    return doc


async def _registration_with_pairs(
    request: Request, service: LidarSegService
) -> tuple[dict[str, Any], list[list[RawPart]]]:
    """A multipart registration: the ``metadata`` part (the JSON body, as a file), then sets
    of :data:`~app.api.routes.calibrate.Q_PARTS` (reference sensor as ``ouster_*``, the new
    sensor as ``velodyne_*``, as ``/calibrate/q`` takes them), not decoded. Parts are parsed
    and limited as every calibration upload is (:mod:`app.api.routes.calibrate`)."""
    settings = service.settings
    form = await read_form(request, settings.max_part_bytes)
    try:
        items = form.multi_items()
        metas = [v for k, v in items if k == "metadata"]
        if len(metas) != 1 or items[0][0] != "metadata":
            raise InvalidParameter(
                "a multipart registration starts with one 'metadata' part (the JSON body), "
                f"then sets of {', '.join(Q_PARTS)} parts")
        meta = metas[0]
        body = await meta.read() if isinstance(meta, UploadFile) else meta.encode()
        if len(body) > MAX_REGISTRATION_BYTES:
            raise PayloadTooLarge("a registration's metadata part is at most 2 MiB")
        doc = _registration_doc(body)
        rest = FormData([(k, v) for k, v in items if k != "metadata"])
        raw = await form_parts(rest, Q_PARTS)
    finally:
        await form.close()  # closes (and so deletes) the spooled temporary files
    return doc, raw


_REGISTRATION_PARTS = multipart_request_body(("metadata", *Q_PARTS))["requestBody"]["content"]


@router.post("", response_class=SafeJSONResponse, dependencies=[AdminDep], status_code=201,
             summary="Register a sensor: a new profile inheriting another profile's models",
             description="JSON body, or multipart with a `metadata` part (the JSON body) and "
             "labelled paired scans of the reference and the new sensor, on which the new "
             "profile's Q(r) is fitted instead of the default.",
             openapi_extra={"requestBody": {"required": True, "content": {
                 "application/json": {"schema": _REGISTRATION_SCHEMA},
                 **_REGISTRATION_PARTS}}},
             responses=error_responses(400, 401, 403, 409, 413, 415, 422, 503, 507))
async def create_profile(request: Request, service: ServiceDep) -> dict[str, Any]:
    raw: list[list[RawPart]] = []
    multipart = media_type_of(request.headers.get("content-type")) == "multipart/form-data"
    # Paired scans are fitted in a refit child: one of the worker's refit places (503 at once
    # beyond them), and nothing is registered when the client leaves before the fit is done.
    with refits.slot(service.settings) if multipart else contextlib.nullcontext():
        if multipart:
            doc, raw = await _registration_with_pairs(request, service)
        else:
            doc = await _registration(request)
        plan = await run_in_threadpool(functools.partial(
            service.plan_profile, doc["name"], doc["from"],
            ouster_metadata=doc.get("ouster_metadata"),
            velodyne_calibration=doc.get("velodyne_calibration"), with_pairs=bool(raw)))
        if raw:
            request_id = str(getattr(request.state, "request_id", "") or "")
            job = ProfileJob(plan, raw, Q_PARTS, service.settings.max_points, request_id)
            try:
                files, report = await refits.register(service.settings, job, request.receive)
            except refits.RefitAbandoned as exc:
                # A Response is sent as it is (FastAPI serialises only other return values).
                return cast("dict[str, Any]",
                            refits.abandoned_response(request_id, exc, "registration"))
        else:
            files, report = await run_in_threadpool(fit_profile, plan)
        result = await run_in_threadpool(service.publish_profile, plan, files, report)
    show_profiles({n: s.version for n, s in service.registry.serving().items()})
    return result


@router.get("/{name}", response_class=SafeJSONResponse,
            summary="Versions, active version and parameters of one profile",
            responses=error_responses(404, 422, 503))
def get_profile(name: NamePath, service: ServiceDep) -> dict[str, Any]:
    return service.profile_detail(name)


@router.get("/{name}/versions/{version}/report", response_class=SafeJSONResponse,
            summary="How and from what one version was fitted",
            responses=error_responses(404, 422, 503))
def get_report(
    name: NamePath,
    version: Annotated[str, Path(description="positive integer")],
    service: ServiceDep,
) -> dict[str, Any]:
    return service.report(name, parse_version(version))


@router.post("/{name}/activate", response_class=SafeJSONResponse, dependencies=[AdminDep],
             summary="Make an existing version active (rollback)",
             responses={200: {"model": ActivateResult},
                        **error_responses(401, 403, 404, 409, 422, 503, 507)})
def activate(
    name: NamePath,
    version: Annotated[str, Query(description="the version to serve (positive integer)")],
    service: ServiceDep,
) -> dict[str, Any]:
    # Parsed here (not as an int query) so every refusal uses the store's one sentence.
    result = service.activate(name, parse_version(version))
    show_profiles({n: s.version for n, s in service.registry.serving().items()})
    return result
