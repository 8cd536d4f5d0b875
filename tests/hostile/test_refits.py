"""/calibrate refits and registrations with paired scans against a real server process: the
fit runs in a child process of its own (app.api.refits), so the worker's event loop keeps
answering; a bad upload found there still comes back as the same one-sentence 4xx, a scan of
another sensor is refused, and concurrent activations each answer their own change."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import psutil
import pytest

from app.store import CHECKSUMS, ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes
from tests.conftest import DATA_DIR, require
from tests.hostile.helpers import OCTET
from tests.hostile.servers import HealthProbe, Server, start_limited, stop_server
from tests.simulator import SimulatedScan

pytestmark = pytest.mark.e2e

ADMIN = {"Authorization": f"Bearer {TOKEN}"}
#: /healthz must answer within this while a refit runs (generous: a loaded CI machine; before
#: the refits moved out of the worker, a large upload kept it waiting 1.25-1.62 s).
HEALTH_BOUND_MS = 500.0


@pytest.fixture(scope="module")
def refit_server(e2e_store_template: tuple[Path, bool],
                 tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_limited(e2e_store_template, tmp_path_factory.mktemp("refits"),
                        {"LIDARSEG_PIPELINE_SLOTS": "1"})
    try:
        yield srv
    finally:
        stop_server(srv)


def _pair(scan: bytes, labels: bytes) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("scan", ("s.bin", scan, OCTET)), ("labels", ("l.label", labels, OCTET))]


def _cpu(pid: int) -> tuple[float, float]:
    """(CPU seconds of the worker process itself, CPU seconds of the processes its tree has
    reaped: finished children such as a refit's)."""
    worker = psutil.Process(pid)
    own = worker.cpu_times()
    reaped = 0.0
    for p in [worker, *worker.children(recursive=True)]:
        try:
            t = p.cpu_times()
        except psutil.NoSuchProcess:
            continue
        reaped += t.children_user + t.children_system
    return own.user + own.system, reaped


def _versions(server: Server, profile: str = OUSTER) -> list[int]:
    return list(httpx.get(f"{server.url}/profiles/{profile}").json()["versions"])


def test_a_refit_runs_outside_the_worker_and_healthz_answers(
    refit_server: Server, sim_fit: SimulatedScan
) -> None:
    before = _versions(refit_server)
    own0, reaped0 = _cpu(refit_server.proc.pid)
    with HealthProbe(refit_server.url) as probe:
        r = httpx.post(refit_server.url + "/calibrate/modes", params={"sensor": OUSTER},
                       files=_pair(kitti_bytes(sim_fit.scan),
                                   sim_fit.labels.astype("<u4").tobytes()),
                       headers=ADMIN, timeout=300)
    assert r.status_code == 201, r.text
    assert _versions(refit_server) == [*before, r.json()["version"]]
    own1, reaped1 = _cpu(refit_server.proc.pid)
    # The decoding and the fit were done by a finished child, not by the worker itself.
    assert reaped1 - reaped0 > own1 - own0, (own1 - own0, reaped1 - reaped0)
    assert not probe.failures and probe.worst_ms < HEALTH_BOUND_MS, probe.latencies_ms


def test_a_bad_upload_found_by_the_refit_process_is_a_4xx(
    refit_server: Server, sim_fit: SimulatedScan
) -> None:
    before = _versions(refit_server)
    labels = sim_fit.labels.astype("<u4").tobytes()[:-4]  # one label short
    r = httpx.post(refit_server.url + "/calibrate/fused", params={"sensor": OUSTER},
                   files=_pair(kitti_bytes(sim_fit.scan), labels), headers=ADMIN, timeout=300)
    assert r.status_code == 422, r.text
    error = r.json()["error"]
    assert error.startswith("set 1, part 'labels' ('l.label'): ")
    assert "labels for a scan of" in error
    assert _versions(refit_server) == before


def test_a_scan_of_another_sensor_is_refused_before_anything_is_published(
    refit_server: Server, sim_fit: SimulatedScan
) -> None:
    """An OS1-like 64 x 2048 scan sent to refit the VLP-32C is refused as /segment?sensor=
    refuses it; before, it was fitted and published (a Q(r) of 65535)."""
    before = _versions(refit_server, VELODYNE)
    r = httpx.post(refit_server.url + "/calibrate/modes", params={"sensor": VELODYNE},
                   files=_pair(kitti_bytes(sim_fit.scan), sim_fit.labels.astype("<u4").tobytes()),
                   headers=ADMIN, timeout=300)
    assert r.status_code == 422, r.text
    assert r.json()["error"].startswith(f"set 1, the scan is not a scan of {VELODYNE}: ")
    assert "omit sensor" not in r.json()["error"]  # a refit needs its profile
    assert r.json()["candidates"]
    assert _versions(refit_server, VELODYNE) == before


VLP32C_YAML = DATA_DIR / "velodyne-calibration" / "VeloView-VLP-32C.yaml"


def _registration(name: str, reference: SimulatedScan,
                  new: SimulatedScan) -> list[tuple[str, tuple[str, bytes, str]]]:
    """``POST /profiles`` multipart: a VLP-32C from VeloView's YAML, inheriting the VLP-32C
    profile, with one labelled pair (``reference``: the Ouster reference's scan)."""
    meta = json.dumps({"name": name, "from": VELODYNE,
                       "velodyne_calibration": VLP32C_YAML.read_text()}).encode()
    return [("metadata", ("metadata.json", meta, "application/json")),
            ("ouster_scan", ("os.bin", kitti_bytes(reference.scan), OCTET)),
            ("ouster_labels", ("os.label", reference.labels.astype("<u4").tobytes(), OCTET)),
            ("velodyne_scan", ("vel.bin", kitti_bytes(new.scan), OCTET)),
            ("velodyne_labels", ("vel.label", new.labels.astype("<u4").tobytes(), OCTET))]


def test_a_registration_with_pairs_fits_outside_the_worker(
    refit_server: Server, sim_fit: SimulatedScan, sim_velodyne: SimulatedScan
) -> None:
    """Before, the pairs were decoded and Q(r) fitted in the worker's threadpool."""
    require(VLP32C_YAML)
    own0, reaped0 = _cpu(refit_server.proc.pid)
    with HealthProbe(refit_server.url) as probe:
        r = httpx.post(refit_server.url + "/profiles", headers=ADMIN, timeout=300,
                       files=_registration("vlp32c-paired", sim_fit, sim_velodyne))
    assert r.status_code == 201, r.text
    assert r.json()["report"]["intensity"]["source"] == "paired scans"
    assert _versions(refit_server, "vlp32c-paired") == [1]
    own1, reaped1 = _cpu(refit_server.proc.pid)
    # A finished child decoded the pairs and fitted (0.13 s measured; none before). The
    # worker's own share (0.19 s) is the multipart parsing, which the refits share.
    assert reaped1 - reaped0 >= 0.05, (own1 - own0, reaped1 - reaped0)
    assert not probe.failures and probe.worst_ms < HEALTH_BOUND_MS, probe.latencies_ms


@pytest.mark.parametrize("swap", ["new", "reference"])
def test_a_registration_pair_of_another_sensor_is_refused(
    refit_server: Server, sim_fit: SimulatedScan, sim_velodyne: SimulatedScan, swap: str
) -> None:
    """An OS1-like scan as the new VLP-32C's (or the reverse) is refused, nothing registered;
    before, the new sensor's scan was fitted whatever it was."""
    require(VLP32C_YAML)
    name = f"vlp32c-wrong-{swap}"
    reference, new = (sim_fit, sim_fit) if swap == "new" else (sim_velodyne, sim_velodyne)
    r = httpx.post(refit_server.url + "/profiles", headers=ADMIN, timeout=300,
                   files=_registration(name, reference, new))
    assert r.status_code == 422, r.text
    which = "the new sensor's scan" if swap == "new" else "the reference scan"
    assert r.json()["error"].startswith(f"set 1, {which} is not a scan of ")
    assert httpx.get(f"{refit_server.url}/profiles/{name}").status_code == 404


def test_concurrent_activations_each_answer_their_own_version(refit_server: Server) -> None:
    """Rounds of 8 simultaneous activations of 4 versions: every answer names the version its
    own request activated (before activations were serialised, 25 of 40 named another's)."""
    store = ModelStore(refit_server.store)
    files = {k: v for k, v in store.verify(OUSTER, 1).items() if k != CHECKSUMS}
    versions = [1, *(store.publish(OUSTER, files) for _ in range(3))]
    answers: list[tuple[int, int, dict[str, object]]] = []

    def activate(v: int) -> None:
        r = httpx.post(f"{refit_server.url}/profiles/{OUSTER}/activate", params={"version": v},
                       headers=ADMIN, timeout=60)
        answers.append((v, r.status_code, r.json()))

    for _ in range(5):
        threads = [threading.Thread(target=activate, args=(versions[i % 4],)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    wrong = [a for a in answers
             if a[1] != 200 or a[2].get("active") != a[0] or a[2].get("serving") != a[0]]
    assert len(answers) == 40 and not wrong, wrong
