"""Security (issue 6, item 5): admin off without a token, the token check, no internals in
any answer, no body or token in any log, no upload temp file left behind, limits from the
environment honoured by a real server.
"""

from __future__ import annotations

import json
import logging
import os
import select
import shutil
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import SecretStr

import app
import app.api.deps as deps
from app.main import create_app
from app.service import LidarSegService
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes, make_settings
from tests.e2e.server import Server, start_server, stop_server
from tests.hostile.helpers import OCTET, assert_sentence, store_digest
from tests.simulator import SimulatedScan

ADMIN = {"Authorization": f"Bearer {TOKEN}"}
#: 16 bytes that are also one KITTI row (a point 45 m away at elevation 0, intensity ~0).
CANARY = b"CANARY-BODY-4711"
#: How many of a scan's no-return rows carry the canary in :func:`_canary_body`.
CANARY_ROWS = 64
FAKE_TOKEN = "CANARY-TOKEN-not-the-real-one"
BODY_LIMIT = 1 << 20
MAX_POINTS = 1000
PART_LIMIT = 4 << 20


# ------------------------------------------------------------------ real servers
@pytest.fixture(scope="module")
def locked_down(store_template: Path, tmp_path_factory: pytest.TempPathFactory
                ) -> Iterator[Server]:
    """No admin token (an empty variable means unset), small limits from the environment."""
    srv = start_server((store_template, False), tmp_path_factory.mktemp("locked"),
                       env={"LIDARSEG_ADMIN_TOKEN": "",
                            "LIDARSEG_MAX_BODY_BYTES": str(BODY_LIMIT),
                            "LIDARSEG_MAX_POINTS": str(MAX_POINTS)})
    try:
        yield srv
    finally:
        stop_server(srv)


@pytest.fixture(scope="module")
def watched(store_template: Path, tmp_path_factory: pytest.TempPathFactory
            ) -> Iterator[tuple[Server, Path]]:
    """Debug logging, its own TMPDIR (where upload parts over 1 MiB spool), a 4 MiB part limit."""
    work = tmp_path_factory.mktemp("watched")
    tmpdir = work / "tmp"
    tmpdir.mkdir()
    srv = start_server((store_template, False), work,
                       env={"TMPDIR": str(tmpdir), "LIDARSEG_LOG_LEVEL": "debug",
                            "LIDARSEG_MAX_PART_BYTES": str(PART_LIMIT)})
    try:
        yield srv, tmpdir
    finally:
        stop_server(srv)


def test_admin_endpoints_are_403_without_a_configured_token(locked_down: Server,
                                                             sim: SimulatedScan) -> None:
    """Cf. tests/api/test_calibrate.py (in-process); here the real server, empty variable."""
    files = [("scan", ("s.bin", kitti_bytes(sim.scan), OCTET)),
             ("labels", ("s.label", sim.labels.astype("<u4").tobytes(), OCTET))]
    for headers in ({}, ADMIN, {"Authorization": "Basic eDp5"}):
        for path in ("/calibrate/modes", "/calibrate/q"):
            resp = httpx.post(f"{locked_down.url}{path}", params={"sensor": OUSTER},
                              files=files, headers=headers)
            assert_sentence(resp, 403, contains="LIDARSEG_ADMIN_TOKEN")
        resp = httpx.post(f"{locked_down.url}/profiles/{OUSTER}/activate",
                          params={"version": 1}, headers=headers)
        assert_sentence(resp, 403, contains="LIDARSEG_ADMIN_TOKEN")


def test_limits_come_from_the_environment(locked_down: Server) -> None:
    url = f"{locked_down.url}/segment"
    at_limit = np.zeros((MAX_POINTS, 4), "<f4").tobytes()
    assert httpx.post(url, content=at_limit, headers={"Content-Type": OCTET}).status_code == 200
    over = np.zeros((MAX_POINTS + 1, 4), "<f4").tobytes()
    msg = assert_sentence(httpx.post(url, content=over, headers={"Content-Type": OCTET}), 413)
    assert str(MAX_POINTS) in msg
    body = b"\0" * (BODY_LIMIT + 16)
    msg = assert_sentence(httpx.post(url, content=body, headers={"Content-Type": OCTET}), 413,
                          contains="1 MiB")
    assert "LIDARSEG_MAX_BODY_BYTES" in msg


def _read_chars(pid: int) -> int:
    """Bytes the process has read through read(2)/recv(2) so far (sockets included)."""
    for line in Path(f"/proc/{pid}/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    raise AssertionError("no rchar in /proc/<pid>/io")


def test_the_real_server_stops_reading_an_oversized_body(locked_down: Server) -> None:
    """A 64 MiB chunked upload against a 1 MiB limit, over a raw socket: the server answers
    413 and reads little more than the limit (its rchar counter), the client is stopped far
    from the end."""
    host, port = locked_down.url.removeprefix("http://").split(":")
    chunk = b"\0" * (64 << 10)
    framed = f"{len(chunk):x}\r\n".encode() + chunk + b"\r\n"
    total = 64 << 20
    before = _read_chars(locked_down.proc.pid)
    sent = 0
    answer = b""
    with socket.create_connection((host, int(port)), timeout=5) as sock:
        sock.sendall(f"POST /segment?sensor={OUSTER} HTTP/1.1\r\nHost: {host}\r\n"
                     "Content-Type: application/octet-stream\r\n"
                     "Transfer-Encoding: chunked\r\n\r\n".encode())
        try:
            while sent < total:
                readable, _, _ = select.select([sock], [], [], 0)
                if readable:
                    break
                sock.sendall(framed)
                sent += len(chunk)
        except OSError:
            pass  # the server closed the connection on us: what it should do
        try:
            while b"\r\n\r\n" not in answer:
                data = sock.recv(65536)
                if not data:
                    break
                answer += data
        except OSError:
            pass
    read = _read_chars(locked_down.proc.pid) - before
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    # The limit plus what the server's socket reads ahead (uvicorn pulls up to ~1.5 MiB
    # beyond what the app consumed before the 413 closes the connection).
    assert read <= BODY_LIMIT + (3 << 20), f"the server read {read} bytes"
    assert sent < total // 2, f"the client could push {sent} bytes"
    print(f"413 after the client pushed {sent >> 10} KiB; the server read {read >> 10} KiB")
    assert httpx.get(f"{locked_down.url}/healthz").status_code == 200


# ------------------------------------------------------------------ the token check
@pytest.fixture
def client(store_template: Path, tmp_path: Path) -> Iterator[TestClient]:
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    with TestClient(create_app(make_settings(store))) as c:
        yield c


@pytest.mark.parametrize(
    "token",
    [
        "x" * len(TOKEN),                 # same length, nothing right
        TOKEN[:-1] + "X",                 # same length, all but the last byte right
        TOKEN[:-1],                       # a prefix
        TOKEN + "0",                      # one byte longer
        "x",
        "x" * 10_000,
        TOKEN.encode().hex(),
    ],
)
def test_wrong_tokens_of_any_length_are_401(client: TestClient, token: str) -> None:
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                       headers={"Authorization": f"Bearer {token}"})
    assert_sentence(resp, 401, contains="not valid")
    assert resp.headers["WWW-Authenticate"].startswith("Bearer")


@pytest.mark.parametrize(
    "raw",
    [b"Bearer \xff\xfe\xfd", b"Bearer t\xc3\xb6k\xc3\xa9n", b"Bearer " + TOKEN.encode() + b"\xa0",
     b"Bearer \x80" * 3, "Bearer \u00e9".encode("latin-1"), b"\xff\xff " + TOKEN.encode()],
)
def test_non_ascii_authorization_bytes_are_401_not_500(client: TestClient, raw: bytes) -> None:
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                       headers=[(b"authorization", raw)])
    assert_sentence(resp, 401)


def test_a_non_ascii_token_configured_on_the_server_works(store_template: Path,
                                                          tmp_path: Path) -> None:
    """The token is compared as the bytes the client sent (it was compared as mojibake)."""
    token = "tökén-🔑-0123456789"
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    settings = make_settings(store, admin_token=SecretStr(token))
    with TestClient(create_app(settings)) as c:
        ok = c.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                    headers=[(b"authorization", b"Bearer " + token.encode("utf-8"))])
        assert ok.status_code == 200, ok.text
        wrong = token[:-1] + "8"
        resp = c.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                      headers=[(b"authorization", b"Bearer " + wrong.encode("utf-8"))])
        assert_sentence(resp, 401)


def test_every_token_comparison_goes_through_compare_digest(
    client: TestClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Wrong, right, short and long tokens all reach hmac.compare_digest with the whole
    presented token and the whole expected one: no early length check, no ``==``."""
    calls: list[tuple[bytes, bytes]] = []
    real = deps.hmac.compare_digest

    def spy(a: bytes, b: bytes) -> bool:
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(deps.hmac, "compare_digest", spy)
    for token in ("short", "w" * len(TOKEN), TOKEN, TOKEN * 3):
        client.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                    headers={"Authorization": f"Bearer {token}"})
    assert [a for a, _ in calls] == [b"short", b"w" * len(TOKEN), TOKEN.encode(),
                                     TOKEN.encode() * 3]
    assert all(b == TOKEN.encode() for _, b in calls)


# ------------------------------------------------------------------ no internals leak
@pytest.mark.parametrize(
    ("method", "path", "service_method", "kwargs"),
    [
        ("POST", "/segment", "segment", {"content": b"\0" * 64,
                                         "headers": {"Content-Type": OCTET}}),
        ("GET", "/profiles", "profiles_summary", {}),
        ("GET", f"/profiles/{OUSTER}", "profile_detail", {}),
        ("GET", "/readyz", "readiness", {}),
        ("POST", f"/profiles/{OUSTER}/activate?version=1", "activate", {"headers": ADMIN}),
    ],
)
def test_an_internal_error_shows_no_traceback_and_no_path(
    store_template: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture, method: str, path: str, service_method: str,
    kwargs: dict[str, object],
) -> None:
    secret = f"secret detail in {tmp_path}/app/service.py line 42"

    def boom(*args: object, **kw: object) -> None:
        raise OSError(2, secret, str(tmp_path / "store" / "file"))

    monkeypatch.setattr(LidarSegService, service_method, boom)
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    with TestClient(create_app(make_settings(store)), raise_server_exceptions=False) as c, \
            caplog.at_level(logging.ERROR):
        resp = c.request(method, path, headers={"X-Request-ID": "rid-1", **kwargs.pop(
            "headers", {})}, **kwargs)  # type: ignore[arg-type]
    msg = assert_sentence(resp, 500)
    assert msg == "internal error; see the server log (request id rid-1)"
    for leak in (secret, str(tmp_path), "OSError", "Traceback", "service.py"):
        assert leak not in resp.text
    # The details are in the log, under the request id the client was given.
    logged = [r for r in caplog.records if "rid-1" in r.getMessage()]
    assert logged and logged[0].exc_info is not None


def test_a_store_read_error_names_no_path(store_template: Path, tmp_path: Path) -> None:
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    with TestClient(create_app(make_settings(store))) as c:
        modes = store / OUSTER / "1" / "modes.json"
        modes.unlink()
        modes.mkdir()  # reading it now fails with EISDIR
        resp = c.get(f"/profiles/{OUSTER}")
        msg = assert_sentence(resp, 500, contains="Is a directory")
        assert str(store) not in msg and "modes.json" in msg


# ------------------------------------------------------------------ nothing secret is logged
def _canary_body(sim: SimulatedScan) -> bytes:
    """The simulated OS1-64-like scan with the canary as :data:`CANARY_ROWS` of its no-return
    rows: a scan that routes to (and is labelled by) the OS1-64 profile, canary inside."""
    rows = bytearray(kitti_bytes(sim.scan))
    empty = np.flatnonzero(~sim.hit)
    for i in empty[:: empty.size // CANARY_ROWS][:CANARY_ROWS]:
        rows[16 * i:16 * (i + 1)] = CANARY
    assert bytes(rows).count(CANARY) >= CANARY_ROWS
    return bytes(rows)


def _canary_requests(http: TestClient | httpx.Client, sim: SimulatedScan) -> list[int]:
    """Requests carrying the canary body or the fake token, on every path (200s, 4xx)."""
    body = _canary_body(sim)
    statuses = []
    for params, content in (({"sensor": OUSTER}, body), ({}, body), ({"sensor": OUSTER},
                            body + b"!"), ({"sensor": "nope"}, body)):
        statuses.append(http.post("/segment", params=params, content=content,
                                  headers={"Content-Type": OCTET}).status_code)
    statuses.append(http.post("/segment", content=b"ply\nformat ascii 1.0\ncomment " + CANARY,
                              headers={"Content-Type": "application/x-ply"}).status_code)
    files = [("scan", ("s.bin", body, OCTET)), ("labels", ("l.label", CANARY * 512, OCTET))]
    statuses.append(http.post("/calibrate/modes", params={"sensor": OUSTER}, files=files,
                              headers={"Authorization": f"Bearer {FAKE_TOKEN}"}).status_code)
    statuses.append(http.post("/calibrate/modes", params={"sensor": OUSTER}, files=files,
                              headers=ADMIN).status_code)
    statuses.append(http.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                              headers=ADMIN).status_code)
    return statuses


def _assert_no_canary(text: str) -> None:
    for needle in (CANARY.decode(), CANARY.hex(), FAKE_TOKEN, TOKEN, "CANARY"):
        assert needle not in text, f"{needle!r} was logged"


def test_bodies_and_tokens_are_never_logged_in_process(
    client: TestClient, sim: SimulatedScan, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.DEBUG):
        statuses = _canary_requests(client, sim)
    assert statuses == [200, 200, 400, 404, 400, 401, 422, 200]
    assert len(caplog.records) >= len(statuses)  # the access log saw every request
    _assert_no_canary(caplog.text)
    for record in caplog.records:
        _assert_no_canary(repr(getattr(record, "fields", "")) + repr(record.args))


def test_bodies_and_tokens_are_never_logged_by_the_real_server(
    watched: tuple[Server, Path], sim: SimulatedScan
) -> None:
    server, _ = watched
    with httpx.Client(base_url=server.url, timeout=30) as http:
        statuses = _canary_requests(http, sim)
    assert statuses == [200, 200, 400, 404, 400, 401, 422, 200]
    time.sleep(0.3)
    log = server.log.read_text(errors="replace")
    assert log.count('"event":"request"') >= len(statuses)  # debug level, every request logged
    _assert_no_canary(log)


def _pcd_with_viewpoint(sim: SimulatedScan, viewpoint: str) -> bytes:
    """A binary PCD of ``sim``'s points with the given VIEWPOINT line."""
    rows = np.column_stack([sim.scan.xyz, sim.scan.intensity]).astype("<f4")
    head = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\n"
            f"COUNT 1 1 1 1\nWIDTH {len(rows)}\nHEIGHT 1\nVIEWPOINT {viewpoint}\n"
            f"POINTS {len(rows)}\nDATA binary\n")
    return head.encode() + rows.tobytes()


def test_warnings_of_hostile_input_are_json_log_lines_without_paths(
    watched: tuple[Server, Path], sim: SimulatedScan
) -> None:
    """A translation of 1e300 m overflows the cast to float32 (numpy warns); Python's default
    hook would print the installation's path and source line to stderr, outside the JSON."""
    server, _ = watched
    body = _pcd_with_viewpoint(sim, "1e300 0 0 1 0 0 0")
    resp = httpx.post(f"{server.url}/segment", content=body, timeout=30,
                      headers={"Content-Type": "application/x-pcd"})
    assert resp.status_code < 500, resp.text
    time.sleep(0.3)
    log = server.log.read_text(errors="replace")
    warned = [json.loads(line) for line in log.splitlines() if "RuntimeWarning" in line]
    assert warned, log[-2000:]
    assert all(w["logger"] == "lidarseg.warnings" for w in warned), warned
    assert any("app.formats.pcd:" in w["msg"] for w in warned), warned
    for needle in ("pcd.py", str(Path(app.__file__).parent), "site-packages"):
        assert needle not in log, f"{needle!r} was logged"


# ------------------------------------------------------------------ upload temp files
def _spooled(pid: int, tmpdir: Path) -> list[str]:
    """Open files of the server process inside ``tmpdir`` (spooled upload parts)."""
    out = []
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith(str(tmpdir)):
            out.append(target)
    return out


def _multipart(parts: list[tuple[str, str, bytes]], boundary: str,
               abort_after: int | None = None, on_half: object = None) -> Iterator[bytes]:
    """A streamed multipart body; ``on_half()`` runs once 1.5 MiB of a part have been sent,
    and the stream raises after ``abort_after`` bytes (a client that goes away)."""
    sent = 0
    called = False
    for name, filename, data in parts:
        yield (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; "
               f"filename=\"{filename}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
               ).encode()
        for i in range(0, len(data), 256 << 10):
            piece = data[i:i + (256 << 10)]
            yield piece
            sent += len(piece)
            if abort_after is not None and sent >= abort_after:
                raise ConnectionAbortedError("the client went away")
            if on_half is not None and not called and i >= 3 << 19:
                called = True
                on_half()  # type: ignore[operator]
        yield b"\r\n"
    yield f"--{boundary}--\r\n".encode()


def test_upload_temp_files_are_always_removed(watched: tuple[Server, Path],
                                              sim_fit: SimulatedScan) -> None:
    """Parts over 1 MiB spool to TMPDIR: seen there mid-upload, gone after every outcome."""
    server, tmpdir = watched
    pid = server.proc.pid
    boundary = "hostile-boundary-7"
    headers = {**ADMIN, "Content-Type": f"multipart/form-data; boundary={boundary}"}
    scan, labels = kitti_bytes(sim_fit.scan), sim_fit.labels.astype("<u4").tobytes()
    assert len(scan) >= 2 << 20  # spooled to disk past 1 MiB
    # What libraries leave in TMPDIR at start-up (a 51-byte session-id file ``.ses``) is not
    # an upload: only new entries count.
    baseline = set(os.listdir(tmpdir))

    def new_entries() -> list[str]:
        return sorted(set(os.listdir(tmpdir)) - baseline)
    seen_mid_upload: list[list[str]] = []

    def look() -> None:
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline:
            files = _spooled(pid, tmpdir)
            if files:
                seen_mid_upload.append(files)
                return
            time.sleep(0.02)
        seen_mid_upload.append([])

    outcomes = {
        "success": ([("scan", "s.bin", scan), ("labels", "s.label", labels)], 201),
        "malformed scan": ([("scan", "s.bin", scan + b"\0"), ("labels", "s.label", labels)],
                           400),
        "label count mismatch": ([("scan", "s.bin", scan), ("labels", "s.label", labels[:-4])],
                                 422),
        "part over the limit": ([("scan", "s.bin", scan * 3), ("labels", "s.label", labels)],
                                413),
        "missing labels": ([("scan", "s.bin", scan)], 422),
    }
    for name, (parts, status) in outcomes.items():
        resp = httpx.post(f"{server.url}/calibrate/modes", params={"sensor": OUSTER},
                          content=_multipart(parts, boundary, on_half=look), headers=headers,
                          timeout=60)
        assert resp.status_code == status, (name, resp.text)
        assert seen_mid_upload[-1], f"{name}: no spooled file seen while uploading"
        assert _spooled(pid, tmpdir) == [], name
        assert new_entries() == [], name
    # A client that disappears in the middle of a spooled part.
    with pytest.raises((httpx.HTTPError, ConnectionAbortedError)):
        httpx.post(f"{server.url}/calibrate/modes", params={"sensor": OUSTER},
                   content=_multipart([("scan", "s.bin", scan * 2)], boundary, abort_after=3 << 20,
                                      on_half=look), headers=headers, timeout=60)
    assert seen_mid_upload[-1], "no spooled file seen before the client went away"
    deadline = time.monotonic() + 5
    while _spooled(pid, tmpdir) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _spooled(pid, tmpdir) == [] and new_entries() == []
    # Unauthorised: the form is never parsed, so nothing is ever spooled.
    resp = httpx.post(f"{server.url}/calibrate/modes", params={"sensor": OUSTER},
                      content=_multipart(outcomes["success"][0], boundary),
                      headers={**headers, "Authorization": "Bearer nope"}, timeout=60)
    assert resp.status_code == 401 and _spooled(pid, tmpdir) == []
    assert httpx.get(f"{server.url}/readyz").status_code == 200


def test_the_part_limit_comes_from_the_environment(watched: tuple[Server, Path]) -> None:
    server, _ = watched
    files = [("scan", ("s.bin", b"\0" * (PART_LIMIT + 16), OCTET)),
             ("labels", ("l.label", b"\0" * 4, OCTET))]
    before = store_digest(server.store)
    resp = httpx.post(f"{server.url}/calibrate/modes", params={"sensor": VELODYNE}, files=files,
                      headers=ADMIN, timeout=60)
    msg = assert_sentence(resp, 413, contains="4 MiB")
    assert "LIDARSEG_MAX_PART_BYTES" in msg and "'scan'" in msg
    assert store_digest(server.store) == before
