"""Liveness, readiness (before load, loaded, corrupt active version, empty store)."""

from __future__ import annotations

from pathlib import Path

from fastapi.testclient import TestClient

from app.main import create_app
from tests.api.helpers import OUSTER, VELODYNE, assert_error, kitti_bytes, make_settings
from tests.simulator import SimulatedScan


def test_healthz_is_200_even_before_startup(store_dir: Path) -> None:
    c = TestClient(create_app(make_settings(store_dir)))
    assert c.get("/healthz").status_code == 200
    assert c.get("/healthz").json() == {"status": "ok"}


def test_readyz_before_load_is_503(store_dir: Path) -> None:
    c = TestClient(create_app(make_settings(store_dir)))  # lifespan not run
    resp = c.get("/readyz")
    assert_error(resp, 503, contains="starting")
    assert resp.json()["ready"] is False


def test_readyz_when_loaded(client: TestClient) -> None:
    resp = client.get("/readyz")
    assert resp.status_code == 200
    body = resp.json()
    assert body["ready"] is True
    assert body["profiles"] == {
        OUSTER: {"active": 1, "serving": 1, "error": None},
        VELODYNE: {"active": 1, "serving": 1, "error": None},
    }


def test_corrupt_active_version_is_503_and_says_why(
    store_dir: Path, sim: SimulatedScan, sim_velodyne: SimulatedScan
) -> None:
    (store_dir / OUSTER / "1" / "alpha.onnx").write_bytes(b"not an onnx model")
    with TestClient(create_app(make_settings(store_dir))) as c:
        assert c.get("/healthz").status_code == 200
        resp = c.get("/readyz")
        msg = assert_error(resp, 503, contains=OUSTER)
        assert "checksum" in msg
        body = resp.json()
        assert body["ready"] is False
        assert body["profiles"][OUSTER]["serving"] is None
        assert "checksum" in body["profiles"][OUSTER]["error"]
        assert body["profiles"][VELODYNE]["serving"] == 1
        # The broken profile answers 503; the healthy one keeps serving (a scan of its own
        # sensor: a 64-beam scan named as a VLP-32C's would be a 422).
        seg = c.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                     headers={"Content-Type": "application/octet-stream"})
        assert_error(seg, 503, contains=OUSTER)
        ok = c.post("/segment", params={"sensor": VELODYNE},
                    content=kitti_bytes(sim_velodyne.scan),
                    headers={"Content-Type": "application/octet-stream"})
        assert ok.status_code == 200, ok.text
        assert ok.headers["X-Sensor-Profile"] == VELODYNE
        # Without sensor= the scan of the broken profile's sensor is not given to another.
        auto = c.post("/segment", content=kitti_bytes(sim.scan),
                      headers={"Content-Type": "application/octet-stream"})
        assert_error(auto, 422, contains="no sensor profile matches")
        assert [cand["sensor"] for cand in auto.json()["candidates"]] == [VELODYNE]


def test_empty_store_is_not_ready(tmp_path: Path) -> None:
    with TestClient(create_app(make_settings(tmp_path / "nothing-here"))) as c:
        assert c.get("/healthz").status_code == 200
        msg = assert_error(c.get("/readyz"), 503, contains="no profile")
        assert "nothing-here" not in msg
        assert c.get("/profiles").json() == {"profiles": []}
