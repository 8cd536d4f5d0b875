"""Exception handlers: every error leaves as ``{"error": "<one sentence>"}``, never a traceback.

The status of a domain error comes from the one table in :mod:`app.errors`
(:func:`app.errors.http_status`); nothing here duplicates it.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterable, Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match

from app.api.metrics import count_error
from app.errors import LidarSegError, Overloaded, Unauthorized, http_status

log = logging.getLogger("lidarseg.api")

_LOCATIONS = {"query": "query parameter", "path": "path parameter", "header": "header",
              "body": "body field", "cookie": "cookie"}


def error_kind(exc: BaseException) -> str:
    """``PayloadTooLarge`` -> ``payload_too_large`` (the ``kind`` label of the error counter)."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", type(exc).__name__).lower()


def _request_id(request: Request) -> str:
    return str(getattr(request.state, "request_id", "") or "unknown")


def error_response(
    status: int, message: str, headers: dict[str, str] | None = None,
    details: dict[str, Any] | None = None,
) -> JSONResponse:
    """``{"error": message}``, plus ``details`` (e.g. routing ``candidates``) when given."""
    return JSONResponse({"error": message, **(details or {})}, status_code=status,
                        headers=headers)


def _short(value: Any, limit: int = 40) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def validation_message(errors: Sequence[Any]) -> str:
    """One sentence naming each invalid parameter, from pydantic/FastAPI validation errors."""
    parts = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ())]
        where = _LOCATIONS.get(loc[0], loc[0]) if loc else "parameter"
        name = ".".join(loc[1:]) or "value"
        if err.get("type") == "missing":
            parts.append(f"{where} '{name}' is required")
            continue
        msg = str(err.get("msg", "is invalid"))
        msg = msg[:1].lower() + msg[1:]
        got = f" (got {_short(err['input'])})" if err.get("input") is not None else ""
        parts.append(f"{where} '{name}' is invalid: {msg}{got}")
    return "; ".join(parts) or "the request parameters are invalid"


def _flat_routes(routes: Sequence[Any]) -> Iterable[Any]:
    """The app's routes with included routers expanded, each matching its full path.

    Recent FastAPI (0.168 here) keeps an included router as one opaque route and exposes its
    routes, prefix applied, through ``iter_route_contexts`` (what its OpenAPI generation
    uses); older versions copy them flat into the app's route list.
    """
    try:
        from fastapi.routing import iter_route_contexts
    except ImportError:
        return routes
    return iter_route_contexts(routes)


def allowed_methods(request: Request) -> list[str]:
    """Every method some route of the app serves at the request's path, sorted.

    Starlette's 405 names only the methods of the *first* route whose path matched, so
    ``PUT /profiles`` said "allowed: GET" although ``POST /profiles`` (admin) exists too.
    Routes without a method list (mounts, websockets) are left out.
    """
    found: set[str] = set()
    for route in _flat_routes(request.app.router.routes):
        methods = getattr(route, "methods", None)
        if not methods:
            continue
        # A copy, so that the request's own scope stays as it is whatever a route adds to it.
        match, _ = route.matches(dict(request.scope))
        if match != Match.NONE:
            found.update(methods)
    if "GET" in found:
        found.add("HEAD")  # app.api.head answers it with the GET route
    return sorted(found)


def _path_served(request: Request, path: str) -> bool:
    """Whether some route of the app (with methods) matches ``path``."""
    scope = {**request.scope, "path": path}
    for route in _flat_routes(request.app.router.routes):
        if getattr(route, "methods", None) and route.matches(scope)[0] != Match.NONE:
            return True
    return False


def not_found_message(request: Request) -> str:
    """The 404 sentence; a path that differs from an endpoint by trailing slashes names it.

    The app does not redirect ``/healthz/`` to ``/healthz`` (Starlette's default builds the
    redirect from the request's ``Host`` header, so any client could make the service send a
    browser to a host of its choosing); it says where the endpoint is instead.
    """
    path = request.url.path
    stripped = path.rstrip("/")
    if stripped and stripped != path and _path_served(request, stripped):
        return (f"no endpoint at {path[:100]!r}; did you mean {stripped[:100]!r}? "
                "see /docs for the API")
    return f"no endpoint at {path[:100]!r}; see /docs for the API"


async def _domain_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, LidarSegError)
    status = http_status(exc)
    count_error(error_kind(exc))
    if isinstance(exc, Overloaded):
        # Load shedding working as designed (counted in lidarseg_rejected_total), not a fault.
        log.info("request %s refused: %s", _request_id(request), exc)
    elif status >= 500:
        # A failure of ours, described by a domain message (e.g. a corrupt model): log it.
        log.error("request %s failed: %s: %s", _request_id(request), type(exc).__name__, exc)
    headers: dict[str, str] = {}
    if isinstance(exc, Unauthorized):
        headers["WWW-Authenticate"] = 'Bearer realm="lidarseg admin"'
    if isinstance(exc, Overloaded):
        headers["Retry-After"] = str(exc.retry_after_s)
    if status in (408, 413):
        # The unread rest of the body makes the connection unusable for another request.
        headers["Connection"] = "close"
    details = getattr(exc, "details", None)
    return error_response(status, str(exc), headers or None,
                          details if isinstance(details, dict) else None)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    count_error("invalid_parameter")
    return error_response(422, validation_message(exc.errors()))


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    count_error(f"http_{exc.status_code}")
    headers = dict(exc.headers or {})
    if exc.status_code == 404:
        message = not_found_message(request)
    elif exc.status_code == 405:
        # No route with methods here (e.g. a 405 from the static files mount): keep its own.
        allowed = ", ".join(allowed_methods(request)) or headers.get("Allow", "")
        if allowed:
            headers["Allow"] = allowed
        message = f"method {request.method} is not allowed here; allowed: {allowed or 'none'}"
    else:
        message = exc.detail if isinstance(exc.detail, str) else "the request was refused"
    return error_response(exc.status_code, message, headers)


async def _client_gone(request: Request, exc: Exception) -> JSONResponse:
    # The client closed the connection (or broke the chunked framing, which uvicorn reports the
    # same way) before its body was complete: its mistake, not ours, so a 400 that it will
    # never read, counted and logged as such, with no traceback.
    count_error("client_disconnect")
    log.info("request %s: the client left before sending its whole body", _request_id(request))
    return error_response(400, "the connection closed before the whole body arrived; send the "
                          "body in full (Content-Length bytes, or complete chunks)")


async def _internal_error(request: Request, exc: Exception) -> JSONResponse:
    rid = _request_id(request)
    # An internal error may name its kind (app.formats.DecoderFailure: "decoder_failure"): a
    # decoder that failed on a body is a 500 like any bug, counted apart as a place to look.
    count_error(str(getattr(exc, "error_kind", "internal")))
    # The traceback goes to the log only; the client gets the id to quote (a pipeline child
    # logs its own traceback under the same id).
    log.error("request %s: unhandled %s", rid, type(exc).__name__, exc_info=exc)
    return error_response(
        500, f"internal error; see the server log (request id {rid})", {"X-Request-ID": rid}
    )


def install_error_handlers(app: FastAPI) -> None:
    """Register the handlers above on ``app``."""
    app.add_exception_handler(LidarSegError, _domain_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(ClientDisconnect, _client_gone)
    app.add_exception_handler(Exception, _internal_error)
