"""Refusing an overloaded /segment from its request head alone, before FastAPI sees it.

:class:`AdmissionGate` is a pure ASGI middleware (inside the body limit, so 413 and 415 still
come first): a ``POST /segment`` that the admission (:meth:`app.api.admission.Admission.
refusal`) would refuse now gets its 503 ``{"error"}`` with ``Retry-After`` here, without
routing, dependencies, validation or exception handlers. The route admits (or refuses)
everything that passes, so the gate only makes refusals cheaper; it never admits.

Measured (issue 15, 64 clients on one worker, 2 cores): refusals come in waves (the clients
refused together come back together, ``Retry-After`` being whole seconds), and the route's
refusal cost ~0.9 ms of the event loop each, so the last 503 of a wave of 60 waited tens of ms
behind the others. Here a refusal costs the middleware stack and one small write.

What the gate leaves to the route: a request whose ``Content-Type`` is not a scan type (415)
or whose ``X-Deadline-Ms`` does not parse (422) passes, so it still gets that error. Other
invalid parameters of a refused scan are reported once the client retries: a 503 comes
before the route's validation.

The connection stays open (keep-alive; uvicorn discards the unread body): closing it with
the body unread resets it, and an asyncio client (httpx) that is still writing the body then
never reads the 503 (measured: ``httpx.ReadError``).
"""

from __future__ import annotations

import json

from starlette.datastructures import Headers, State
from starlette.types import ASGIApp, Receive, Scope, Send

from app.api.admission import Admission, parse_deadline_ms
from app.api.metrics import REJECTED, ROUTE_PATH, count_error, request_state
from app.errors import LidarSegError, Overloaded
from app.formats import format_for_media_type

GATED_PATH = "/segment"


def refusal_for(admission: Admission, headers: Headers) -> Overloaded | None:
    """The admission's refusal of a scan with these request headers, or None (also when the
    route should answer it with another error)."""
    try:
        format_for_media_type(headers.get("content-type") or "")
        deadline_ms = parse_deadline_ms(headers.get("x-deadline-ms"))
    except LidarSegError:
        return None
    return admission.refusal(deadline_ms)


class AdmissionGate:
    """See the module docstring. ``state``: the application's state (``admission`` is set
    there by the lifespan; None before it, and then everything passes)."""

    def __init__(self, app: ASGIApp, state: State) -> None:
        self.app = app
        self.state = state

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST" and \
                scope["path"] == GATED_PATH:
            admission: Admission | None = getattr(self.state, "admission", None)
            refused = None if admission is None else refusal_for(admission, Headers(scope=scope))
            if refused is not None:
                request_state(scope)[ROUTE_PATH] = GATED_PATH  # for the request log/metrics
                REJECTED.labels("expected_wait").inc()
                count_error("overloaded")
                await _send_refusal(send, refused)
                return
        await self.app(scope, receive, send)


async def _send_refusal(send: Send, exc: Overloaded) -> None:
    body = json.dumps({"error": str(exc)}, separators=(",", ":")).encode()
    await send({
        "type": "http.response.start",
        "status": 503,
        "headers": [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(body)).encode()),
            (b"retry-after", str(exc.retry_after_s).encode()),
        ],
    })
    await send({"type": "http.response.body", "body": body})
