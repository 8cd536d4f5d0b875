"""The admission gate (app.api.gate): an overloaded /segment refused from its head alone."""

from __future__ import annotations

from fastapi.testclient import TestClient
from prometheus_client import REGISTRY
from starlette.datastructures import Headers

from app.api.admission import Admission
from app.api.gate import refusal_for
from tests.api.helpers import OUSTER, assert_error, kitti_bytes
from tests.simulator import SimulatedScan

OCTET = "application/octet-stream"


def _rejected() -> float:
    return REGISTRY.get_sample_value("lidarseg_rejected_total",
                                     {"reason": "expected_wait"}) or 0.0


def test_the_gate_answers_a_refused_scan_before_the_route(client: TestClient,
                                                          sim: SimulatedScan) -> None:
    before = _rejected()
    # X-Deadline-Ms: 1 cannot be met even by an idle pipeline; the invalid intensity_scale
    # shows that the route (which would answer 422) never saw the request.
    resp = client.post("/segment", params={"sensor": OUSTER, "intensity_scale": "-1"},
                       content=kitti_bytes(sim.scan),
                       headers={"Content-Type": OCTET, "X-Deadline-Ms": "1"})
    assert_error(resp, 503, contains="X-Deadline-Ms")
    assert resp.headers["Retry-After"] == "1"
    assert resp.headers["X-Request-ID"]  # the observability middleware saw it
    assert "connection" not in resp.headers  # keep-alive: the unread body is discarded
    assert _rejected() == before + 1
    assert REGISTRY.get_sample_value(
        "lidarseg_requests_total", {"endpoint": "/segment", "method": "POST", "status": "503"})
    # The same scan with time to spare is labelled.
    ok = client.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                     headers={"Content-Type": OCTET, "X-Deadline-Ms": "60000"})
    assert ok.status_code == 200, ok.text


def test_requests_the_route_answers_with_another_error_pass_the_gate(
        client: TestClient, sim: SimulatedScan) -> None:
    body = kitti_bytes(sim.scan)
    bad_type = client.post("/segment", content=body,
                           headers={"Content-Type": "text/plain", "X-Deadline-Ms": "1"})
    assert_error(bad_type, 415)
    bad_deadline = client.post("/segment", content=body,
                               headers={"Content-Type": OCTET, "X-Deadline-Ms": "soon"})
    assert_error(bad_deadline, 422, contains="X-Deadline-Ms")


def test_refusal_for_follows_the_admission() -> None:
    adm = Admission(slots=1, max_wait_s=0.1, max_waiting=8, prior_service_s=0.06)
    head = Headers({"content-type": OCTET})
    assert refusal_for(adm, head) is None
    adm.admit()
    adm.admit()
    refused = refusal_for(adm, head)
    assert refused is not None and refused.retry_after_s >= 1
    assert adm.pending == 2  # the gate admits nothing
    assert refusal_for(adm, Headers({"content-type": "text/plain"})) is None
