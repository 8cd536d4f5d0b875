"""``POST /segment``: one scan in, one label per point out (SPEC "HTTP").

The route only negotiates, admits and hands the body to a pipeline slot; decoding, segmenting
and encoding (:func:`app.api.jobs.run_job`) run in the slot (a child process by default,
:mod:`app.api.pipeline`), so no scan can stall the event loop. The admission
(:mod:`app.api.admission`) refuses at once, with 503 and ``Retry-After``, a scan that would wait
longer than ``LIDARSEG_MAX_QUEUE_MS`` (or the client's ``X-Deadline-Ms``) for a slot.
"""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, Response

from app.api.admission import Admission, parse_deadline_ms
from app.api.deps import ServiceDep
from app.api.jobs import (
    FEATURES_DTYPE,
    FEATURES_XYZ_DTYPE,
    JSON,
    NPY,
    OCTET,
    RequestBody,
    SegmentJob,
)
from app.api.metrics import QUEUE_SECONDS, REJECTED, observe_stages, points_of, request_state
from app.api.pipeline import Pipeline
from app.api.schemas import SCAN_REQUEST_BODY, SegmentJSON, error_responses
from app.errors import NotReady, Overloaded, RequestTimeout
from app.formats import format_for_media_type
from app.profiles import EgoBox

__all__ = ["FEATURES_DTYPE", "FEATURES_XYZ_DTYPE", "OCTET", "media_type_of", "negotiate", "router",
           "scan_media_type"]

router = APIRouter(tags=["segment"])

#: Response representations, the default first.
RESPONSE_TYPES: tuple[str, ...] = (OCTET, JSON, NPY)


def media_type_of(content_type: str | None) -> str:
    """The bare, lower-case media type of a Content-Type header value."""
    return (content_type or "").split(";", 1)[0].strip().lower()


def scan_media_type(content_type: str | None) -> str:
    """The scan media type of a request, or UnsupportedMediaType listing the supported ones.

    Checked before the body is read, so a wrong type costs no upload.
    """
    format_for_media_type(content_type or "")  # raises with the list of supported types
    return media_type_of(content_type)


def negotiate(accept: str | None) -> str:
    """The response media type for an ``Accept`` header (default octet-stream).

    Highest q wins, ties go to the type listed first; wildcards mean the default. An Accept
    naming only types we cannot produce also gets the default (RFC 9110 allows ignoring it).
    """
    best, best_q = OCTET, -1.0
    for item in (accept or "").split(","):
        media, *params = (p.strip() for p in item.split(";"))
        media = media.lower()
        q = 1.0
        for p in params:
            key, _, value = p.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        if media in ("*/*", "application/*"):
            media = OCTET
        if media in RESPONSE_TYPES and q > 0 and q > best_q:
            best, best_q = media, q
    return best


async def read_body(request: Request) -> RequestBody:
    """The request body as its chunks (the process pipeline copies them into shared memory
    without joining them first)."""
    chunks: list[bytes] = []
    n = 0
    async for chunk in request.stream():
        if chunk:
            chunks.append(chunk)
            n += len(chunk)
    return RequestBody(chunks, n)


def _format_scale(scale: float) -> str:
    return format(scale, ".10g")


@router.post(
    "/segment",
    summary="Label every point of one scan",
    response_class=Response,
    responses={
        200: {
            "description": "N little-endian uint32 labels (default), JSON or a features npy",
            "content": {
                OCTET: {"schema": {"type": "string", "format": "binary"}},
                JSON: {"schema": SegmentJSON.model_json_schema()},  # flat: no $refs
                NPY: {"schema": {"type": "string", "format": "binary"}},
            },
        },
        **error_responses(400, 404, 408, 415, 422, 503),
    },
    openapi_extra=SCAN_REQUEST_BODY,
)
async def segment(
    request: Request,
    service: ServiceDep,
    sensor: Annotated[
        str | None,
        Query(description="profile name; omitted: picked from the scan (see X-Routing)"),
    ] = None,
    fields: Annotated[
        str | None,
        Query(description="row layout of an octet-stream body, e.g. x,y,z,intensity,ring"),
    ] = None,
    intensity_scale: Annotated[
        float | None,
        Query(gt=0, allow_inf_nan=False,
              description="factor that brings the intensity to the profile's units"),
    ] = None,
    xyz: Annotated[
        bool,
        Query(description="with Accept: application/x-npy, also return the decoded x, y, z"),
    ] = False,
    ego_box: Annotated[
        str | None,
        Query(description="the vehicle's own returns, labelled 0: x_min,x_max,y_min,y_max,"
                          "z_min,z_max in metres (sensor frame), or 'none'; omitted: the "
                          "profile's box"),
    ] = None,
    min_confidence: Annotated[
        float | None,
        Query(ge=0, le=1, allow_inf_nan=False,
              description="points whose confidence (the fused model's top class probability) "
                          "is below this get label 0; omitted: the profile's own threshold"),
    ] = None,
    x_deadline_ms: Annotated[
        str | None,
        Header(alias="X-Deadline-Ms",
               description="whole milliseconds within which the answer is still useful: a "
                           "scan that cannot get a pipeline slot in time gets 503 at once"),
    ] = None,
) -> Response:
    media_type = scan_media_type(request.headers.get("content-type"))
    response_type = negotiate(request.headers.get("accept"))
    box = EgoBox.from_option(ego_box)  # before the body is read: a bad value costs no upload
    deadline_ms = parse_deadline_ms(x_deadline_ms)
    state = request_state(request.scope)
    admission: Admission | None = getattr(request.app.state, "admission", None)
    pipeline: Pipeline | None = getattr(request.app.state, "pipeline", None)
    if admission is None or pipeline is None:
        raise NotReady("the service is still starting; retry in a moment")
    if sensor is not None:
        # An unknown profile is a 404 before the upload (a client sending Expect:
        # 100-continue is never asked for it); the slot looks the profile up again.
        service.registry.get(sensor)
    try:
        # Refused before the body is read (uvicorn discards the unread rest and keeps the
        # connection): an overloaded worker spends no memory on the scans it turns away.
        ticket = admission.admit(deadline_ms)
    except Overloaded:
        REJECTED.labels("expected_wait").inc()
        raise
    try:
        # asyncio.timeout, not wait_for: wait_for reads the body in a task of its own.
        async with asyncio.timeout(service.settings.body_timeout_s):
            body = await read_body(request)
    except TimeoutError:
        admission.cancel(ticket)
        raise RequestTimeout(
            f"the request body did not arrive within {service.settings.body_timeout_s:g} s "
            "(LIDARSEG_BODY_TIMEOUT_S); send it in one go"
        ) from None
    except BaseException:
        admission.cancel(ticket)
        raise
    try:
        slot = await admission.acquire(ticket)
    except Overloaded:
        REJECTED.labels("waited").inc()
        raise
    finally:
        QUEUE_SECONDS.observe(ticket.waited_s)
    job = SegmentJob(
        media_type=media_type,
        response_type=response_type,
        fields=fields,
        sensor=sensor,
        intensity_scale=intensity_scale,
        xyz=xyz,
        ego_box=box,
        min_confidence=min_confidence,
        request_id=str(state.get("request_id", "")),
        versions=tuple((name, seg.version) for name, seg in service.registry.serving().items()
                       if seg.version is not None),
    )
    out = await pipeline.run(slot, body, job)
    del body
    n = out.points
    state["profile"] = out.profile
    state["points"] = n
    points_of(out.profile).inc(n)
    timing = {"queue": ticket.waited_s * 1e3, **out.timing_ms}
    observe_stages(out.timing_ms)
    headers = {
        "X-Sensor-Profile": out.profile,
        "X-Profile-Version": str(out.version) if out.version is not None else "",
        "X-Intensity-Scale": _format_scale(out.intensity_scale),
        "X-Routing": out.routing,
        "X-Points": str(n),
        "Server-Timing": ", ".join(f"{k};dur={v:.3f}" for k, v in timing.items()),
        "Vary": "Accept",
    }
    return Response(out.content, media_type=out.media_type, headers=headers)
