"""The httptools protocol subclass in process: a request body delivered in pieces reaches the
application byte for byte, and without the two copies uvicorn makes of it on its own
(:meth:`app.api.protocol.LimitedHttpToolsProtocol.on_body`)."""

from __future__ import annotations

import asyncio
from typing import Any

from uvicorn.config import Config
from uvicorn.server import ServerState

from app.api.protocol import ConnectionLimits, LimitedHttpToolsProtocol


class _Transport(asyncio.Transport):
    """Collects what the protocol writes."""

    def __init__(self) -> None:
        super().__init__()
        self.written = bytearray()
        self.closed = False

    def get_extra_info(self, name: str, default: Any = None) -> Any:
        return {"sockname": ("127.0.0.1", 8000), "peername": ("127.0.0.1", 5555)}.get(
            name, default)

    def write(self, data: bytes | bytearray | memoryview) -> None:
        self.written += data

    def is_closing(self) -> bool:
        return self.closed

    def close(self) -> None:
        self.closed = True

    def pause_reading(self) -> None:
        pass

    def resume_reading(self) -> None:
        pass


class _Recording(LimitedHttpToolsProtocol):
    """Remembers the body pieces the parser hands over."""

    limits = ConnectionLimits()

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.parsed: list[bytes] = []

    def on_body(self, body: bytes) -> None:
        self.parsed.append(body)
        super().on_body(body)


async def _post(pieces: list[bytes], read_between: bool) -> tuple[list[Any], list[bytes], bytes]:
    """POST ``b"".join(pieces)``, one ``data_received`` per piece; the application reads
    between pieces when ``read_between``, else only once all have arrived. Returns the
    application's ``http.request`` messages, the parser's body pieces and the response."""
    messages: list[Any] = []
    arrived = asyncio.Event()

    async def app(scope: Any, receive: Any, send: Any) -> None:
        if not read_between:
            await arrived.wait()
        while True:
            message = await receive()
            messages.append(message)
            if not message.get("more_body", False):
                break
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    config = Config(app=app, lifespan="off")
    config.load()
    protocol = _Recording(config=config, server_state=ServerState(), app_state={},
                          _loop=asyncio.get_running_loop())
    transport = _Transport()
    protocol.connection_made(transport)
    protocol.data_received(b"POST /segment HTTP/1.1\r\nhost: x\r\ncontent-length: %d\r\n\r\n"
                           % sum(map(len, pieces)))
    for piece in pieces:
        if read_between:
            await asyncio.sleep(0.01)
        protocol.data_received(piece)
    arrived.set()
    for _ in range(200):
        if transport.written:
            break
        await asyncio.sleep(0.01)
    protocol.connection_lost(None)
    return messages, protocol.parsed, bytes(transport.written)


def test_a_body_read_as_it_arrives_is_the_parsers_own_pieces() -> None:
    pieces = [bytes([i]) * 100_000 for i in range(1, 6)]
    messages, parsed, response = asyncio.run(_post(pieces, read_between=True))
    assert response.startswith(b"HTTP/1.1 204 ")
    assert b"".join(m["body"] for m in messages) == b"".join(pieces)
    assert messages[-1]["more_body"] is False
    chunks = [m["body"] for m in messages if m["body"]]
    assert len(chunks) == len(parsed) == len(pieces)
    # Not copied on the way: the very bytes objects the parser made.
    assert all(c is p for c, p in zip(chunks, parsed, strict=True))


def test_pieces_that_arrive_before_the_application_reads_come_as_one_message() -> None:
    messages, _, response = asyncio.run(_post([b"abc", b"def", b"ghi"], read_between=False))
    assert response.startswith(b"HTTP/1.1 204 ")
    assert [m["body"] for m in messages] == [b"abcdefghi"]
    assert type(messages[0]["body"]) is bytes and messages[0]["more_body"] is False
