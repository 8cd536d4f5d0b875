"""The real server over HTTP: real scans, refit while serving, activation, rollback, workers."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from app.client import LidarSegClient, LidarSegHTTPError
from app.reports.ontology import RELLIS_ONTOLOGY
from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes
from tests.conftest import RELLIS_OS1_LABELS, RELLIS_OS1_SCAN
from tests.e2e.server import BODY_LIMIT, Server, start_server, stop_server
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate

pytestmark = pytest.mark.e2e

OCTET = {"Content-Type": "application/octet-stream"}
ADMIN = {"Authorization": f"Bearer {TOKEN}"}


def labelled_ouster_scan(tmp_path: Path) -> tuple[Path, Path]:
    """The real RELLIS OS1 scan and labels when present, else a simulated pair written to disk."""
    if RELLIS_OS1_SCAN.exists() and RELLIS_OS1_LABELS.exists():
        return RELLIS_OS1_SCAN, RELLIS_OS1_LABELS
    sim = simulate(default_scene(), rows=64, cols=1024, gain=OUSTER_LIKE_GAIN, quantize=True,
                   scale=65535.0)
    scan, labels = tmp_path / "sim.bin", tmp_path / "sim.label"
    scan.write_bytes(kitti_bytes(sim.scan))
    labels.write_bytes(sim.labels.astype("<u4").tobytes())
    return scan, labels


def test_real_rellis_scans(server: Server, rellis_os1: tuple[Path, Path],
                           rellis_vlp: tuple[Path, Path]) -> None:
    os_scan, _ = rellis_os1
    body = os_scan.read_bytes()
    resp = httpx.post(server.url + "/segment", content=body, headers=OCTET, timeout=30)
    assert resp.status_code == 200, resp.text
    labels = np.frombuffer(resp.content, dtype="<u4")
    assert labels.shape == (131072,)
    h = resp.headers
    # No sensor, no scale given: the organised OS1 scan routes to Ouster and raw/65535 is undone.
    assert h["X-Sensor-Profile"] == OUSTER and h["X-Intensity-Scale"] == "65535"
    assert "organised 64x2048" in h["X-Routing"]
    xyz = np.frombuffer(body, dtype="<f4").reshape(-1, 4)[:, :3]
    no_return = ~np.any(xyz != 0, axis=1)
    assert np.all(labels[no_return] == 0)
    # RELLIS-3D ids only (the shipped model has learned concrete and fence too)
    assert set(np.unique(labels).tolist()) <= set(RELLIS_ONTOLOGY)
    assert (labels != 0).sum() > 10_000

    vel_scan, _ = rellis_vlp
    resp = httpx.post(server.url + "/segment", content=vel_scan.read_bytes(), headers=OCTET,
                      timeout=30)
    assert resp.status_code == 200, resp.text
    assert resp.headers["X-Sensor-Profile"] == VELODYNE
    assert resp.headers["X-Intensity-Scale"] == "1"
    assert np.frombuffer(resp.content, dtype="<u4").shape == (37334,)


class Hammer:
    """A thread sending /segment requests until stopped; records status, version, end time."""

    def __init__(self, url: str, body: bytes) -> None:
        self.url, self.body = url, body
        self.results: list[tuple[int, str, float]] = []
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(timeout=30) as http:
            while not self._stop.is_set():
                try:
                    r = http.post(self.url + "/segment", params={"sensor": OUSTER},
                                  content=self.body, headers=OCTET)
                    self.results.append((r.status_code, r.headers.get("X-Profile-Version", ""),
                                         time.monotonic()))
                except httpx.HTTPError as exc:
                    self.errors.append(repr(exc))

    def __enter__(self) -> Hammer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=60)


def test_refit_while_serving_then_activate_and_roll_back(server: Server, tmp_path: Path) -> None:
    scan_path, label_path = labelled_ouster_scan(tmp_path)
    body = scan_path.read_bytes()
    api = LidarSegClient(server.url, token=TOKEN, timeout=120)
    before = api.profile(OUSTER)
    old = before["active"]
    with Hammer(server.url, body) as hammer:
        time.sleep(0.3)
        t0 = time.monotonic()
        out = api.calibrate_modes([(scan_path, label_path)], sensor=OUSTER, activate=True)
        t1 = time.monotonic()
        new = out["version"]
        assert out["active"] is True and new == max(before["versions"]) + 1
        assert set(out["modes"]) == {"grass", "tree", "person", "bush", "puddle"}
        # Served right away by this worker.
        seen = api.segment_file(scan_path, sensor=OUSTER)
        assert seen.profile_version == new
        # Roll back, and keep segmenting.
        assert api.activate(OUSTER, old)["active"] == old
        assert api.segment_file(scan_path, sensor=OUSTER).profile_version == old
        time.sleep(0.3)
    assert not hammer.errors, hammer.errors[:3]
    statuses = {s for s, _, _ in hammer.results}
    assert statuses == {200}, statuses
    during = [r for r in hammer.results if t0 < r[2] < t1]
    print(f"refit {t1 - t0:.2f} s; /segment answered {len(during)} times meanwhile, "
          f"{len(hammer.results)} in all")
    # /segment kept answering while the refit ran (it ran in the threadpool, not the loop).
    assert len(during) >= 1, f"no /segment answered during a {t1 - t0:.1f} s refit"
    versions = {v for _, v, _ in hammer.results}
    assert {str(old), str(new)} <= versions
    assert hammer.results[-1][1] == str(old)


def test_client_and_operations_over_http(server: Server) -> None:
    with LidarSegClient(server.url) as api:
        assert api.health() == {"status": "ok"}
        assert api.ready()["ready"] is True
        names = [p["name"] for p in api.profiles()]
        assert {OUSTER, VELODYNE} <= set(names) and names == sorted(names)
        with pytest.raises(LidarSegHTTPError) as info:
            api.activate(OUSTER, 1)  # no token
        assert info.value.status == 401
    resp = httpx.post(server.url + "/segment", content=b"\0" * 13, headers=OCTET)
    assert resp.status_code == 400 and set(resp.json()) == {"error"}
    text = httpx.get(server.url + "/metrics").text
    for name in ("lidarseg_requests_total", "lidarseg_request_duration_seconds",
                 "lidarseg_points_total", "lidarseg_profile_info"):
        assert name in text


def test_body_limit_over_real_http(server: Server) -> None:
    """Declared and chunked bodies over the limit are refused with 413 by the real server."""
    too_big = BODY_LIMIT + (4 << 20)

    def chunks() -> Iterator[bytes]:
        for _ in range(too_big // 65536):
            yield b"\0" * 65536

    for content in (b"\0" * too_big, chunks()):
        resp = httpx.post(server.url + "/segment", params={"sensor": OUSTER}, content=content,
                          headers=OCTET, timeout=30)
        assert resp.status_code == 413
        assert set(resp.json()) == {"error"} and "limit" in resp.json()["error"]
    assert httpx.get(server.url + "/healthz").status_code == 200


def _scrape(url: str) -> dict[tuple[str, frozenset[tuple[str, str]]], float]:
    text = httpx.get(url + "/metrics").text
    return {(s.name, frozenset(s.labels.items())): s.value
            for fam in text_string_to_metric_families(text) for s in fam.samples}


@pytest.fixture(scope="module")
def two_workers(e2e_store_template: tuple[Path, bool],
                tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(e2e_store_template, tmp_path_factory.mktemp("e2e-workers"), workers=2)
    try:
        yield srv
    finally:
        stop_server(srv)


def test_the_workers_metrics_folder_is_removed_when_the_server_stops(
        e2e_store_template: tuple[Path, bool], tmp_path: Path) -> None:
    """lidarseg serve --workers 2 made a PROMETHEUS_MULTIPROC_DIR per start and left it."""
    import psutil

    srv = start_server(e2e_store_template, tmp_path, workers=2)
    try:
        workers = psutil.Process(srv.proc.pid).children(recursive=True)
        folders = {p.environ().get("PROMETHEUS_MULTIPROC_DIR") for p in workers} - {None}
        assert len(folders) == 1
        folder = Path(str(folders.pop()))
        assert folder.is_dir() and any(folder.iterdir())  # the workers' metric files
    finally:
        stop_server(srv)
    assert not folder.exists()


def test_two_workers_follow_activation_and_share_metrics(two_workers: Server) -> None:
    url = two_workers.url
    sim = simulate(default_scene(), rows=64, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True)
    body = kitti_bytes(sim.scan)
    api = LidarSegClient(url, token=TOKEN)
    old = api.profile(OUSTER)["active"]
    before = _scrape(url)
    key = ("lidarseg_requests_total",
           frozenset({("endpoint", "/segment"), ("method", "POST"), ("status", "200")}))
    n = 12
    # Fresh connections, so that requests spread over both worker processes.
    for _ in range(n):
        r = httpx.post(url + "/segment", params={"sensor": OUSTER}, content=body, headers=OCTET)
        assert r.status_code == 200
    after = _scrape(url)
    assert after[key] - before.get(key, 0.0) == n  # summed over both workers

    # Publish a copy of the active version, activate it through one worker: both workers must
    # serve it within a few reload polls.
    store = ModelStore(two_workers.store)
    files = store.verify(OUSTER, old)
    files.pop("checksums.json", None)
    target = store.publish(OUSTER, files)
    api.activate(OUSTER, target)
    try:
        time.sleep(1.0)  # 5 reload polls
        seen = set()
        for _ in range(n):
            r = httpx.post(url + "/segment", params={"sensor": OUSTER}, content=body,
                           headers=OCTET)
            seen.add(r.headers["X-Profile-Version"])
        assert seen == {str(target)}
    finally:
        api.activate(OUSTER, old)
