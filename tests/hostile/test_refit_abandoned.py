"""Abandoned and excess refits against a real server process (app.api.refits).

Before (audit F3): a client that gave up on ``/calibrate/fused?activate=true`` after 4 s left
its refit child running; 305 s later it published version 34 and made it ACTIVE, and the
client, having seen a failure, would refit again. Three abandoned fused refits held three
children of 268 MiB each: nothing bounded their number. Now a refit whose client disconnects
is killed and publishes nothing, and a refit beyond ``LIDARSEG_MAX_REFITS`` (2) per worker
gets 503 with ``Retry-After`` at once.
"""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import psutil
import pytest

from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, kitti_bytes
from tests.hostile.helpers import OCTET
from tests.hostile.servers import Server, start_limited, stop_server
from tests.simulator import SimulatedScan

pytestmark = pytest.mark.e2e

ADMIN = {"Authorization": f"Bearer {TOKEN}"}
#: Labelled sets in the abandoned modes refit: 24 OS1-64 scans (60 MiB), ~4 s of refit on 2
#: cores, so that it is still fitting well after its client has left at ~1 s.
N_SETS = 24
#: How soon a refit child must be gone once its client has disconnected (s).
KILL_BOUND_S = 1.0
#: The default LIDARSEG_MAX_REFITS.
MAX_REFITS = 2

Files = list[tuple[str, tuple[str, bytes, str]]]


@pytest.fixture(scope="module")
def refit_server(store_template: Path, tmp_path_factory: pytest.TempPathFactory
                 ) -> Iterator[Server]:
    srv = start_limited((store_template, False), tmp_path_factory.mktemp("abandoned"),
                        {"LIDARSEG_PIPELINE_SLOTS": "1",
                         "LIDARSEG_MAX_BODY_BYTES": str(96 << 20)})
    try:
        yield srv
    finally:
        stop_server(srv)


def _sets(sim: SimulatedScan, n: int) -> Files:
    scan, labels = kitti_bytes(sim.scan), sim.labels.astype("<u4").tobytes()
    return [part for _ in range(n)
            for part in (("scan", ("s.bin", scan, OCTET)), ("labels", ("l.label", labels, OCTET)))]


def _send(server: Server, path: str, params: dict[str, str], files: Files) -> socket.socket:
    """Send a whole multipart request on a connection of its own, and return the connection
    without reading the answer (the test closes it when its client "gives up")."""
    request = httpx.Request("POST", server.url + path, params=params, files=files,
                            headers=ADMIN)
    body = request.read()
    head = f"POST {request.url.raw_path.decode()} HTTP/1.1\r\n" + "".join(
        f"{k}: {v}\r\n" for k, v in request.headers.items()) + "\r\n"
    sock = socket.create_connection((request.url.host, request.url.port), timeout=30)
    sock.sendall(head.encode() + body)
    return sock


def _descendants(server: Server) -> dict[int, psutil.Process]:
    return {p.pid: p for p in psutil.Process(server.proc.pid).children(recursive=True)}


def _alive(p: psutil.Process) -> bool:
    try:
        return p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


def _new_children(server: Server, before: dict[int, psutil.Process], n: int,
                  timeout_s: float) -> list[psutil.Process]:
    """The ``n`` processes the server started after ``before`` (refit children, forked from
    the pipeline's forkserver), once they are all there."""
    deadline = time.monotonic() + timeout_s
    while True:
        new = [p for pid, p in _descendants(server).items() if pid not in before and _alive(p)]
        if len(new) >= n:
            return new
        assert time.monotonic() < deadline, f"{len(new)} of {n} refit children started"
        time.sleep(0.02)


def _gone_after(children: list[psutil.Process], since: float, bound_s: float) -> float:
    """Seconds from ``since`` until every one of ``children`` is gone (fails past the bound)."""
    while any(_alive(p) for p in children):
        assert time.monotonic() - since < bound_s, (
            f"a refit child still runs {bound_s} s after its client left")
        time.sleep(0.01)
    return time.monotonic() - since


def _metric(server: Server, name: str, label: str) -> float:
    text = httpx.get(server.url + "/metrics").text
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
               if line.startswith(name + "{") and label in line)


def _state(server: Server) -> tuple[list[int], Any]:
    store = ModelStore(server.store)
    return store.versions(OUSTER), store.active_version(OUSTER)


def test_a_refit_whose_client_left_is_killed_and_publishes_nothing(
    refit_server: Server, sim_fit: SimulatedScan
) -> None:
    files = _sets(sim_fit, N_SETS)
    # How long this refit takes with a client that waits (published, not activated).
    t0 = time.monotonic()
    r = httpx.post(refit_server.url + "/calibrate/modes", params={"sensor": OUSTER},
                   files=files, headers=ADMIN, timeout=120)
    full_s = time.monotonic() - t0
    assert r.status_code == 201, r.text[:300]
    versions, active = _state(refit_server)
    left0 = _metric(refit_server, "lidarseg_errors_total", 'kind="client_disconnect"')

    before = _descendants(refit_server)
    sock = _send(refit_server, "/calibrate/modes", {"sensor": OUSTER, "activate": "true"},
                 files)
    sent = time.monotonic()
    (child,) = _new_children(refit_server, before, 1, full_s)
    time.sleep(max(0.0, sent + 1.0 - time.monotonic()))
    assert _alive(child)  # still fitting when its client leaves
    sock.close()
    closed = time.monotonic()
    killed_s = _gone_after([child], closed, KILL_BOUND_S)
    # Until the refit would have been published, twice over: nothing is, nothing activated.
    time.sleep(max(0.0, sent + 2 * full_s + 1.0 - time.monotonic()))
    assert _state(refit_server) == (versions, active)
    assert _metric(refit_server, "lidarseg_errors_total",
                   'kind="client_disconnect"') == left0 + 1
    log = refit_server.log.read_text(errors="replace")
    assert "the refit was stopped and nothing was published" in log
    assert '"status":499' in log
    print(f"full refit {full_s:.2f} s; client left {closed - sent:.2f} s after sending; "
          f"child gone {killed_s * 1e3:.0f} ms later")


def test_a_refit_beyond_the_cap_gets_503_with_retry_after_at_once(
    refit_server: Server, sim_fit: SimulatedScan
) -> None:
    """Two fused refits (~30 s each) run; a third refit, and a registration with paired scans,
    are refused at once. Their clients then leave: the children go, the places come back."""
    versions, active = _state(refit_server)
    before = _descendants(refit_server)
    socks = [_send(refit_server, "/calibrate/fused", {"sensor": OUSTER}, _sets(sim_fit, 1))
             for _ in range(MAX_REFITS)]
    try:
        children = _new_children(refit_server, before, MAX_REFITS, 30.0)
        t0 = time.monotonic()
        r = httpx.post(refit_server.url + "/calibrate/modes", params={"sensor": OUSTER},
                       files=_sets(sim_fit, 1), headers=ADMIN, timeout=10)
        refused_s = time.monotonic() - t0
        assert r.status_code == 503, r.text[:300]
        assert int(r.headers["Retry-After"]) >= 1
        error = r.json()["error"]
        assert error.startswith(f"{MAX_REFITS} refits are already running in this worker")
        assert error.endswith(f"retry in {r.headers['Retry-After']} s")
        assert refused_s < 1.0, refused_s
        r = httpx.post(refit_server.url + "/profiles", headers=ADMIN, timeout=10,
                       files=[("metadata", ("metadata.json", b"{}", "application/json"))])
        assert r.status_code == 503 and "Retry-After" in r.headers, r.text[:300]
        assert all(_alive(p) for p in children)
    finally:
        for s in socks:
            s.close()
    closed = time.monotonic()
    killed_s = _gone_after(children, closed, KILL_BOUND_S)
    assert _state(refit_server) == (versions, active)
    # The abandoned refits gave their places back.
    r = httpx.post(refit_server.url + "/calibrate/modes", params={"sensor": OUSTER},
                   files=_sets(sim_fit, 1), headers=ADMIN, timeout=60)
    assert r.status_code == 201, r.text[:300]
    print(f"third refit refused in {refused_s * 1e3:.0f} ms; both children gone "
          f"{killed_s * 1e3:.0f} ms after their clients left")
