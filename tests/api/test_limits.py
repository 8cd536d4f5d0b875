"""Body limit: 413 before reading an oversized declared body, and while streaming a chunked one."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path

from fastapi.testclient import TestClient
from starlette.types import Message, Receive, Scope, Send

from app.api.limits import BodyLimitMiddleware, describe_bytes
from app.main import create_app
from tests.api.helpers import OUSTER, assert_error, make_settings

LIMIT = 4096


def limited_client(store_dir: Path) -> TestClient:
    return TestClient(create_app(make_settings(store_dir, max_body_bytes=LIMIT)))


def test_content_length_over_the_limit_is_413(store_dir: Path) -> None:
    with limited_client(store_dir) as c:
        resp = c.post("/segment", params={"sensor": OUSTER}, content=b"\0" * (LIMIT + 16),
                      headers={"Content-Type": "application/octet-stream"})
        assert_error(resp, 413, contains="4 KiB")
        # Every route, even one that does not exist, and admin ones before authentication.
        assert_error(c.post("/nope", content=b"\0" * (LIMIT + 1)), 413)
        assert_error(c.post("/calibrate/modes", content=b"\0" * (LIMIT + 1)), 413)
        # At the limit: accepted (and then decoded: 4096 zero bytes are 256 points).
        ok = c.post("/segment", params={"sensor": OUSTER}, content=b"\0" * LIMIT,
                    headers={"Content-Type": "application/octet-stream"})
        assert ok.status_code == 200, ok.text


def test_chunked_body_over_the_limit_is_413(store_dir: Path) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(8):
            yield b"\0" * 1024

    with limited_client(store_dir) as c:
        resp = c.post("/segment", params={"sensor": OUSTER}, content=chunks(),
                      headers={"Content-Type": "application/octet-stream"})
        assert "content-length" not in {k.lower() for k in resp.request.headers}
        assert_error(resp, 413, contains="limit")


def _run(app: BodyLimitMiddleware, headers: list[tuple[bytes, bytes]],
         chunks: list[bytes]) -> tuple[list[Message], int]:
    """Drive ``app`` with one request; returns (sent messages, receive() calls)."""
    sent: list[Message] = []
    calls = 0

    async def receive() -> Message:
        nonlocal calls
        calls += 1
        i = calls - 1
        if i < len(chunks):
            return {"type": "http.request", "body": chunks[i], "more_body": i < len(chunks) - 1}
        return {"type": "http.disconnect"}

    async def send(message: Message) -> None:
        sent.append(message)

    scope: Scope = {"type": "http", "method": "POST", "path": "/", "headers": headers}
    asyncio.run(app(scope, receive, send))
    return sent, calls


async def _read_all(scope: Scope, receive: Receive, send: Send) -> None:
    """An app that reads the whole body, then answers 200 with its size."""
    size = 0
    while True:
        msg = await receive()
        size += len(msg.get("body", b""))
        if not msg.get("more_body"):
            break
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": str(size).encode()})


def test_declared_length_is_refused_before_any_read() -> None:
    app = BodyLimitMiddleware(_read_all, max_body_bytes=100)
    sent, calls = _run(app, [(b"content-length", b"101")], [b"\0" * 101])
    assert calls == 0
    assert sent[0]["status"] == 413
    assert json.loads(sent[1]["body"])["error"].startswith("the request body exceeds")


def test_streamed_body_is_cut_as_soon_as_it_passes_the_limit() -> None:
    app = BodyLimitMiddleware(_read_all, max_body_bytes=100)
    sent, calls = _run(app, [], [b"\0" * 40] * 10)
    assert calls == 3  # 40 + 40 + 40 > 100: stopped at the third chunk, not the tenth
    assert sent[0]["status"] == 413
    sent, calls = _run(app, [], [b"\0" * 50, b"\0" * 50])
    assert sent[0]["status"] == 200 and sent[1]["body"] == b"100"


def test_describe_bytes() -> None:
    assert describe_bytes(64 * 1024 * 1024) == "64 MiB"
    assert describe_bytes(1536) == "1.5 KiB"
    assert describe_bytes(100) == "100 bytes"
    assert describe_bytes(3 << 30) == "3 GiB"


def test_a_repeated_single_valued_header_is_a_400() -> None:
    """Two Content-Type headers: the first won, so the same body was read as npy or as
    float rows depending on their order (audit)."""
    app = BodyLimitMiddleware(_read_all, max_body_bytes=100)
    for name in (b"content-type", b"authorization", b"x-deadline-ms", b"host"):
        sent, calls = _run(app, [(name, b"a"), (b"accept", b"*/*"), (name, b"b")], [b"x"])
        assert calls == 0 and sent[0]["status"] == 400, name
        assert json.loads(sent[1]["body"])["error"].startswith(
            f"the request has more than one {name.decode().title()} header")
    # headers that may repeat still do
    sent, _ = _run(app, [(b"accept", b"a"), (b"accept", b"b"), (b"content-type", b"x")], [b"x"])
    assert sent[0]["status"] == 200


def test_a_repeated_content_type_over_http(store_dir: Path) -> None:
    with TestClient(create_app(make_settings(store_dir))) as c:
        resp = c.post("/segment", content=b"\0" * 32, headers=[
            ("Content-Type", "application/x-npy"), ("Content-Type", "application/octet-stream")])
    assert_error(resp, 400, contains="more than one Content-Type header")


def test_an_expectation_other_than_100_continue_is_a_417() -> None:
    """``Expect: 200-ok`` was taken as met (a 200); 100-continue, in any case, still passes."""
    app = BodyLimitMiddleware(_read_all, max_body_bytes=100)
    for value in (b"200-ok", b"100-continue, foo", b"\xff"):
        sent, calls = _run(app, [(b"expect", value)], [b"x"])
        assert calls == 0 and sent[0]["status"] == 417, value
        assert (b"connection", b"close") in sent[0]["headers"]
        assert "cannot be met" in json.loads(sent[1]["body"])["error"]
    for value in (b"100-continue", b"100-Continue ", b"100-CONTINUE", b""):
        sent, _ = _run(app, [(b"expect", value)], [b"x"])
        assert sent[0]["status"] == 200, value


def test_an_unknown_expectation_over_http(store_dir: Path) -> None:
    with TestClient(create_app(make_settings(store_dir))) as c:
        resp = c.post("/segment", content=b"\0" * 32, headers={
            "Content-Type": "application/x-npy", "Expect": "200-ok"})
        assert_error(resp, 417, contains="Expect '200-ok' cannot be met")
        assert c.get("/healthz", headers={"Expect": "100-continue"}).status_code == 200
