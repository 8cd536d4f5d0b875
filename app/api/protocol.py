"""Connection limits on the service itself: uvicorn's httptools protocol with limits.

uvicorn (0.57, checked in its source) has no limit on the size or number of request headers
with httptools (``h11_max_incomplete_event_size`` applies to the slower h11 parser only), no
timeout for a request head (its keep-alive timer stops at the first byte of the next request),
and no cap on open connections (``limit_concurrency`` still accepts every connection and
answers 503 after reading the head). Measured before this: 1,024 header lines of 1 MiB each were
answered 200 after growing the worker to 1.31 GB; connections idle after ``GET / HTTP/1.1``
lived forever, and 300 of them at a 256-file limit made the worker's store reload fail with
EMFILE. :class:`LimitedHttpToolsProtocol` adds, per worker process:

* a request head (request line + headers) larger than ``LIDARSEG_MAX_HEADER_BYTES`` or with
  more than ``LIDARSEG_MAX_HEADERS`` lines: 431 ``{"error"}`` and the connection is closed as
  soon as the limit is passed (the rest is never buffered);
* a head not complete ``LIDARSEG_HEAD_TIMEOUT_S`` after the connection opened (or after the
  previous response): 408 and close (a connection that sent nothing is just closed);
* at most ``LIDARSEG_MAX_CONNECTIONS`` open connections (by default 1,000 and never within 64
  of the process's file limit, so the store, the logs and the pipeline keep file descriptors):
  a new connection beyond it closes the open connection that has waited longest for a request
  head (idle keep-alive or slowloris), else it is refused with 503 and closed;
* a request the HTTP parser cannot read (a bad request line, header or chunk framing) is
  answered 400 ``{"error"}`` like every other refusal, not uvicorn's plain-text
  "Invalid HTTP request received.", and closed;
* a request sent with ``Expect: 100-continue`` (curl's default for bodies over 1 MiB) and
  answered before the app asked for its body (a 503 at capacity, a 401, a 413) gets
  ``Connection: close``: the client never sent the body, so the connection's framing is lost
  (uvicorn kept it open, the parser waiting for a body that never comes). Such a client gets
  its refusal without uploading the scan at all;
* the rest of a body refused early (answered before it arrived, e.g. a 503 to a client
  without ``Expect``) must arrive within ``LIDARSEG_HEAD_TIMEOUT_S`` too, else the connection
  is closed (it was only ever closed by the client).

The subclass hooks uvicorn's parser callbacks (``on_url``, ``on_header``,
``on_headers_complete``, ``on_body``, ``on_message_complete``, ``on_response_complete``);
``tests/hostile/test_connections.py`` checks them against the installed uvicorn.
"""

from __future__ import annotations

import asyncio
import functools
import json
import logging
import resource
import time
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol, RequestResponseCycle

log = logging.getLogger("lidarseg.connections")

#: File descriptors kept free below the process's limit (store reads, logs, pipeline pipes).
FD_RESERVE = 64
DEFAULT_MAX_CONNECTIONS = 1000

_REASONS = {400: b"Bad Request", 408: b"Request Timeout", 431: b"Request Header Fields Too Large",
            503: b"Service Unavailable"}


@dataclass(frozen=True)
class ConnectionLimits:
    max_header_bytes: int = 64 * 1024
    max_headers: int = 100
    head_timeout_s: float = 10.0
    max_connections: int = DEFAULT_MAX_CONNECTIONS


def effective_max_connections(configured: int | None) -> int:
    """``configured`` (or 1,000), lowered to stay ``FD_RESERVE`` below RLIMIT_NOFILE."""
    wanted = configured if configured is not None else DEFAULT_MAX_CONNECTIONS
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY:
        wanted = min(wanted, max(8, soft - FD_RESERVE))
    return wanted


@functools.lru_cache(maxsize=1)
def process_limits() -> ConnectionLimits:
    """The limits of this worker process, from the environment (Settings), read once."""
    from app.config import Settings

    s = Settings()
    return ConnectionLimits(
        max_header_bytes=s.max_header_bytes,
        max_headers=s.max_headers,
        head_timeout_s=s.head_timeout_s,
        max_connections=effective_max_connections(s.max_connections),
    )


def error_bytes(status: int, message: str) -> bytes:
    """A complete HTTP/1.1 response ``{"error": message}`` that closes the connection."""
    body = json.dumps({"error": message}, separators=(",", ":")).encode()
    return b"".join([
        b"HTTP/1.1 %d %s\r\n" % (status, _REASONS.get(status, b"Error")),
        b"content-type: application/json\r\n",
        b"content-length: %d\r\n" % len(body),
        b"connection: close\r\n\r\n",
        body,
    ])


class LimitedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with head size, header count, head timeout and connection
    limits (see the module docstring)."""

    limits: ConnectionLimits | None = None  # None: process_limits()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._limits = self.limits or process_limits()
        self._in_head = True  # waiting for (the rest of) a request head
        self._head_started = time.monotonic()
        self._head_raw = 0  # bytes received since the head started (upper bound of its size)
        self._head_bytes = 0  # bytes of the url and complete headers
        self._head_lines = 0
        self._refused = False
        self._message_complete = False  # the current request's body has been parsed
        self._head_timer: asyncio.TimerHandle | None = None
        self._drain_timer: asyncio.TimerHandle | None = None

    # ------------------------------------------------------------------ helpers
    def _refuse(self, status: int, message: str) -> None:
        """Answer ``status`` and close; ignore everything the peer sends from now on."""
        if self._refused:
            return
        self._refused = True
        self._cancel_head_timer()
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(error_bytes(status, message))
            self.transport.close()

    def _refuse_lingering(self, status: int, message: str) -> None:
        """Answer ``status``, end our side (FIN) and drop what the peer still sends until it
        closes or the head timeout passes. Closing at once with a body still arriving makes
        the kernel answer its bytes with a reset, which destroys the answer before the
        client reads it (measured: a 320 kB body after the head)."""
        if self._refused or self.transport is None or self.transport.is_closing():
            return
        self._refused = True
        self._cancel_head_timer()
        self.transport.write(error_bytes(status, message))
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self._cancel_drain_timer()
        self._drain_timer = self.loop.call_later(self._limits.head_timeout_s,
                                                 self.transport.close)

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._in_head = True
        self._head_started = time.monotonic()
        self._head_raw = self._head_bytes = self._head_lines = 0
        self._head_timer = self.loop.call_later(self._limits.head_timeout_s, self._head_timeout)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _cancel_drain_timer(self) -> None:
        if self._drain_timer is not None:
            self._drain_timer.cancel()
            self._drain_timer = None

    def _drain_timeout(self) -> None:
        """The rest of an already answered body did not arrive in time: nothing to answer."""
        self._drain_timer = None
        if not self._message_complete and self.transport is not None and \
                not self.transport.is_closing():
            self._refused = True
            self.transport.close()

    def _head_timeout(self) -> None:
        self._head_timer = None
        if not self._in_head or self.transport is None or self.transport.is_closing():
            return
        if self._head_raw == 0:
            self._refused = True
            self.transport.close()  # nothing sent at all: nobody to answer
            return
        self._refuse(408, f"the request head did not arrive within "
                          f"{self._limits.head_timeout_s:g} s (LIDARSEG_HEAD_TIMEOUT_S)")

    def _waiting_for_head(self) -> bool:
        return self._in_head and not self._refused and (
            self.cycle is None or self.cycle.response_complete)

    def _make_room(self) -> None:
        """Called with one connection too many: close the one that has waited longest for a
        request head, or refuse this one."""
        waiting = [p for p in self.connections
                   if isinstance(p, LimitedHttpToolsProtocol) and p is not self
                   and p._waiting_for_head()]
        if waiting:
            oldest = min(waiting, key=lambda p: p._head_started)
            oldest._refused = True
            oldest._cancel_head_timer()
            if oldest.transport is not None:
                oldest.transport.close()
            return
        log.warning("refusing a connection: %d open, the limit is %d (LIDARSEG_MAX_CONNECTIONS)",
                    len(self.connections), self._limits.max_connections)
        self._refuse(503, "the server has too many open connections; retry in a moment")

    # ------------------------------------------------------------------ asyncio protocol
    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()
        if len(self.connections) > self._limits.max_connections:
            self._make_room()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        self._cancel_drain_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return
        if self._in_head:
            self._head_raw += len(data)
        super().data_received(data)
        # A single huge header line is buffered by the parser until it ends: count raw bytes.
        if self._in_head and self._head_raw > self._limits.max_header_bytes:
            self._too_large()

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to a request its parser refuses (the parser's state is lost, so the
        connection is closed), in the service's error shape."""
        self._refuse(400, "the request is not valid HTTP/1.1 (its request line, a header or "
                          "the chunked framing is malformed); check the client")

    def _too_large(self) -> None:
        self._refuse(431, f"the request head exceeds {self._limits.max_header_bytes} bytes or "
                          f"{self._limits.max_headers} header lines (LIDARSEG_MAX_HEADER_BYTES, "
                          "LIDARSEG_MAX_HEADERS)")

    # ------------------------------------------------------------------ parser callbacks
    def on_url(self, url: bytes) -> None:
        if self._refused:
            return
        self._head_bytes += len(url)
        if self._head_bytes > self._limits.max_header_bytes:
            self._too_large()
            return
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        if self._refused:
            return
        self._head_bytes += len(name) + len(value) + 4
        self._head_lines += 1
        if self._head_bytes > self._limits.max_header_bytes or \
                self._head_lines > self._limits.max_headers:
            self._too_large()
            return
        super().on_header(name, value)

    def on_headers_complete(self) -> None:
        if self._refused:
            return
        self._in_head = False
        self._cancel_head_timer()
        if self._upgrade_with_body():
            # The parser takes every byte after an Upgrade head as the new protocol's, so the
            # app would see an empty body (a 1,600-byte scan got "the body is empty").
            self._refuse_lingering(400, "this server does not switch protocols: send the "
                                        "request without its Upgrade and Connection: Upgrade "
                                        "headers")
            return
        super().on_headers_complete()
        cycle = self.cycle
        if cycle is not None and cycle.waiting_for_100_continue:
            _close_if_answered_before_continue(cycle)

    def _upgrade_with_body(self) -> bool:
        """The head asks to switch protocols (``Connection: upgrade`` and ``Upgrade``) and
        announces a body. Without a body the request is served as plain HTTP/1.1 (no
        WebSocket endpoint here: uvicorn runs with ``ws="none"``)."""
        names = {n for n, _ in self.headers}
        connection = b",".join(v.lower() for n, v in self.headers if n == b"connection")
        if b"upgrade" not in names or b"upgrade" not in connection:
            return False
        return b"transfer-encoding" in names or any(
            n == b"content-length" and v.strip() not in (b"", b"0") for n, v in self.headers)

    def _unsupported_upgrade_warning(self) -> None:
        # uvicorn's own warning suggests installing a WebSocket library: no operator action
        # is due, the request is served (or refused above) as plain HTTP/1.1.
        log.info("ignored an Upgrade header: this server speaks HTTP/1.1 only")

    def on_body(self, body: bytes) -> None:
        if self._refused:
            return
        cycle = self.cycle
        if not cycle.body:
            # uvicorn appends each chunk to a bytearray (a copy) and ``receive`` copies that
            # out with ``bytes()`` (another). Starting from an empty ``bytes`` instead,
            # ``body += chunk`` keeps the chunk object itself and ``bytes(body)`` returns it:
            # the same message, two copies of every body byte fewer (measured: -0.4 ms of
            # worker CPU per 2 MiB OS1-64 scan). ``receive`` resets it to a bytearray.
            cycle.body = b""  # type: ignore[assignment]
        super().on_body(body)

    def on_message_begin(self) -> None:
        self._message_complete = False
        super().on_message_begin()

    def on_message_complete(self) -> None:
        if self._refused:
            return
        self._message_complete = True
        self._cancel_drain_timer()
        answered = self.cycle is not None and self.cycle.response_complete
        super().on_message_complete()
        if answered:
            # Answered before its body was read (e.g. a 503): the next head starts now.
            self._next_head()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self._message_complete:
            self._next_head()
        elif self.transport is not None and not self.transport.is_closing():
            # The rest of this request's body is still arriving (and being discarded); it
            # must not count as the next request's head, nor take forever.
            self._cancel_drain_timer()
            self._drain_timer = self.loop.call_later(self._limits.head_timeout_s,
                                                     self._drain_timeout)

    def _next_head(self) -> None:
        if self.transport is not None and not self.transport.is_closing() and \
                not self._refused and not self.pipeline:
            self._arm_head_timer()  # the next request's head has the same deadline


def _close_if_answered_before_continue(cycle: RequestResponseCycle) -> None:
    """Make ``cycle`` (a request with ``Expect: 100-continue``) close its connection when its
    response starts before the app asked for the body (uvicorn then never sends 100 Continue,
    and the client does not send the body). The app gets ``cycle.send`` when its task first
    runs, after this."""
    send = cycle.send

    async def send_closing(message: Any) -> None:
        if not cycle.response_started and cycle.waiting_for_100_continue:
            cycle.keep_alive = False  # uvicorn adds "connection: close" and closes after
        await send(message)

    cycle.send = send_closing  # type: ignore[method-assign]
