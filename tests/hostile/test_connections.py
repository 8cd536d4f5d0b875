"""Connection-level attacks against a real server process (issue 15), short versions.

The server runs with a 256-file limit (``ulimit -n 256``) and a 1.5 s head timeout. Every
attack is bounded (a few hundred sockets, a few MiB, a few seconds) and goes to 127.0.0.1 only.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import psutil
import pytest

from tests.api.helpers import OUSTER, kitti_bytes
from tests.hostile.helpers import OCTET
from tests.hostile.servers import Server, start_limited, stop_server
from tests.simulator import SimulatedScan

pytestmark = pytest.mark.e2e

NOFILE = 256


@pytest.fixture(scope="module")
def limited_server(e2e_store_template: tuple[Path, bool],
                   tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    env = {"LIDARSEG_HEAD_TIMEOUT_S": "1.5", "LIDARSEG_PIPELINE_SLOTS": "1",
           "LIDARSEG_MAX_BODY_BYTES": str(4 << 20)}
    srv = start_limited(e2e_store_template, tmp_path_factory.mktemp("conns"), env, NOFILE)
    try:
        yield srv
    finally:
        stop_server(srv)


def _port(server: Server) -> int:
    return int(server.url.rsplit(":", 1)[1])


def _connect(server: Server) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", _port(server)), timeout=10)
    return s


def _read_status(s: socket.socket) -> bytes:
    s.settimeout(10)
    data = b""
    while b"\r\n" not in data:
        chunk = s.recv(4096)
        if not chunk:
            break
        data += chunk
    return data.split(b"\r\n", 1)[0]


def _rss_mib(server: Server) -> float:
    return psutil.Process(server.proc.pid).memory_info().rss / (1 << 20)


def test_huge_headers_are_refused_and_memory_stays(limited_server: Server) -> None:
    """1,024 lines of 1 MiB each (1 GiB) took the worker to 1.31 GB before."""
    before = _rss_mib(limited_server)
    s = _connect(limited_server)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
    line = b"X-Big: " + b"a" * (1 << 20) + b"\r\n"
    sent = 0
    with pytest.raises(OSError):  # the server closes the connection long before 1 GiB
        for _ in range(1024):
            s.sendall(line)
            sent += len(line)
    assert sent < 16 << 20
    s.close()
    s = _connect(limited_server)
    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n"
              + b"".join(b"X-%d: 1\r\n" % i for i in range(500)) + b"\r\n")
    assert _read_status(s) == b"HTTP/1.1 431 Request Header Fields Too Large"
    s.close()
    assert _rss_mib(limited_server) < before + 64
    assert httpx.get(limited_server.url + "/healthz").status_code == 200


def test_an_unfinished_head_times_out(limited_server: Server) -> None:
    s = _connect(limited_server)
    s.sendall(b"GET / HTTP/1.1\r\n")
    t0 = time.monotonic()
    assert _read_status(s) == b"HTTP/1.1 408 Request Timeout"
    assert time.monotonic() - t0 < 8
    s.close()
    idle = _connect(limited_server)  # sends nothing at all: closed without an answer
    idle.settimeout(10)
    assert idle.recv(100) == b""
    idle.close()


def test_many_idle_connections_at_a_file_limit(limited_server: Server,
                                               sim: SimulatedScan) -> None:
    """300 connections idle after their request line, at ``ulimit -n 256``: the worker keeps
    serving others, follows a newly published version, and never hits EMFILE."""
    socks = []
    for _ in range(300):
        try:
            s = _connect(limited_server)
            s.sendall(b"GET / HTTP/1.1\r\n")
            socks.append(s)
        except OSError:
            pass
    try:
        time.sleep(0.5)
        with httpx.Client(base_url=limited_server.url, timeout=10) as http:
            for _ in range(10):
                assert http.get("/healthz").status_code == 200
            r = http.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                          headers={"Content-Type": OCTET})
            assert r.status_code == 200, r.text
            # The store reload opens files while the sockets are held.
            profiles = http.get(f"/profiles/{OUSTER}").json()
            assert profiles["serving"] is not None
            time.sleep(1.0)  # a few reload polls (every 0.2 s)
    finally:
        for s in socks:
            s.close()
    log = limited_server.log.read_text(errors="replace")
    assert "EMFILE" not in log and "Too many open files" not in log


def test_content_encoding_and_oversized_chunked_bodies(limited_server: Server) -> None:
    r = httpx.post(limited_server.url + "/segment", content=b"\x1f\x8b" + b"\0" * 64,
                   headers={"Content-Type": OCTET, "Content-Encoding": "gzip"})
    assert r.status_code == 415 and "identity" in r.json()["error"]
    assert r.headers["connection"] == "close"

    def chunks() -> Iterator[bytes]:
        for _ in range(64):  # 16 MiB offered, the limit is 4 MiB
            yield b"\0" * (256 << 10)

    r = httpx.post(limited_server.url + "/segment", content=chunks(),
                   headers={"Content-Type": OCTET}, timeout=30)
    assert r.status_code == 413 and r.headers["connection"] == "close"


def _metric_sum(server: Server, name: str, label: str) -> float:
    """Sum of the samples of ``name`` whose labels contain ``label`` (e.g. 'status="500"')."""
    text = httpx.get(server.url + "/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith(name + "{") and label in line)


def test_a_transfer_coding_before_chunked_is_refused(limited_server: Server) -> None:
    """``Transfer-Encoding: gzip, chunked`` is a compressed body: 415, as Content-Encoding."""
    s = _connect(limited_server)
    try:
        s.sendall(b"POST /segment HTTP/1.1\r\nHost: x\r\nContent-Type: " + OCTET.encode()
                  + b"\r\nTransfer-Encoding: gzip, chunked\r\n\r\n10\r\n" + b"\0" * 16
                  + b"\r\n0\r\n\r\n")
        assert b" 415 " in _read_status(s)
    finally:
        s.close()


def _read_until_closed(s: socket.socket) -> bytes:
    s.settimeout(10)
    data = b""
    while chunk := s.recv(4096):
        data += chunk
    return data


@pytest.mark.parametrize("request_bytes", [
    b"GARBAGE\r\n\r\n",  # no method, target or version
    b"GET /healthz HTTP/1.1\r\nHost: x\r\nBad Header\r\n\r\n",  # a header without ':'
    b"POST /segment HTTP/1.1\r\nHost: x\r\nContent-Type: application/octet-stream\r\n"
    b"Transfer-Encoding: chunked\r\n\r\nzz\r\n",  # a chunk size that is not hex
], ids=["request-line", "header", "chunk-size"])
def test_malformed_http_gets_a_json_400_and_a_close(limited_server: Server,
                                                    request_bytes: bytes) -> None:
    """uvicorn answered these in plain text ("Invalid HTTP request received.")."""
    s = _connect(limited_server)
    try:
        s.sendall(request_bytes)
        answer = _read_until_closed(s)  # returns: the server closed the connection
    finally:
        s.close()
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400 ")
    assert b"content-type: application/json" in head.lower()
    assert b"connection: close" in head.lower()
    assert "not valid HTTP/1.1" in json.loads(body)["error"]
    assert httpx.get(limited_server.url + "/healthz").status_code == 200


def test_head_then_get_on_one_connection(limited_server: Server) -> None:
    """A HEAD answer carries the GET's Content-Length and no body bytes, so the next answer
    on the kept-alive connection starts where the client expects it."""
    s = _connect(limited_server)
    try:
        s.sendall(b"HEAD /healthz HTTP/1.1\r\nHost: x\r\n\r\n"
                  b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        answer = _read_until_closed(s)
    finally:
        s.close()
    head1, _, rest = answer.partition(b"\r\n\r\n")
    assert head1.startswith(b"HTTP/1.1 200 ") and b"content-length: 15" in head1.lower()
    head2, _, body2 = rest.partition(b"\r\n\r\n")
    assert head2.startswith(b"HTTP/1.1 200 "), rest[:200]
    assert json.loads(body2) == {"status": "ok"}


_UPGRADE = (b"Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
            b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n")


def test_a_websocket_upgrade_is_served_as_plain_http(limited_server: Server) -> None:
    """uvicorn handed these to its WebSocket protocol: a plain-text 403 on every path, past
    the app's limits and request log."""
    s = _connect(limited_server)
    try:
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n" + _UPGRADE + b"\r\n")
        head = _read_status(s)
    finally:
        s.close()
    assert head.startswith(b"HTTP/1.1 200 "), head


@pytest.mark.parametrize("points", [100, 20_000])
def test_an_upgrade_with_a_body_is_a_json_400(limited_server: Server, sim: SimulatedScan,
                                              points: int) -> None:
    """The parser takes the bytes after an Upgrade head as the new protocol's: a small scan
    was segmented as an empty body (400 "the body is empty"), a large one got a reset."""
    body = kitti_bytes(sim.scan)[: 16 * points]
    s = _connect(limited_server)
    try:
        s.sendall(b"POST /segment?sensor=" + OUSTER.encode() + b" HTTP/1.1\r\nHost: x\r\n"
                  + b"Content-Type: " + OCTET.encode() + b"\r\n"
                  + b"Content-Length: %d\r\n" % len(body) + _UPGRADE + b"\r\n")
        s.sendall(body)
        answer = _read_until_closed(s)
    except ConnectionResetError:
        pytest.fail("the server reset the connection instead of answering")
    finally:
        s.close()
    head, _, text = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 400 "), head
    assert b"connection: close" in head.lower()
    assert "does not switch protocols" in json.loads(text)["error"]


def test_every_server_log_line_is_json(limited_server: Server) -> None:
    """uvicorn's own records (start-up, "Invalid HTTP request received.", "Unsupported
    upgrade request.") were text lines between the JSON ones."""
    for raw in (b"GET / HTTP/1.1\r\nHost: x\r\nBad Header\r\n\r\n",
                b"GET /healthz HTTP/1.1\r\nHost: x\r\nUpgrade: h2c\r\nConnection: Upgrade\r\n\r\n"):
        s = _connect(limited_server)
        try:
            s.sendall(raw)
            _read_status(s)
        finally:
            s.close()
    time.sleep(0.3)
    lines = [ln for ln in limited_server.log.read_text(errors="replace").splitlines() if ln]
    assert lines
    for line in lines:
        assert isinstance(json.loads(line), dict), line
    assert any("Invalid HTTP request" in json.loads(ln).get("msg", "") for ln in lines)


def _closed_within(s: socket.socket, seconds: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes the connection, and how long that took
    (raises TimeoutError when it is still open after ``seconds``)."""
    s.settimeout(seconds)
    t0, data = time.monotonic(), b""
    while chunk := s.recv(65536):
        data += chunk
    return data, time.monotonic() - t0


def _head(path: str, length: int, *extra: bytes) -> bytes:
    return b"\r\n".join([b"POST " + path.encode() + b" HTTP/1.1", b"Host: x",
                         b"Content-Type: " + OCTET.encode(),
                         b"Content-Length: %d" % length, *extra, b"", b""])


def _early_answer(server: Server, path: str) -> bytes:
    """What the server sends to a 1 MB POST head with ``Expect: 100-continue`` and no body,
    until it closes the connection (TimeoutError when it is still open after 5 s)."""
    s = _connect(server)
    try:
        s.sendall(_head(path, 1_000_000, b"Expect: 100-continue"))
        return _closed_within(s, 5.0)[0]
    finally:
        s.close()


def test_an_early_answer_to_expect_100_continue_closes_the_connection(
        limited_server: Server) -> None:
    """A 401 before the body was asked for: the client (as curl does) never sends its body.
    Before, the connection stayed open with the parser waiting for 1 MB that never came."""
    answer = _early_answer(limited_server, "/calibrate/modes?sensor=x")
    assert answer.startswith(b"HTTP/1.1 401 ") and b"100 Continue" not in answer
    assert b"connection: close" in answer.lower()


def test_an_unknown_sensor_is_a_404_before_the_body(limited_server: Server) -> None:
    """The route looked the profile up in the slot, after the upload: the client was asked
    for its 1 MB (100 Continue) only to be told the name was wrong."""
    answer = _early_answer(limited_server, "/segment?sensor=no-such-lidar")
    assert answer.startswith(b"HTTP/1.1 404 ") and b"100 Continue" not in answer
    assert b"no-such-lidar" in answer and b"connection: close" in answer.lower()


def test_expect_100_continue_gets_its_continue_and_its_answer(limited_server: Server,
                                                               sim: SimulatedScan) -> None:
    body = kitti_bytes(sim.scan)
    s = _connect(limited_server)
    try:
        s.sendall(_head(f"/segment?sensor={OUSTER}", len(body), b"Expect: 100-continue"))
        assert _read_status(s) == b"HTTP/1.1 100 Continue"
        s.sendall(body)
        s.sendall(_head("/healthz", 0).replace(b"POST", b"GET"))  # kept alive afterwards
        s.settimeout(30)
        data = b""
        while data.count(b"HTTP/1.1 200 ") < 2:
            chunk = s.recv(1 << 20)
            assert chunk, data[:200]
            data += chunk
    finally:
        s.close()


def test_the_rest_of_a_refused_body_must_arrive_in_time(limited_server: Server) -> None:
    """Answered 401 before its body, the client trickles the rest, a byte every 0.3 s (each
    byte restarts uvicorn's keep-alive timer): closed after the head timeout (1.5 s here);
    before, only when the client gave up."""
    s = _connect(limited_server)
    s.sendall(_head("/calibrate/modes?sensor=x", 1_000_000) + b"\0" * 10)
    s.settimeout(0.3)
    t0, answer, closed = time.monotonic(), b"", False
    try:
        while not closed and time.monotonic() - t0 < 8.0:
            try:
                chunk = s.recv(65536)
                answer += chunk
                closed = not chunk
            except TimeoutError:
                try:
                    s.sendall(b"\0")
                except OSError:
                    closed = True
            except OSError:
                closed = True
    finally:
        s.close()
    took = time.monotonic() - t0
    assert answer.startswith(b"HTTP/1.1 401 ")
    assert closed and 1.0 < took < 4.0, took


def test_a_client_that_leaves_mid_body_is_not_a_server_error(limited_server: Server) -> None:
    """Content-Length 1600, 16 bytes sent, then the socket closed: counted as the client's
    error (client_disconnect), never as a 500, and no traceback in the log."""
    errors = "lidarseg_errors_total"
    gone0 = _metric_sum(limited_server, errors, 'kind="client_disconnect"')
    fives0 = _metric_sum(limited_server, "lidarseg_requests_total", 'status="500"')
    s = _connect(limited_server)
    s.sendall(b"POST /segment HTTP/1.1\r\nHost: x\r\nContent-Type: " + OCTET.encode()
              + b"\r\nContent-Length: 1600\r\n\r\n" + b"\0" * 16)
    time.sleep(0.3)
    s.close()
    deadline = time.monotonic() + 10
    while (_metric_sum(limited_server, errors, 'kind="client_disconnect"') == gone0
           and time.monotonic() < deadline):
        time.sleep(0.05)
    assert _metric_sum(limited_server, errors, 'kind="client_disconnect"') == gone0 + 1
    assert _metric_sum(limited_server, "lidarseg_requests_total", 'status="500"') == fives0
    log = limited_server.log.read_text(errors="replace")
    assert "ClientDisconnect" not in log and "Exception in ASGI application" not in log


def test_sigterm_ends_the_worker_during_a_scan(e2e_store_template: tuple[Path, bool],
                                               tmp_path: Path, sim: SimulatedScan) -> None:
    env = {"LIDARSEG_GRACEFUL_SHUTDOWN_S": "2", "LIDARSEG_PIPELINE_SLOTS": "1"}
    srv = start_limited(e2e_store_template, tmp_path, env)
    try:
        children = psutil.Process(srv.proc.pid).children(recursive=True)
        assert children  # the forkserver and the slot
        body = kitti_bytes(sim.scan)
        with httpx.Client(base_url=srv.url, timeout=30) as http:
            assert http.post("/segment", params={"sensor": OUSTER}, content=body,
                             headers={"Content-Type": OCTET}).status_code == 200
        os.kill(srv.proc.pid, signal.SIGTERM)
        t0 = time.monotonic()
        srv.proc.wait(timeout=20)
        assert time.monotonic() - t0 < 15
        time.sleep(0.5)
        assert not [c for c in children if c.is_running() and c.status() != "zombie"]
    finally:
        stop_server(srv)
