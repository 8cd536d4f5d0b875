"""Admin refits over HTTP: authentication, multipart validation, new versions, activation."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api import to_jsonable
from app.main import create_app
from app.store import ModelStore
from tests.api.helpers import (
    OUSTER,
    TOKEN,
    VELODYNE,
    assert_error,
    kitti_bytes,
    make_settings,
)
from tests.simulator import SimulatedScan

FileParts = list[tuple[str, tuple[str, bytes, str]]]


def mode_parts(sim: SimulatedScan, n: int = 1) -> FileParts:
    parts: FileParts = []
    for i in range(n):
        parts.append(("scan", (f"scan{i}.bin", kitti_bytes(sim.scan), "application/octet-stream")))
        parts.append(("labels", (f"scan{i}.label", sim.labels.astype("<u4").tobytes(),
                                 "application/octet-stream")))
    return parts


def q_parts(os_sim: SimulatedScan, vel_sim: SimulatedScan) -> FileParts:
    octet = "application/octet-stream"
    return [
        ("ouster_scan", ("os.bin", kitti_bytes(os_sim.scan), octet)),
        ("ouster_labels", ("os.label", os_sim.labels.astype("<u4").tobytes(), octet)),
        ("velodyne_scan", ("vel.bin", kitti_bytes(vel_sim.scan), octet)),
        ("velodyne_labels", ("vel.label", vel_sim.labels.astype("<u4").tobytes(), octet)),
    ]


def segment_version(client: TestClient, sim: SimulatedScan) -> str:
    resp = client.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                       headers={"Content-Type": "application/octet-stream"})
    assert resp.status_code == 200, resp.text
    return resp.headers["X-Profile-Version"]


# ------------------------------------------------------------------ authentication
def test_admin_disabled_without_token_is_403(store_dir: Path, sim: SimulatedScan) -> None:
    settings = make_settings(store_dir, admin_token=None)
    with TestClient(create_app(settings)) as c:
        for path in ("/calibrate/modes", "/calibrate/q"):
            resp = c.post(path, params={"sensor": OUSTER}, files=mode_parts(sim),
                          headers={"Authorization": f"Bearer {TOKEN}"})
            assert_error(resp, 403, contains="LIDARSEG_ADMIN_TOKEN")
        resp = c.post(f"/profiles/{OUSTER}/activate", params={"version": 1})
        assert_error(resp, 403, contains="LIDARSEG_ADMIN_TOKEN")


@pytest.mark.parametrize(
    "header",
    [None, "Bearer wrong-token", f"Basic {TOKEN}", "Bearer", f"bearer {TOKEN}x", f"{TOKEN}"],
)
def test_missing_or_invalid_token_is_401(
    client: TestClient, sim: SimulatedScan, header: str | None
) -> None:
    headers = {} if header is None else {"Authorization": header}
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=mode_parts(sim),
                       headers=headers)
    assert_error(resp, 401)
    assert resp.headers["WWW-Authenticate"].startswith("Bearer")
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 1}, headers=headers)
    assert_error(resp, 401)


def test_scheme_is_case_insensitive(client: TestClient) -> None:
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                       headers={"Authorization": f"bearer {TOKEN}"})
    assert resp.status_code == 200, resp.text


# ------------------------------------------------------------------ refit and rollback
def test_modes_refit_publishes_activates_and_rolls_back(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan, store_dir: Path
) -> None:
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=mode_parts(sim_fit),
                       headers=admin)
    assert resp.status_code == 201, resp.text
    body = resp.json()
    assert set(body) == {"sensor", "version", "active", "modes", "report"}
    assert body["sensor"] == OUSTER and body["version"] == 2 and body["active"] is False
    assert set(body["modes"]) == {"grass", "tree", "person", "bush", "puddle"}
    assert all(isinstance(v, float) and v > 0 for v in body["modes"].values())
    assert isinstance(body["report"], dict) and body["report"]
    # The report names the version it was fitted from: the serving one.
    assert body["report"]["base_version"] == 1
    # Published but not active: still serving version 1.
    store = ModelStore(store_dir)
    assert store.versions(OUSTER) == [1, 2] and store.active_version(OUSTER) == 1
    assert segment_version(client, sim_fit) == "1"
    detail = client.get(f"/profiles/{OUSTER}").json()
    assert detail["versions"] == [1, 2] and detail["active"] == 1

    resp = client.post("/calibrate/modes", params={"sensor": OUSTER, "activate": "true"},
                       files=mode_parts(sim_fit, n=2), headers=admin)
    assert resp.status_code == 201, resp.text
    assert resp.json()["version"] == 3 and resp.json()["active"] is True
    assert store.active_version(OUSTER) == 3
    assert segment_version(client, sim_fit) == "3"

    # Rollback.
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 1}, headers=admin)
    assert resp.status_code == 200, resp.text
    assert resp.json() == {"name": OUSTER, "active": 1, "serving": 1}
    assert segment_version(client, sim_fit) == "1"
    report = client.get(f"/profiles/{OUSTER}/versions/3/report").json()
    stored = json.loads(ModelStore(store_dir).verify(OUSTER, 3)["report.json"])
    assert report == to_jsonable(stored)
    # Refitted while version 3 serves: fitted from 3.
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 3}, headers=admin)
    assert resp.status_code == 200, resp.text
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=mode_parts(sim_fit),
                       headers=admin)
    assert resp.status_code == 201, resp.text
    assert resp.json()["version"] == 4 and resp.json()["report"]["base_version"] == 3


def test_q_refit_publishes_a_velodyne_version(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan, sim_velodyne: SimulatedScan
) -> None:
    resp = client.post("/calibrate/q", params={"sensor": VELODYNE},
                       files=q_parts(sim_fit, sim_velodyne), headers=admin)
    assert resp.status_code == 201, resp.text
    body = resp.json()
    assert set(body) == {"sensor", "version", "active", "coefficients", "domain", "report"}
    assert body["sensor"] == VELODYNE and body["version"] == 2 and body["active"] is False
    lo, hi = body["domain"]
    assert 0 <= lo < hi
    assert len(body["coefficients"]) >= 1 and all(np.isfinite(body["coefficients"]))
    assert body["report"]["reference_profile"] == OUSTER
    assert body["report"]["reference_version"] == 1


def test_q_refit_of_the_reference_profile_is_422(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan, sim_velodyne: SimulatedScan
) -> None:
    resp = client.post("/calibrate/q", params={"sensor": OUSTER},
                       files=q_parts(sim_fit, sim_velodyne), headers=admin)
    assert_error(resp, 422, contains="reference")


# ------------------------------------------------------------------ validation
def test_unknown_sensor_is_404(client: TestClient, admin: dict[str, str],
                               sim: SimulatedScan) -> None:
    for sensor in ("hokuyo", "../ouster-os1-64", "OUSTER"):
        resp = client.post("/calibrate/modes", params={"sensor": sensor}, files=mode_parts(sim),
                           headers=admin)
        assert_error(resp, 404)


def test_missing_sensor_is_422(client: TestClient, admin: dict[str, str],
                               sim: SimulatedScan) -> None:
    resp = client.post("/calibrate/modes", files=mode_parts(sim), headers=admin)
    assert_error(resp, 422, contains="sensor")


def test_incomplete_pairs_are_422_naming_the_missing_part(
    client: TestClient, admin: dict[str, str], sim: SimulatedScan
) -> None:
    parts = mode_parts(sim, n=2)[:-1]  # the second labels part is missing
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=parts, headers=admin)
    assert_error(resp, 422, contains="'labels'")
    only_scan = [p for p in mode_parts(sim) if p[0] == "scan"]
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=only_scan,
                       headers=admin)
    assert_error(resp, 422, contains="'labels'")
    q = q_parts(sim, sim)[:3]
    resp = client.post("/calibrate/q", params={"sensor": VELODYNE}, files=q, headers=admin)
    assert_error(resp, 422, contains="velodyne_labels")


def test_unexpected_or_non_file_parts_are_422(
    client: TestClient, admin: dict[str, str], sim: SimulatedScan
) -> None:
    parts = [*mode_parts(sim), ("scans", ("x.bin", b"\0" * 16, "application/octet-stream"))]
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=parts, headers=admin)
    assert_error(resp, 422, contains="'scans'")
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, data={"scan": "abc"},
                       files=[p for p in mode_parts(sim) if p[0] == "labels"], headers=admin)
    assert_error(resp, 422, contains="file upload")


def test_empty_form_is_422(client: TestClient, admin: dict[str, str]) -> None:
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, headers=admin,
                       content=b"--b--\r\n")
    # A non-multipart content type is refused first ...
    assert_error(resp, 415)
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER},
                       headers={**admin, "Content-Type": "multipart/form-data; boundary=b"},
                       content=b"--b--\r\n")
    # ... an empty multipart form names what is needed.
    assert_error(resp, 422, contains="scan")


def test_label_count_mismatch_is_422(client: TestClient, admin: dict[str, str],
                                     sim: SimulatedScan) -> None:
    parts = mode_parts(sim)
    parts[1] = ("labels", ("short.label", sim.labels[:-10].astype("<u4").tobytes(),
                           "application/octet-stream"))
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=parts, headers=admin)
    msg = assert_error(resp, 422, contains="labels")
    assert "set 1" in msg and "short.label" in msg


def test_malformed_scan_part_is_400_naming_the_part(
    client: TestClient, admin: dict[str, str], sim: SimulatedScan
) -> None:
    parts = mode_parts(sim)
    parts[0] = ("scan", ("broken.bin", b"\0" * 13, "application/octet-stream"))
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=parts, headers=admin)
    msg = assert_error(resp, 400)
    assert "set 1" in msg and "broken.bin" in msg


def test_scan_part_type_comes_from_content_type_or_extension(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan
) -> None:
    from app.formats import encode_scan

    ply = encode_scan(sim_fit.scan, "application/x-ply")
    labels = ("l.label", sim_fit.labels.astype("<u4").tobytes(), "application/octet-stream")
    # Generic octet-stream with a .ply name: decoded as PLY.
    parts = [("scan", ("s.ply", ply, "application/octet-stream")), ("labels", labels)]
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=parts, headers=admin)
    assert resp.status_code == 201, resp.text
    # An unknown type with an unknown extension: 415.
    parts = [("scan", ("s.txt", ply, "text/plain")), ("labels", labels)]
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=parts, headers=admin)
    assert_error(resp, 415, contains="s.txt")


def test_not_multipart_is_415(client: TestClient, admin: dict[str, str]) -> None:
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, json={"scan": [1, 2]},
                       headers=admin)
    assert_error(resp, 415, contains="multipart/form-data")


def test_part_over_the_limit_is_413(store_dir: Path, admin: dict[str, str],
                                    sim: SimulatedScan) -> None:
    settings = make_settings(store_dir, max_part_bytes=64 * 1024)
    with TestClient(create_app(settings)) as c:
        resp = c.post("/calibrate/modes", params={"sensor": OUSTER}, files=mode_parts(sim),
                      headers=admin)
        assert_error(resp, 413, contains="'scan'")
    assert ModelStore(store_dir).versions(OUSTER) == [1]


def test_malformed_multipart_is_400(client: TestClient, admin: dict[str, str]) -> None:
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER},
                       headers={**admin, "Content-Type": "multipart/form-data"},
                       content=b"garbage")
    assert_error(resp, 400, contains="multipart")


def test_upload_temp_files_are_closed(client: TestClient, admin: dict[str, str],
                                      sim: SimulatedScan) -> None:
    """Parts over 1 MiB spool to temporary files; none may stay open after the request."""
    big = [("scan", ("big.bin", b"\0" * 13 + b"\0" * (3 << 20), "application/octet-stream")),
           ("labels", ("l.label", b"\0" * 4, "application/octet-stream"))]

    def open_fds() -> int:
        return len(os.listdir("/proc/self/fd"))

    client.get("/healthz")
    before = open_fds()
    for _ in range(3):
        resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=big,
                           headers=admin)
        assert_error(resp, 400)
    assert open_fds() <= before


def test_fused_refit_publishes_a_version_that_serves(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan, store_dir: Path
) -> None:
    resp = client.post("/calibrate/fused", params={"sensor": OUSTER, "activate": "true"},
                       files=mode_parts(sim_fit), headers=admin)
    assert resp.status_code == 201, resp.text
    body = resp.json()
    assert body["sensor"] == OUSTER and body["version"] == 2 and body["active"] is True
    assert body["classifier"] in ("fused", "modes")
    assert "classifier_selection" in body["report"]
    assert (store_dir / OUSTER / "2" / "fused.onnx").is_file()
    assert segment_version(client, sim_fit) == "2"


def test_fused_refit_needs_admin(client: TestClient, sim_fit: SimulatedScan) -> None:
    resp = client.post("/calibrate/fused", params={"sensor": OUSTER}, files=mode_parts(sim_fit))
    assert resp.status_code == 401


def test_a_scan_with_a_few_impossible_intensities_is_refitted_as_it_is_segmented(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan
) -> None:
    """/segment?sensor= masks a few impossible intensities (label 0) before checking the scan
    against the profile; a refit upload goes through the same check, so the same scan is
    accepted by both (it was a 422 from the refit when the upload was checked unmasked)."""
    rows = np.empty((len(sim_fit.scan), 4), "<f4")
    rows[:, :3] = sim_fit.scan.xyz
    rows[:, 3] = sim_fit.scan.intensity
    hits = np.flatnonzero(sim_fit.hit)
    rows[hits[::40], 3] = 1e30  # 2.5 % of the returns beyond any raw count
    rows[hits[20::40], 3] = -3.0
    resp = client.post("/segment", params={"sensor": OUSTER}, content=rows.tobytes(),
                       headers={"Content-Type": "application/octet-stream"})
    assert resp.status_code == 200, resp.text
    files = [("scan", ("s.bin", rows.tobytes(), "application/octet-stream")),
             ("labels", ("s.label", sim_fit.labels.astype("<u4").tobytes(),
                         "application/octet-stream"))]
    resp = client.post("/calibrate/modes", params={"sensor": OUSTER}, files=files, headers=admin)
    assert resp.status_code == 201, resp.text
