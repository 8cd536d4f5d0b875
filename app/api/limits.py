"""Request body limits for every route, enforced before the application reads the body.

A pure ASGI middleware (no request object, no buffering): a declared ``Content-Length`` over the
limit is refused with 413 before a single body byte is read; a chunked body (no length) is
counted as it streams through ``receive`` and aborted with 413 as soon as it passes the limit.
Every 413 closes the connection (``Connection: close``): the rest of the body is never read.
A ``Content-Encoding`` other than ``identity``, or a ``Transfer-Encoding`` with a coding other
than ``chunked``, is refused with 415 the same way: a gzip body read as raw floats gave garbage
labels with a 200, and decoding it would need limits of its own.
"""

from __future__ import annotations

import json

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from app.api.metrics import count_error
from app.errors import PayloadTooLarge
from app.formats._common import quoted


class BodyTooLarge(PayloadTooLarge):
    """Raised from ``receive`` when a streamed body passes the limit (a domain 413)."""


def describe_bytes(n: int) -> str:
    """``67108864`` -> ``"64 MiB"`` (binary units, for limits in messages)."""
    for unit, size in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if n >= size:
            value = n / size
            return f"{value:.0f} {unit}" if value == int(value) else f"{value:.1f} {unit}"
    return f"{n} bytes"


def too_large_message(limit: int) -> str:
    return (
        f"the request body exceeds the limit of {describe_bytes(limit)} ({limit} bytes); "
        "send a smaller scan or raise LIDARSEG_MAX_BODY_BYTES on the server"
    )


async def send_json_error(send: Send, status: int, message: str) -> None:
    """Send a complete ``{"error": message}`` response with ``status``."""
    body = json.dumps({"error": message}, separators=(",", ":")).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                # The unread rest of the body makes the connection unusable for another request.
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def unsupported_encoding(value: str | None, allowed: tuple[str, ...] = ("identity",)) -> str | None:
    """The first coding of a ``Content-Encoding`` (or, with ``allowed`` widened,
    ``Transfer-Encoding``) value that is not in ``allowed``."""
    for token in (value or "").split(","):
        token = token.strip().lower()
        if token and token not in allowed:
            return token
    return None


#: Headers a request may carry once only (lower case, as ASGI gives them). Two Content-Type
#: headers were accepted, the first one winning: the same npy body was 4 points or 12 garbage
#: ones depending on their order, and a proxy taking the last one disagreed (audit).
SINGLE_VALUED = frozenset({b"host", b"content-type", b"content-length", b"authorization",
                           b"x-deadline-ms", b"expect"})


def repeated_header(raw: list[tuple[bytes, bytes]]) -> str | None:
    """The name of the first single-valued header that ``raw`` (ASGI headers) repeats."""
    seen: set[bytes] = set()
    for name, _ in raw:
        if name in SINGLE_VALUED:
            if name in seen:
                return name.decode("latin-1").title()
            seen.add(name)
    return None


class BodyLimitMiddleware:
    """Refuse request bodies larger than ``max_body_bytes`` with 413 ``{"error": ...}``."""

    def __init__(self, app: ASGIApp, max_body_bytes: int) -> None:
        if max_body_bytes <= 0:
            raise ValueError("max_body_bytes must be positive")
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        repeated = repeated_header(scope["headers"])
        if repeated is not None:
            count_error("bad_request")
            await send_json_error(
                send, 400,
                f"the request has more than one {repeated} header; send it once (a proxy and "
                "this service could otherwise read different values)",
            )
            return
        headers = Headers(scope=scope)
        coding = unsupported_encoding(",".join(headers.getlist("content-encoding")))
        # A transfer coding before "chunked" (e.g. "gzip, chunked") is a compressed body too:
        # the server only takes the chunks apart.
        transfer = unsupported_encoding(",".join(headers.getlist("transfer-encoding")),
                                        ("chunked",))
        if coding is not None or transfer is not None:
            count_error("unsupported_media_type")
            which = "Content-Encoding" if coding is not None else "Transfer-Encoding"
            await send_json_error(
                send, 415,
                f"{which} {quoted(coding or transfer or '', 40)} is not supported; send the "
                "body uncompressed (identity; chunked transfer is fine)",
            )
            return
        expect = headers.get("expect")
        if expect is not None and expect.strip().lower() not in ("", "100-continue"):
            # RFC 9110 §10.1.1: 100-continue is the one expectation defined; any other was
            # taken as met (a 200 to "Expect: 200-ok"), which a client may rely on.
            count_error("expectation_failed")
            await send_json_error(
                send, 417,
                f"Expect {quoted(expect, 40)} cannot be met; the one expectation this service "
                "knows is 100-continue (or send no Expect header)",
            )
            return
        declared = (headers.get("content-length") or "").strip()
        # ASCII digits only: str.isdigit() also accepts "²" and the like, which int() refuses.
        if declared.isascii() and declared.isdigit() and int(declared) > limit:
            count_error("payload_too_large")
            await send_json_error(send, 413, too_large_message(limit))
            return

        received = 0
        response_started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(too_large_message(limit))
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal response_started
            if message["type"] == "http.response.start":
                response_started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge as exc:
            # Normally the app's LidarSegError handler answers; this catches reads done outside
            # a route (nothing has been sent yet, so a clean 413 is still possible).
            if response_started:
                raise
            count_error("payload_too_large")
            await send_json_error(send, 413, str(exc))
