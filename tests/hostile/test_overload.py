"""Overload and pathological scans against a real server process (issue 15), short versions.

One server (1 worker, 1 pipeline slot, a 60 ms queue bound, a 0.5 s CPU budget per scan) for
the module. Bounded in count and time; the speed targets themselves are measured by
``make bench`` (bench/overload.py), so the bounds on /healthz here are generous: before this
work /healthz waited seconds to minutes behind such scans.
"""

from __future__ import annotations

import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.api.helpers import OUSTER, kitti_bytes
from tests.hostile.helpers import OCTET, assert_sentence
from tests.hostile.servers import HealthProbe, Server, start_limited, stop_server
from tests.simulator import SimulatedScan

pytestmark = pytest.mark.e2e

#: /healthz must answer within this while scans run (generous: a loaded CI machine).
HEALTH_BOUND_MS = 500.0
HEADERS = {"Content-Type": OCTET}


@pytest.fixture(scope="module")
def busy_server(e2e_store_template: tuple[Path, bool],
                tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    env = {"LIDARSEG_PIPELINE_SLOTS": "1", "LIDARSEG_MAX_QUEUE_MS": "60",
           "LIDARSEG_SCAN_CPU_BUDGET_S": "0.5"}
    srv = start_limited(e2e_store_template, tmp_path_factory.mktemp("overload"), env)
    try:
        yield srv
    finally:
        stop_server(srv)


@pytest.fixture(scope="module")
def scan_body(sim_fit: SimulatedScan) -> bytes:
    """A 64 x 2048 simulated OS1-like scan (2 MiB, like the real one)."""
    return kitti_bytes(sim_fit.scan)


def _segment(url: str, body: bytes, headers: dict[str, str] | None = None) -> httpx.Response:
    return httpx.post(url + "/segment", params={"sensor": OUSTER}, content=body,
                      headers={**HEADERS, **(headers or {})}, timeout=60)


def _assert_serves(url: str, body: bytes) -> None:
    """A normal scan gets its labels; 503s (a slot being replaced) are retried for 20 s."""
    for _ in range(40):
        r = _segment(url, body)
        if r.status_code != 503:
            break
        assert r.headers["Retry-After"].isdigit()
        time.sleep(0.5)
    assert r.status_code == 200, r.text
    assert re.search(r"(^|, )queue;dur=[0-9.]+", r.headers["Server-Timing"])


PLY_LINES = 1_999_999
PATHOLOGICAL = {
    # 80,000 copies of one point: 17.6 s in open3d's KD-tree before.
    "identical": (np.tile(np.array([10, 0, 0, 100], "<f4"), (80_000, 1)).tobytes(), OCTET),
    # 16 MB of ascii PLY: held both cores for more than 4 minutes before.
    "ascii-ply": (b"ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y"
                  b"\nproperty float z\nproperty float intensity\nend_header\n" % PLY_LINES
                  + b"1 2 3 4\n" * PLY_LINES, "application/x-ply"),
}


@pytest.mark.parametrize("case", sorted(PATHOLOGICAL))
def test_pathological_scans_end_in_an_answer_and_never_block_healthz(
    busy_server: Server, scan_body: bytes, case: str
) -> None:
    body, media_type = PATHOLOGICAL[case]
    with HealthProbe(busy_server.url) as probe:
        r = httpx.post(busy_server.url + "/segment", content=body,
                       headers={"Content-Type": media_type}, timeout=120)
    assert r.status_code == 200 or 400 <= r.status_code < 500, r.text
    if r.status_code != 200:
        assert isinstance(r.json()["error"], str)  # e.g. no profile matches such a cloud
    assert not probe.failures and probe.latencies_ms
    assert probe.worst_ms < HEALTH_BOUND_MS, probe.latencies_ms
    _assert_serves(busy_server.url, scan_body)


def test_random_cloud_of_the_maximum_size(busy_server: Server, scan_body: bytes) -> None:
    """2M random points (32 MB): bounded normals, then labels or a 4xx; /healthz answers."""
    rng = np.random.default_rng(0)
    rows = rng.uniform(-50, 50, (2_000_000, 4)).astype("<f4")
    rows[:, 3] = rng.integers(0, 256, 2_000_000)
    with HealthProbe(busy_server.url) as probe:
        r = httpx.post(busy_server.url + "/segment", content=rows.tobytes(), headers=HEADERS,
                       timeout=120)
    assert r.status_code == 200 or 400 <= r.status_code < 500, r.text
    assert not probe.failures and probe.worst_ms < HEALTH_BOUND_MS, probe.latencies_ms
    _assert_serves(busy_server.url, scan_body)


def test_a_scan_over_its_cpu_budget_is_a_422_and_its_slot_comes_back(
    busy_server: Server, scan_body: bytes
) -> None:
    before = httpx.get(busy_server.url + "/readyz").json()["pipeline"]["replaced"]
    body, media_type = PATHOLOGICAL["ascii-ply"]  # ~2 s of decoding: over the 0.5 s budget
    r = httpx.post(busy_server.url + "/segment", content=body,
                   headers={"Content-Type": media_type}, timeout=120)
    msg = assert_sentence(r, 422, contains="CPU time")
    assert "LIDARSEG_SCAN_CPU_BUDGET_S" in msg
    _assert_serves(busy_server.url, scan_body)  # waits for the replaced slot if need be
    ready = httpx.get(busy_server.url + "/readyz")
    assert ready.status_code == 200 and ready.json()["pipeline"]["replaced"] > before


def test_overload_is_refused_at_once_with_retry_after(busy_server: Server,
                                                      scan_body: bytes) -> None:
    """16 clients, one slot, 60 ms bound: answers or 503 + Retry-After; nothing else."""
    results: list[tuple[int, str, str]] = []
    errors: list[str] = []
    lock = threading.Lock()

    def client() -> None:
        with httpx.Client(timeout=30) as http:
            for _ in range(6):
                try:
                    r = http.post(busy_server.url + "/segment", params={"sensor": OUSTER},
                                  content=scan_body, headers=HEADERS)
                except httpx.HTTPError as exc:
                    with lock:
                        errors.append(repr(exc))
                    continue
                with lock:
                    results.append((r.status_code, r.headers.get("Retry-After", ""), r.text))

    with HealthProbe(busy_server.url) as probe:
        threads = [threading.Thread(target=client) for _ in range(16)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
    assert not errors, errors[:3]
    statuses = {s for s, _, _ in results}
    assert statuses <= {200, 503}, statuses
    assert 200 in statuses and 503 in statuses, statuses
    for status, retry, text in results:
        if status == 503:
            assert retry.isdigit() and int(retry) >= 1
            assert '"error"' in text and "capacity" in text
    assert not probe.failures and probe.worst_ms < HEALTH_BOUND_MS
    metrics = httpx.get(busy_server.url + "/metrics").text
    rejected = re.findall(r'^lidarseg_rejected_total\{reason="(\w+)"\} ([0-9.e+]+)', metrics,
                          re.M)
    assert sum(float(v) for _, v in rejected) >= sum(1 for s, _, _ in results if s == 503)
    assert re.search(r"^lidarseg_queue_seconds_count [1-9]", metrics, re.M)


def test_deadline_header(busy_server: Server, scan_body: bytes) -> None:
    bad = _segment(busy_server.url, scan_body, headers={"X-Deadline-Ms": "soon"})
    assert_sentence(bad, 422, contains="X-Deadline-Ms")
    # A deadline shorter than a scan takes cannot be met even with an idle pipeline.
    r = _segment(busy_server.url, scan_body, headers={"X-Deadline-Ms": "1"})
    assert_sentence(r, 503, contains="X-Deadline-Ms")
    assert r.headers["Retry-After"] == "1"
    ok = _segment(busy_server.url, scan_body, headers={"X-Deadline-Ms": "60000"})
    assert ok.status_code == 200
