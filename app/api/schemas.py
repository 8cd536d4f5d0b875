"""OpenAPI documentation of what the routes really send and accept (``/openapi.json``).

Routes read their bodies themselves (raw scans, streamed multipart), so FastAPI cannot infer the
request bodies, and every error leaves through the handlers of :mod:`app.api.errors` as
``{"error": "<one sentence>"}``, not FastAPI's default ``{"detail": [...]}``. The models and
``responses=`` tables here make the schema say so; ``tests/hostile/test_schema_fuzz.py`` checks
the real server's answers against it with schemathesis.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from app.formats import MEDIA_TYPE_ALIASES, MEDIA_TYPES


class ErrorBody(BaseModel):
    """Every error response."""

    error: str = Field(description="one sentence saying what was wrong and what to do about it")


class SegmentJSON(BaseModel):
    """``POST /segment`` with ``Accept: application/json``."""

    model_config = ConfigDict(extra="allow")

    labels: list[int] = Field(description="one RELLIS-3D id per input point, 0 = no label")
    sensor: str
    profile_version: int | None
    counts: dict[str, int]
    timing_ms: dict[str, float]
    intensity_scale: float
    routing: str


class ProfileState(BaseModel):
    """One profile as ``/readyz`` reports it."""

    active: int | None
    serving: int | None
    error: str | None


class ReadyBody(BaseModel):
    """``GET /readyz``: 200 when ready, else 503 with ``error`` saying why."""

    ready: bool
    profiles: dict[str, ProfileState]
    #: Pipeline slots: mode ("process"/"thread"), slots, ready (slots serving), pids, replaced.
    pipeline: dict[str, Any] | None = None
    error: str | None = None


class ProfileSummary(BaseModel):
    model_config = ConfigDict(extra="allow")

    name: str
    versions: list[int]
    active: int | None
    serving: int | None
    error: str | None


class ProfileList(BaseModel):
    profiles: list[ProfileSummary]


class ActivateResult(BaseModel):
    name: str
    active: int | None
    serving: int | None


class ModesRefit(BaseModel):
    model_config = ConfigDict(extra="allow")

    sensor: str
    version: int
    active: bool
    modes: dict[str, float]
    report: dict[str, Any]


class FusedRefit(BaseModel):
    model_config = ConfigDict(extra="allow")

    sensor: str
    version: int
    active: bool
    classifier: str
    report: dict[str, Any]


class QRefit(BaseModel):
    model_config = ConfigDict(extra="allow")

    sensor: str
    version: int
    active: bool
    coefficients: list[float]
    domain: list[float]
    report: dict[str, Any]


ERROR_DESCRIPTIONS: dict[int, str] = {
    400: "malformed body (not a decodable scan, labels or multipart form)",
    401: "admin endpoint without a valid 'Authorization: Bearer <token>'",
    403: "admin endpoints are disabled: LIDARSEG_ADMIN_TOKEN is not set on the server",
    404: "unknown sensor profile, version or endpoint",
    408: "the request body did not arrive in time (LIDARSEG_BODY_TIMEOUT_S)",
    409: "another calibration of this profile is being published",
    413: "body, multipart part or scan over a configured limit",
    415: "unsupported content type, or a Content-Encoding other than identity",
    422: "invalid parameter or upload",
    500: "internal error; the body quotes the request id to look up in the server log",
    503: "not ready (the profile has no loaded version yet), or at capacity: the scan would "
         "wait longer than LIDARSEG_MAX_QUEUE_MS or its X-Deadline-Ms (with Retry-After)",
    507: "the model store refused the write; nothing was published",
}

#: Statuses any route can answer: bodies over the limit or content-encoded (all routes),
#: unexpected failures.
COMMON_ERRORS = (413, 415, 500)


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` entries: ``{"error": ...}`` bodies for ``codes`` and :data:`COMMON_ERRORS`.

    The JSON content is spelled out (not ``"model": ErrorBody``): FastAPI would file a model
    under the route's own media type, e.g. ``text/html`` for an HTML page, but errors are JSON
    whatever the route serves.
    """
    content = {"application/json": {"schema": ErrorBody.model_json_schema()}}
    return {
        code: {"description": ERROR_DESCRIPTIONS[code], "content": content}
        for code in sorted(set(codes) | set(COMMON_ERRORS))
    }


_BINARY = {"schema": {"type": "string", "format": "binary"}}

#: The ``requestBody`` of ``POST /segment``: one scan in any supported media type.
SCAN_REQUEST_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "one scan: KITTI float32 rows, .npy, PLY or PCD",
        "content": {mt: _BINARY for mt in (*MEDIA_TYPES, *MEDIA_TYPE_ALIASES)},
    }
}


def multipart_request_body(parts: tuple[str, ...]) -> dict[str, Any]:
    """The ``requestBody`` of a calibration upload: one or more files per part name, in sets."""
    files = {"type": "array", "items": {"type": "string", "format": "binary"}, "minItems": 1}
    return {
        "requestBody": {
            "required": True,
            "description": f"one or more complete sets of the file parts {', '.join(parts)}",
            "content": {
                "multipart/form-data": {
                    "schema": {
                        "type": "object",
                        "properties": {name: files for name in parts},
                        "required": list(parts),
                    }
                }
            },
        }
    }
