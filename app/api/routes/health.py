"""Operations: liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request, Response

from app.api import SafeJSONResponse
from app.api.deps import OptionalServiceDep
from app.api.metrics import render
from app.api.schemas import ReadyBody

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_class=SafeJSONResponse, summary="Liveness: the process answers")
async def healthz() -> dict[str, str]:
    return {"status": "ok"}


def _not_ready_sentence(body: dict[str, Any]) -> str:
    profiles: dict[str, dict[str, Any]] = body.get("profiles", {})
    if not profiles:
        return "not ready: the model store has no profile with a version to serve"
    failing = [
        f"{name}: {p.get('error') or 'loading'}"
        for name, p in sorted(profiles.items())
        if p.get("serving") is None
    ]
    return "not ready: " + "; ".join(failing)


@router.get(
    "/readyz",
    response_class=SafeJSONResponse,
    summary="Readiness: every profile in the store serves its active version",
    responses={
        200: {"model": ReadyBody},
        503: {"model": ReadyBody, "description": "not ready; the body says which profile and why"},
    },
)
async def readyz(request: Request, service: OptionalServiceDep) -> SafeJSONResponse:
    # async (on the event loop, no threadpool hop): readiness must not queue behind anything.
    pipeline = getattr(request.app.state, "pipeline", None)
    if service is None or pipeline is None:
        return SafeJSONResponse(
            {"ready": False, "error": "not ready: the service is still starting", "profiles": {}},
            status_code=503,
        )
    ready, body = service.readiness()
    status = pipeline.status()
    body["pipeline"] = status
    if ready and status["ready"]:
        return SafeJSONResponse(body)
    if ready:
        error = "not ready: every pipeline slot is being restarted"
    else:
        error = _not_ready_sentence(body)
    return SafeJSONResponse({**body, "ready": False, "error": error}, status_code=503)


@router.get("/metrics", response_class=Response, summary="Prometheus text exposition",
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
async def metrics() -> Response:
    # On the event loop: /metrics never waits for a threadpool thread behind uploads.
    data, content_type = render()
    return Response(data, media_type=content_type)
