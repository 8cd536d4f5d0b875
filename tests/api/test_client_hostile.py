"""app.client and ``lidarseg segment --url`` against servers that are not lidarseg, or broken.

A real HTTP server in a thread plays each part (another service on the port, a proxy's
redirect, a server sending too little, too much, garbage or too slowly); the client must
refuse every such answer in one sentence, within its memory and time bounds (audit).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import numpy as np
import pytest

from app.cli import main
from app.client import (
    MAX_MESSAGE_CHARS,
    AsyncLidarSegClient,
    LidarSegClient,
    LidarSegHTTPError,
    LidarSegProtocolError,
)

N = 50  # points of the scan sent
Reply = Callable[[BaseHTTPRequestHandler], None]


def _send(h: BaseHTTPRequestHandler, status: int, body: bytes, headers: dict[str, str]) -> None:
    h.send_response(status)
    for k, v in {"Content-Length": str(len(body)), **headers}.items():
        h.send_header(k, v)
    h.end_headers()
    h.wfile.write(body)


def _labels(h: BaseHTTPRequestHandler, body: bytes, points: int = N,
            media: str = "application/octet-stream") -> None:
    _send(h, 200, body, {"Content-Type": media, "X-Points": str(points)})


def _endless(h: BaseHTTPRequestHandler) -> None:
    h.send_response(200)
    h.send_header("Content-Type", "application/octet-stream")
    h.send_header("X-Points", str(N))
    h.send_header("Transfer-Encoding", "chunked")
    h.end_headers()
    chunk = b"\0" * 65536
    try:
        while True:
            h.wfile.write(b"%x\r\n%s\r\n" % (len(chunk), chunk))
    except OSError:
        pass  # the client hung up


def _trickle(h: BaseHTTPRequestHandler) -> None:
    h.send_response(200)
    h.send_header("Content-Type", "application/octet-stream")
    h.send_header("X-Points", str(N))
    h.send_header("Content-Length", str(4 * N))
    h.end_headers()
    try:
        for _ in range(4 * N):
            h.wfile.write(b"\0")
            h.wfile.flush()
            time.sleep(0.1)
    except OSError:
        pass


REPLIES: dict[str, tuple[Reply, str]] = {
    "half the labels": (lambda h: _labels(h, b"\0" * (2 * N)),
                        f"{2 * N} bytes for {N} points"),
    "a redirect": (lambda h: _send(h, 307, b"", {"Location": "http://elsewhere/"}),
                   "labels come with 200"),
    "unknown ids": (lambda h: _labels(h, np.full(N, 7_000_000, "<u4").tobytes()),
                    "label ids [7000000] that are no RELLIS-3D ids"),
    "html": (lambda h: _send(h, 200, b"<html>hello</html>", {"Content-Type": "text/html"}),
             "no X-Points header"),
    "json 200": (lambda h: _labels(h, b'{"labels": []}', media="application/json"),
                 "its content type is application/json"),
    "a bad npy": (lambda h: _labels(h, b"\x93NUMPY garbage", media="application/x-npy"),
                  "its npy body does not load"),
    "endless": (_endless, "goes on past"),
}


class _Handler(BaseHTTPRequestHandler):
    reply: Reply = staticmethod(lambda h: None)  # type: ignore[assignment]

    def do_GET(self) -> None:
        type(self).reply(self)

    def do_POST(self) -> None:
        self.rfile.read(int(self.headers.get("Content-Length", "0")))
        type(self).reply(self)

    def log_message(self, *args: object) -> None:
        pass


@pytest.fixture
def fake() -> Iterator[tuple[str, type[_Handler]]]:
    handler = type("Handler", (_Handler,), {})
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", handler
    finally:
        server.shutdown()
        server.server_close()


def _scan() -> bytes:
    return np.ones((N, 4), "<f4").tobytes()


@pytest.mark.parametrize("case", list(REPLIES))
def test_an_answer_lidarseg_never_sends_is_refused(
        fake: tuple[str, type[_Handler]], case: str) -> None:
    """Before: half the labels, an empty redirect and garbage ids came back as labels (the
    CLI wrote them, exit 0); an endless body grew the client to 5 GB."""
    url, handler = fake
    handler.reply, expected = REPLIES[case]
    with LidarSegClient(url, timeout=10) as c, pytest.raises(LidarSegProtocolError) as err:
        c.segment(_scan())
    assert expected in str(err.value) and "is it a lidarseg server?" in str(err.value)


def test_the_timeout_bounds_the_whole_answer(fake: tuple[str, type[_Handler]]) -> None:
    """A byte every 0.1 s kept each read within the timeout: the answer took 20 s."""
    url, handler = fake
    handler.reply = _trickle
    t0 = time.monotonic()
    with LidarSegClient(url, timeout=1) as c, pytest.raises(httpx.ReadTimeout,
                                                            match="within 1 s"):
        c.segment(_scan())
    assert time.monotonic() - t0 < 3


def test_the_async_client_refuses_the_same(fake: tuple[str, type[_Handler]]) -> None:
    import asyncio

    url, handler = fake
    handler.reply = REPLIES["half the labels"][0]

    async def run() -> None:
        async with AsyncLidarSegClient(url, timeout=10) as c:
            await c.segment(_scan())

    with pytest.raises(LidarSegProtocolError, match="bytes for"):
        asyncio.run(run())


def test_an_error_answer_is_one_bounded_sentence(fake: tuple[str, type[_Handler]]) -> None:
    """A 422 whose JSON nests 100,000 deep was a RecursionError; a 2 MB error was printed."""
    url, handler = fake
    deep = b"[" * 100_000 + b"]" * 100_000
    handler.reply = lambda h: _send(h, 422, deep, {"Content-Type": "application/json"})
    with LidarSegClient(url, timeout=10) as c, pytest.raises(LidarSegHTTPError) as err:
        c.segment(_scan())
    assert err.value.status == 422 and len(err.value.message) <= MAX_MESSAGE_CHARS
    handler.reply = lambda h: _send(h, 422, json.dumps({"error": "x" * 900_000}).encode(),
                                    {"Content-Type": "application/json"})
    with LidarSegClient(url, timeout=10) as c, pytest.raises(LidarSegHTTPError) as err:
        c.segment(_scan())
    assert len(err.value.message) == MAX_MESSAGE_CHARS and err.value.message.endswith("...")


@pytest.mark.parametrize("case", ["half the labels", "html", "a redirect"])
def test_the_cli_says_so_in_one_line_and_writes_nothing(
        fake: tuple[str, type[_Handler]], tmp_path: Path, case: str,
        capsys: pytest.CaptureFixture[str]) -> None:
    url, handler = fake
    handler.reply = REPLIES[case][0]
    scan = tmp_path / "scan.bin"
    scan.write_bytes(_scan())
    out = tmp_path / "scan.label"
    assert main(["segment", str(scan), "--url", url, "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"lidarseg: error: {url}: the server"), err
    assert "is it a lidarseg server?" in err[0]
    assert not out.exists()
