"""GET /metrics, the request log and request ids; multiprocess aggregation across workers."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from app.api.metrics import request_id_from, show_profiles
from tests.api.helpers import OUSTER, VELODYNE, kitti_bytes
from tests.simulator import SimulatedScan

REPO = Path(__file__).resolve().parents[2]


def samples(client: TestClient) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    resp = client.get("/metrics")
    assert resp.status_code == 200
    assert resp.headers["content-type"].startswith("text/plain")
    out = {}
    for fam in text_string_to_metric_families(resp.text):
        for s in fam.samples:
            out[(s.name, frozenset(s.labels.items()))] = s.value
    return out


def value(snap: dict[tuple[str, frozenset[tuple[str, str]]], float], name: str,
          **labels: str) -> float:
    return snap.get((name, frozenset(labels.items())), 0.0)


def test_required_metrics_are_exposed(client: TestClient) -> None:
    text = client.get("/metrics").text
    for name in ("lidarseg_requests_total", "lidarseg_request_duration_seconds",
                 "lidarseg_points_total", "lidarseg_profile_info", "lidarseg_errors_total",
                 "lidarseg_stage_seconds"):
        assert f"# TYPE {name.removesuffix('_total')}" in text, name
    snap = samples(client)
    assert value(snap, "lidarseg_profile_info", profile=OUSTER, version="1") == 1.0
    assert value(snap, "lidarseg_profile_info", profile=VELODYNE, version="1") == 1.0


def test_metrics_increment_with_route_templates(client: TestClient, sim: SimulatedScan) -> None:
    before = samples(client)
    n = len(sim.scan)
    for _ in range(2):
        resp = client.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                           headers={"Content-Type": "application/octet-stream"})
        assert resp.status_code == 200
    client.get(f"/profiles/{OUSTER}")
    client.get("/profiles/nope")
    client.post("/segment", content=b"x", headers={"Content-Type": "text/plain"})
    after = samples(client)

    def delta(name: str, **labels: str) -> float:
        return value(after, name, **labels) - value(before, name, **labels)

    assert delta("lidarseg_requests_total", endpoint="/segment", method="POST",
                 status="200") == 2
    assert delta("lidarseg_points_total", profile=OUSTER) == 2 * n
    assert delta("lidarseg_request_duration_seconds_count", endpoint="/segment",
                 profile=OUSTER) == 2
    # Route templates, never raw paths (low cardinality).
    assert delta("lidarseg_requests_total", endpoint="/profiles/{name}", method="GET",
                 status="200") == 1
    assert delta("lidarseg_requests_total", endpoint="/profiles/{name}", method="GET",
                 status="404") == 1
    assert not any(OUSTER in dict(k[1]).get("endpoint", "") for k in after)
    assert delta("lidarseg_errors_total", kind="not_found") == 1
    assert delta("lidarseg_errors_total", kind="unsupported_media_type") == 1
    assert delta("lidarseg_stage_seconds_count", stage="decode") == 2
    assert delta("lidarseg_stage_seconds_count", stage="alpha") == 2


def test_profile_info_follows_the_serving_version() -> None:
    from app.api.metrics import PROFILE_INFO

    show_profiles({"test-profile": 3})
    assert PROFILE_INFO.labels("test-profile", "3")._value.get() == 1.0
    show_profiles({"test-profile": 4})
    assert PROFILE_INFO.labels("test-profile", "3")._value.get() == 0.0
    assert PROFILE_INFO.labels("test-profile", "4")._value.get() == 1.0
    show_profiles({})
    assert PROFILE_INFO.labels("test-profile", "4")._value.get() == 0.0


def test_request_id_is_echoed_or_generated(client: TestClient) -> None:
    resp = client.get("/healthz", headers={"X-Request-ID": "abc-123"})
    assert resp.headers["X-Request-ID"] == "abc-123"
    generated = client.get("/healthz").headers["X-Request-ID"]
    assert len(generated) == 32 and int(generated, 16) >= 0
    hostile = client.get("/healthz", headers={"X-Request-ID": "a b\"<script>"})
    assert hostile.headers["X-Request-ID"] != "a b\"<script>"
    assert len(hostile.headers["X-Request-ID"]) == 32


def test_every_answer_says_nosniff(client: TestClient) -> None:
    """JSON answers and errors carried no X-Content-Type-Options (audit); the HTML pages did."""
    for resp in (client.get("/healthz"), client.get("/no/such"), client.get("/metrics"),
                 client.post("/segment", content=b"x", headers={"Content-Type": "text/plain"}),
                 client.get("/static/viewer.js")):
        assert resp.headers.get_list("X-Content-Type-Options") == ["nosniff"], resp.url


def test_request_id_validation() -> None:
    from starlette.datastructures import Headers

    assert request_id_from(Headers({"x-request-id": "x" * 128})) == "x" * 128
    assert request_id_from(Headers({"x-request-id": "x" * 129})) != "x" * 129


def test_one_json_log_line_per_request_without_the_body(
    client: TestClient, sim: SimulatedScan, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, logger="lidarseg.access"):
        client.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                    headers={"Content-Type": "application/octet-stream", "X-Request-ID": "r-1"})
    records = [r for r in caplog.records if r.name == "lidarseg.access"]
    assert len(records) == 1
    line = json.loads(records[0].getMessage())
    assert line == {
        "event": "request", "request_id": "r-1", "method": "POST", "route": "/segment",
        "status": 200, "duration_ms": line["duration_ms"], "points": len(sim.scan),
        "profile": OUSTER,
    }
    assert line["duration_ms"] > 0
    assert len(records[0].getMessage()) < 400  # never the body


_WORKER = """
import sys
from app.api.metrics import POINTS, render
POINTS.labels("mp-test").inc(int(sys.argv[1]))
if len(sys.argv) > 2:
    sys.stdout.write(render()[0].decode())
"""


def test_multiprocess_mode_aggregates_workers(tmp_path: Path) -> None:
    """Two processes write to PROMETHEUS_MULTIPROC_DIR; one scrape reports their sum."""
    env = {**os.environ, "PROMETHEUS_MULTIPROC_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-c", _WORKER, "5"], env=env, cwd=REPO, check=True)
    out = subprocess.run([sys.executable, "-c", _WORKER, "7", "render"], env=env, cwd=REPO,
                         check=True, capture_output=True, text=True).stdout
    got = {(s.name, frozenset(s.labels.items())): s.value
           for fam in text_string_to_metric_families(out) for s in fam.samples}
    assert got[("lidarseg_points_total", frozenset({("profile", "mp-test")}))] == 12.0


def test_a_dead_workers_profile_version_leaves_the_metrics(tmp_path: Path) -> None:
    """With --workers 2, a SIGKILLed worker's lidarseg_profile_info stayed at 1 for the
    version it served, on every scrape, after that version was rolled back (audit)."""
    import subprocess
    import sys

    from prometheus_client import CollectorRegistry, generate_latest
    from prometheus_client import multiprocess as prom_multiprocess

    from app.api.metrics import forget_dead_workers

    code = ("from app.api.metrics import show_profiles\n"
            "show_profiles({'ouster-os1-64': 2})\n")
    env = {**os.environ, "PROMETHEUS_MULTIPROC_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, cwd=REPO, timeout=120)

    def scrape() -> str:
        registry = CollectorRegistry()
        prom_multiprocess.MultiProcessCollector(registry, path=str(tmp_path))
        return generate_latest(registry).decode()

    shown = 'lidarseg_profile_info{profile="ouster-os1-64",version="2"} 1.0'
    assert shown in scrape()  # the worker is gone, its file is not
    forget_dead_workers(str(tmp_path))
    assert shown not in scrape()
