"""``POST /segment``: one scan in, one label per point out (SPEC "HTTP").

The route only negotiates, decodes, calls :meth:`LidarSegService.segment` and encodes. The raw
body is read once as bytes and decoded without a copy; all CPU work runs in the threadpool so
the event loop keeps accepting requests.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from app.api.deps import ServiceDep
from app.api.metrics import POINTS, observe_stages, request_state
from app.api.schemas import SCAN_REQUEST_BODY, SegmentJSON, error_responses
from app.formats import decode_scan, format_for_media_type
from app.pipeline.routing import RoutingDecision
from app.pipeline.segmenter import SegmentResult
from app.profiles import EgoBox
from app.service import LidarSegService

router = APIRouter(tags=["segment"])

OCTET = "application/octet-stream"
JSON = "application/json"
NPY = "application/x-npy"
#: Response representations, the default first.
RESPONSE_TYPES: tuple[str, ...] = (OCTET, JSON, NPY)
#: The per-point ``Accept: application/x-npy`` record: RELLIS id, ρ̂ and α (NaN = not computed).
FEATURES_DTYPE = np.dtype([("label", "<u4"), ("reflectivity", "<f4"), ("alpha", "<f4")])
#: The same with ``xyz=true``: the decoded coordinates too (metres), e.g. for the viewer, which
#: cannot parse PLY/PCD itself.
FEATURES_XYZ_DTYPE = np.dtype([*FEATURES_DTYPE.descr, ("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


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


@dataclass
class _Encoded:
    content: bytes
    media_type: str
    result: SegmentResult
    decision: RoutingDecision
    timing_ms: dict[str, float]


def _features_npy(result: SegmentResult, xyz: np.ndarray | None = None) -> bytes:
    """(N,) structured npy of label u4, reflectivity f4 (ρ̂), alpha f4 (rad); NaN = not computed.

    With ``xyz`` ((N, 3) f32 metres, the decoded scan) also fields x, y, z.
    """
    rec = np.empty(result.labels.shape[0], dtype=FEATURES_DTYPE if xyz is None
                   else FEATURES_XYZ_DTYPE)
    rec["label"] = result.labels
    rec["reflectivity"] = result.features.reflectivity
    rec["alpha"] = result.features.alpha
    if xyz is not None:
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    buf = io.BytesIO()
    np.save(buf, rec, allow_pickle=False)
    return buf.getvalue()


def _run(
    service: LidarSegService,
    body: bytes,
    media_type: str,
    *,
    fields: str | None,
    sensor: str | None,
    intensity_scale: float | None,
    response_type: str,
    xyz: bool = False,
    ego_box: EgoBox | Literal["profile"] | None = "profile",
) -> _Encoded:
    """Decode, segment and encode one scan (CPU work: runs in the threadpool)."""
    t0 = time.perf_counter()
    scan = decode_scan(
        body, media_type, fields=fields, max_points=service.settings.max_points
    )
    t1 = time.perf_counter()
    result, decision = service.segment(scan, sensor=sensor, intensity_scale=intensity_scale,
                                       ego_box=ego_box)
    if response_type == NPY:
        _ = result.features.reflectivity  # α and ρ̂ of the fused path are computed on demand
    t2 = time.perf_counter()
    timing = {"decode": (t1 - t0) * 1e3, **result.features.timing_ms}
    timing["pipeline"] = (t2 - t1) * 1e3  # the whole service call, stages above included
    labels = result.labels.astype("<u4", copy=False)
    if response_type == JSON:
        doc = {
            "labels": labels.tolist(),
            "sensor": result.profile,
            "profile_version": result.version,
            "counts": result.counts,
            "timing_ms": {k: round(v, 3) for k, v in timing.items()},
            "intensity_scale": result.features.intensity_scale,
            "routing": decision.reason,
        }
        content = json.dumps(doc, separators=(",", ":")).encode()
    elif response_type == NPY:
        content = _features_npy(result, scan.xyz if xyz else None)
    else:
        content = labels.tobytes()
    timing["encode"] = (time.perf_counter() - t2) * 1e3
    return _Encoded(content, response_type, result, decision, timing)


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
        **error_responses(400, 404, 415, 422, 503),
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
) -> Response:
    media_type = scan_media_type(request.headers.get("content-type"))
    response_type = negotiate(request.headers.get("accept"))
    box = EgoBox.from_option(ego_box)  # before the body is read: a bad value costs no upload
    body = await request.body()
    out = await run_in_threadpool(
        _run,
        service,
        body,
        media_type,
        fields=fields,
        sensor=sensor,
        intensity_scale=intensity_scale,
        response_type=response_type,
        xyz=xyz,
        ego_box=box,
    )
    result = out.result
    n = int(result.labels.shape[0])
    state = request_state(request.scope)
    state["profile"] = result.profile
    state["points"] = n
    POINTS.labels(result.profile).inc(n)
    observe_stages(out.timing_ms)
    headers = {
        "X-Sensor-Profile": result.profile,
        "X-Profile-Version": str(result.version) if result.version is not None else "",
        "X-Intensity-Scale": _format_scale(result.features.intensity_scale),
        "X-Routing": out.decision.reason,
        "X-Points": str(n),
        "Server-Timing": ", ".join(f"{k};dur={v:.3f}" for k, v in out.timing_ms.items()),
        "Vary": "Accept",
    }
    return Response(out.content, media_type=out.media_type, headers=headers)
