"""A load-generator client that sends ``Expect: 100-continue`` (as curl does for bodies over
1 MiB) and uploads a body only after the server's ``100 Continue``.

httpx writes a whole request body before it reads any answer, so against a worker at capacity
every 503 costs its client a 2 MiB upload first (the overload phase's *transport floor*: on
the 2-core development machine, 46-60 ms after the first second and 230-260 ms in the first
burst, with a server that does nothing but refuse). With ``Expect: 100-continue`` the worker
answers a refused scan from its head and closes the connection (``app/api/protocol.py``), and
the body is never sent.

The protocol state is h11's (the HTTP/1.1 library under httpx), over asyncio streams: one
keep-alive connection per client, reopened after a response that closes it.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass
from urllib.parse import urlsplit

import h11

READ_CHUNK = 1 << 16


@dataclass(frozen=True)
class Answer:
    """One response: status, headers (lower-case names) and body."""

    status: int
    headers: dict[str, str]
    body: bytes
    #: The body was uploaded (the server sent 100 Continue).
    uploaded: bool


class ExpectClient:
    """``POST`` with ``Expect: 100-continue`` on one connection to ``url`` (http only)."""

    def __init__(self, url: str) -> None:
        parts = urlsplit(url)
        if parts.scheme != "http" or parts.hostname is None:
            raise ValueError(f"an http:// URL with a host is needed, got {url!r}")
        self.host, self.port = parts.hostname, parts.port or 80
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._conn = h11.Connection(h11.CLIENT)

    async def _connect(self) -> None:
        await self.close()
        self._reader, self._writer = await asyncio.open_connection(self.host, self.port)
        self._conn = h11.Connection(h11.CLIENT)

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(OSError):
                await self._writer.wait_closed()
        self._reader = self._writer = None

    async def _next_event(self) -> h11.Event:
        assert self._reader is not None
        while True:
            event = self._conn.next_event()
            if isinstance(event, h11.Event):
                return event
            if event is h11.PAUSED:  # not after one request: a second answer came
                raise ConnectionError("the server sent more than one answer")
            self._conn.receive_data(await self._reader.read(READ_CHUNK))

    async def post(self, target: str, body: bytes, headers: dict[str, str]) -> Answer:
        """Send ``body`` to ``target`` once the server asks for it; the final answer.

        Raises OSError / h11.ProtocolError when the connection fails."""
        if self._writer is None or self._conn.our_state is not h11.IDLE:
            await self._connect()
        assert self._writer is not None
        head = [("Host", f"{self.host}:{self.port}"), ("Content-Length", str(len(body))),
                ("Expect", "100-continue"), *headers.items()]
        self._writer.write(self._conn.send(h11.Request(method="POST", target=target,
                                                       headers=head)))
        await self._writer.drain()
        uploaded = False
        response: h11.Response | None = None
        chunks: list[bytes] = []
        while True:
            event = await self._next_event()
            if isinstance(event, h11.InformationalResponse):
                if event.status_code == 100 and not uploaded:
                    uploaded = True
                    self._writer.write(self._conn.send(h11.Data(data=body)))
                    self._writer.write(self._conn.send(h11.EndOfMessage()))
                    await self._writer.drain()
            elif isinstance(event, h11.Response):
                response = event
            elif isinstance(event, h11.Data):
                chunks.append(bytes(event.data))
            elif isinstance(event, h11.EndOfMessage):
                break
            elif isinstance(event, h11.ConnectionClosed):
                raise ConnectionError("the server closed the connection without an answer")
        assert response is not None
        answer = Answer(response.status_code,
                        {k.decode().lower(): v.decode() for k, v in response.headers},
                        b"".join(chunks), uploaded)
        if self._conn.our_state is h11.DONE and self._conn.their_state is h11.DONE:
            self._conn.start_next_cycle()  # kept alive
        else:
            await self.close()  # answered before the body (or closing): a new connection
        return answer
