"""Faults (issue 6, item 3): kill -9 mid-publish, concurrent refits, a disk that refuses
writes, corrupted stored versions.

Real server processes (``tests/e2e/server.py``) over copies of the API tests' fixture store:
small and fast to refit (~0.1 s), so a kill can be aimed at the publish itself.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.service import LidarSegService
from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes, make_settings
from tests.e2e.server import Server, start_server, stop_server
from tests.hostile.helpers import OCTET, assert_sentence, assert_store_intact, store_digest
from tests.simulator import OUSTER_LIKE_GAIN, SimulatedScan, default_scene, simulate

pytestmark = pytest.mark.e2e

ADMIN = {"Authorization": f"Bearer {TOKEN}"}
Files = list[tuple[str, tuple[str, bytes, str]]]


@pytest.fixture(scope="module")
def small_pair() -> tuple[bytes, bytes]:
    """A 64 x 1024 labelled OS1-64-like scan (an Ouster mode: a refit refuses another
    sensor's scan) with at least 50 points of every class beyond 6 m. Its upload is exactly
    1 MiB, which stays in memory: Starlette spools a part to disk only once it is *over*
    1 MiB, and the disk tests below must fail at the store's write, not the upload's."""
    s = simulate(default_scene(), rows=64, cols=1024, gain=OUSTER_LIKE_GAIN, quantize=True)
    return kitti_bytes(s.scan), s.labels.astype("<u4").tobytes()


@pytest.fixture(scope="module")
def os1_body(sim: SimulatedScan) -> bytes:
    """A 64 x 512 OS1-64-like scan (an OS1-64's beams, raw counts): what OUSTER serves."""
    return kitti_bytes(sim.scan)


@pytest.fixture(scope="module")
def vlp_body(sim_velodyne: SimulatedScan) -> bytes:
    """An unorganised scan with the VLP-32C's beams and 8-bit intensity: what VELODYNE serves."""
    return kitti_bytes(sim_velodyne.scan)


def mode_files(pair: tuple[bytes, bytes]) -> Files:
    return [("scan", ("s.bin", pair[0], OCTET)), ("labels", ("s.label", pair[1], OCTET))]


def refit(url: str, pair: tuple[bytes, bytes], activate: bool = True,
          timeout: float = 60) -> httpx.Response:
    return httpx.post(f"{url}/calibrate/modes",
                      params={"sensor": OUSTER, "activate": str(activate).lower()},
                      files=mode_files(pair), headers=ADMIN, timeout=timeout)


def served_version(url: str, body: bytes, sensor: str = OUSTER) -> str:
    resp = httpx.post(f"{url}/segment", params={"sensor": sensor}, content=body,
                      headers={"Content-Type": OCTET}, timeout=30)
    assert resp.status_code == 200, resp.text
    return resp.headers["X-Profile-Version"]


def assert_no_partial_version(store: Path) -> None:
    """Every numbered version verifies; anything else in a profile folder is a ``.tmp-*``
    leftover (ignored by readers) or ACTIVE / .lock."""
    ms = ModelStore(store)
    for name in (OUSTER, VELODYNE):
        for version in ms.versions(name):
            ms.verify(name, version)
        for entry in (store / name).iterdir():
            assert (entry.name.isdigit() or entry.name in ("ACTIVE", ".lock")
                    or entry.name.startswith(".tmp-")), entry


# ------------------------------------------------------------------ kill -9 during a refit
def _kill_when(server: Server, trigger: str | float) -> str:
    """SIGKILL the server after ``trigger`` seconds, or as soon as a new entry whose name
    starts with ``trigger`` appears in the profile folder. Returns what was seen."""
    pdir = server.store / OUSTER
    old = set(os.listdir(pdir))
    seen = "delay"
    if isinstance(trigger, float):
        time.sleep(trigger)
    else:
        deadline = time.monotonic() + 10
        seen = "missed"
        while time.monotonic() < deadline:
            new = [n for n in os.listdir(pdir) if n not in old and n.startswith(trigger)]
            if new:
                seen = new[0]
                break
    os.killpg(os.getpgid(server.proc.pid), signal.SIGKILL)
    server.proc.wait(timeout=10)
    return seen


def _phase(store: Path, old_versions: list[int], old_active: int) -> str:
    ms = ModelStore(store)
    tmp = [p.name for p in (store / OUSTER).iterdir() if p.name.startswith(".tmp-")]
    if ms.active_version(OUSTER) != old_active:
        return "committed (new version active)"
    if ms.versions(OUSTER) != old_versions:
        return "published, not yet active"
    if any(not n.startswith(".tmp-ACTIVE") for n in tmp):
        return "mid-publish (partial .tmp folder left)"
    return "before publish"


def test_kill_9_during_refits_leaves_a_loadable_store(
    store_template: Path, tmp_path: Path, small_pair: tuple[bytes, bytes], os1_body: bytes
) -> None:
    body = os1_body
    server = start_server((store_template, False), tmp_path / "run0")
    phases: list[str] = []
    try:
        t0 = time.monotonic()
        assert refit(server.url, small_pair).status_code == 201  # warm-up, and how long it takes
        took = time.monotonic() - t0
        # Aimed kills (a new .tmp-* folder: files being written; the new version's folder:
        # renamed, ACTIVE about to be replaced) and blind ones during the fit.
        triggers: list[str | float] = [".tmp-", "next version", 0.4 * took, 0.8 * took]
        retries = 3  # if an aimed kill lands after the publish (a very fast disk), aim again
        i = 0
        while i < len(triggers):
            aim = triggers[i]
            i += 1
            ms = ModelStore(server.store)
            old_versions, old_active = ms.versions(OUSTER), ms.active_version(OUSTER)
            assert old_active is not None
            trigger = str(max(old_versions) + 1) if aim == "next version" else aim
            answer: dict[str, object] = {}

            def send(url: str = server.url, out: dict[str, object] = answer) -> None:
                try:
                    out["status"] = refit(url, small_pair).status_code
                except httpx.HTTPError as exc:
                    out["error"] = type(exc).__name__

            sender = threading.Thread(target=send)
            sender.start()
            seen = _kill_when(server, trigger)
            sender.join(timeout=30)
            phase = "answered before the kill" if "status" in answer else _phase(
                server.store, old_versions, old_active)
            phases.append(f"{trigger!r}: {phase} (saw {seen})")
            if aim == ".tmp-" and not phase.startswith("mid") and retries > 0:
                retries -= 1
                triggers.append(".tmp-")
            assert_no_partial_version(server.store)

            # Restart on what the dead server left (start_server copies it as it is).
            server = start_server((server.store, False), tmp_path / f"run{i}")
            ms = ModelStore(server.store)
            active = ms.active_version(OUSTER)
            assert active is not None
            if phase.startswith(("before", "mid", "published")):
                assert active == old_active, phase  # the previous active version serves
            else:
                assert active == max(ms.versions(OUSTER))
            detail = httpx.get(f"{server.url}/profiles/{OUSTER}").json()
            assert detail["serving"] == active and detail["error"] is None
            assert detail["versions"] == ms.versions(OUSTER)  # no .tmp leftovers listed
            assert served_version(server.url, body) == str(active)
        # The next refit publishes normally and sweeps every leftover.
        resp = refit(server.url, small_pair)
        assert resp.status_code == 201, resp.text
        assert not [p for p in (server.store / OUSTER).iterdir() if p.name.startswith(".tmp-")]
        assert_no_partial_version(server.store)
    finally:
        stop_server(server)
    print("kill -9 phases:", *phases, sep="\n  ")
    # An aimed kill really landed inside the publish (the other phases vary with timing).
    assert any("mid-publish" in p for p in phases), phases


# ------------------------------------------------------------------ concurrent refits
def test_concurrent_refits_on_two_workers_publish_distinct_complete_versions(
    store_template: Path, tmp_path: Path, small_pair: tuple[bytes, bytes], os1_body: bytes
) -> None:
    server = start_server((store_template, False), tmp_path / "w2", workers=2)
    try:
        before = ModelStore(server.store).versions(OUSTER)
        n = 2
        barrier = threading.Barrier(n)
        results: list[httpx.Response] = []
        lock = threading.Lock()

        def send() -> None:
            barrier.wait()
            resp = refit(server.url, small_pair)
            with lock:
                results.append(resp)

        threads = [threading.Thread(target=send) for _ in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=120)
        statuses = sorted(r.status_code for r in results)
        assert len(results) == n and set(statuses) <= {201, 409}, [r.text for r in results]
        for r in results:
            if r.status_code == 409:
                assert_sentence(r, 409, contains="retry")
        published = sorted(r.json()["version"] for r in results if r.status_code == 201)
        ms = ModelStore(server.store)
        assert ms.versions(OUSTER) == before + published  # distinct, consecutive, none lost
        assert published == list(range(max(before) + 1, max(before) + 1 + len(published)))
        assert_no_partial_version(server.store)
        active = ms.active_version(OUSTER)
        assert active in published
        time.sleep(1.0)  # five reload polls: both workers follow ACTIVE
        seen = {served_version(server.url, os1_body) for _ in range(8)}
        assert seen == {str(active)}
    finally:
        stop_server(server)


def test_a_held_store_lock_is_a_409_and_nothing_else_changes(
    store_template: Path, tmp_path: Path, small_pair: tuple[bytes, bytes], os1_body: bytes
) -> None:
    """Another writer (here: this test, from outside the app) holds the profile's flock."""
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    settings = make_settings(store)
    service = LidarSegService(settings, store=ModelStore(store, lock_timeout_s=0.3))
    with TestClient(create_app(settings, service=service)) as c:
        before = store_digest(store)
        with ModelStore(store).lock(OUSTER):
            resp = c.post("/calibrate/modes", params={"sensor": OUSTER, "activate": "true"},
                          files=mode_files(small_pair), headers=ADMIN)
            assert_sentence(resp, 409, contains="retry")
            seg = c.post("/segment", params={"sensor": OUSTER}, content=os1_body,
                         headers={"Content-Type": OCTET})
            assert seg.status_code == 200 and seg.headers["X-Profile-Version"] == "1"
            assert_store_intact(store, before)
        resp = c.post("/calibrate/modes", params={"sensor": OUSTER}, files=mode_files(small_pair),
                      headers=ADMIN)
        assert resp.status_code == 201 and resp.json()["version"] == 2


# ------------------------------------------------------------------ the disk refuses writes
def test_a_file_size_limited_server_answers_507_for_the_refit_only(
    store_template: Path, tmp_path: Path, small_pair: tuple[bytes, bytes], sim_fit: SimulatedScan,
    os1_body: bytes, vlp_body: bytes,
) -> None:
    """RLIMIT_FSIZE set on the running server (prlimit): every write past 1 KiB fails with
    EFBIG ("File too large"), as a full disk would fail it; Python ignores SIGXFSZ."""
    server = start_server((store_template, False), tmp_path / "fsize")
    big_pair = (kitti_bytes(sim_fit.scan), sim_fit.labels.astype("<u4").tobytes())
    try:
        pid = server.proc.pid
        soft, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
        before = store_digest(server.store)
        resource.prlimit(pid, resource.RLIMIT_FSIZE, (1024, hard))
        try:
            # Small upload (in memory): the store's write of alpha.onnx (> 1 KiB) fails.
            resp = refit(server.url, small_pair)
            msg = assert_sentence(resp, 507, contains="File too large")
            assert "nothing was changed" in msg and OUSTER in msg
            # 2 MiB upload: spooling the part to a temporary file fails first.
            resp = refit(server.url, big_pair)
            assert_sentence(resp, 507, contains="buffer the upload")
            # Segmenting and everything else is unaffected; the store is as it was.
            assert served_version(server.url, os1_body) == "1"
            assert served_version(server.url, vlp_body, VELODYNE) == "1"
            assert httpx.get(f"{server.url}/readyz").status_code == 200
            assert_store_intact(server.store, before)
        finally:
            resource.prlimit(pid, resource.RLIMIT_FSIZE, (soft, hard))
        resp = refit(server.url, big_pair)
        assert resp.status_code == 201, resp.text
        assert served_version(server.url, os1_body) == str(resp.json()["version"])
    finally:
        stop_server(server)


@pytest.fixture
def failing_fsync(monkeypatch: pytest.MonkeyPatch) -> Callable[[str], None]:
    """``fail(part)``: from then on, fsync of any file whose path contains ``part`` raises
    ENOSPC (a full disk usually surfaces at fsync, when delayed allocation runs out)."""
    real = os.fsync

    def install(part: str) -> None:
        def fsync(fd: int) -> None:
            if part in os.readlink(f"/proc/self/fd/{fd}"):
                raise OSError(28, os.strerror(28))
            real(fd)

        monkeypatch.setattr(os, "fsync", fsync)

    return install


def test_disk_full_at_publish_and_at_activation(
    store_template: Path, tmp_path: Path, small_pair: tuple[bytes, bytes],
    failing_fsync: Callable[[str], None], os1_body: bytes,
) -> None:
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    with TestClient(create_app(make_settings(store))) as c:
        resp = c.post("/calibrate/modes", params={"sensor": OUSTER}, files=mode_files(small_pair),
                      headers=ADMIN)
        assert resp.status_code == 201  # version 2, inactive
        before = store_digest(store)
        failing_fsync(str(store))
        resp = c.post("/calibrate/modes", params={"sensor": OUSTER, "activate": "true"},
                      files=mode_files(small_pair), headers=ADMIN)
        assert_sentence(resp, 507, contains="No space left on device")
        resp = c.post(f"/profiles/{OUSTER}/activate", params={"version": 2}, headers=ADMIN)
        msg = assert_sentence(resp, 507, contains="No space left on device")
        assert "previous one stays active" in msg
        assert_store_intact(store, before)
        seg = c.post("/segment", params={"sensor": OUSTER}, content=os1_body,
                     headers={"Content-Type": OCTET})
        assert seg.status_code == 200 and seg.headers["X-Profile-Version"] == "1"


# ------------------------------------------------------------------ corrupted versions
def _second_version(store: Path) -> Path:
    """Publish a copy of OUSTER v1 as v2 (inactive) and return its folder."""
    ms = ModelStore(store)
    files = ms.verify(OUSTER, 1)
    files.pop("checksums.json", None)
    return store / OUSTER / str(ms.publish(OUSTER, files))


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x40
    path.write_bytes(bytes(data))


def _rewrite_with_checksum(path: Path, data: bytes) -> None:
    """Replace a file *and* its checksum: consistent on disk, invalid as a model."""
    import hashlib

    path.write_bytes(data)
    sums_path = path.parent / "checksums.json"
    sums = json.loads(sums_path.read_text())
    sums[path.name] = hashlib.sha256(data).hexdigest()
    sums_path.write_text(json.dumps(sums))


CORRUPTIONS: dict[str, Callable[[Path], None]] = {
    "flipped byte in alpha.onnx": lambda v: _flip_byte(v / "alpha.onnx"),
    "truncated modes.json": lambda v: (v / "modes.json").write_bytes(b'{"class_ids": [3'),
    "checksums.json garbage": lambda v: (v / "checksums.json").write_bytes(b"\x00garbage"),
    "checksums.json missing": lambda v: (v / "checksums.json").unlink(),
    "listed file missing": lambda v: (v / "profile.json").unlink(),
    "invalid onnx, checksum updated": lambda v: _rewrite_with_checksum(v / "alpha.onnx",
                                                                       b"not onnx"),
    "profile.json of another sensor, checksum updated": lambda v: _rewrite_with_checksum(
        v / "profile.json", (v.parents[1] / VELODYNE / "1" / "profile.json").read_bytes()),
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_a_corrupt_active_version_is_refused_at_load_and_readyz_tells(
    store_template: Path, tmp_path: Path, corruption: str, os1_body: bytes, vlp_body: bytes
) -> None:
    """Cf. tests/api/test_health.py (a corrupt v1); here a corrupt v2 made active on disk,
    every kind of corruption, and the operator's way out (rolling back to v1)."""
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    v2 = _second_version(store)
    CORRUPTIONS[corruption](v2)
    (store / OUSTER / "ACTIVE").write_text("2\n")
    with TestClient(create_app(make_settings(store))) as c:
        assert c.get("/healthz").status_code == 200
        ready = c.get("/readyz")
        assert ready.status_code == 503
        msg = ready.json()["error"]
        assert msg.startswith("not ready: ouster-os1-64: ") and "/tmp" not in msg
        assert ready.json()["profiles"][OUSTER] == {"active": 2, "serving": None,
                                                    "error": msg.split(": ", 2)[2]}
        assert ready.json()["profiles"][VELODYNE]["serving"] == 1
        seg = c.post("/segment", params={"sensor": OUSTER}, content=os1_body,
                     headers={"Content-Type": OCTET})
        assert_sentence(seg, 503, contains=OUSTER)
        ok = c.post("/segment", params={"sensor": VELODYNE}, content=vlp_body,
                    headers={"Content-Type": OCTET})
        assert ok.status_code == 200
        # Rolling back to the intact version serves again.
        resp = c.post(f"/profiles/{OUSTER}/activate", params={"version": 1}, headers=ADMIN)
        assert resp.status_code == 200 and resp.json()["serving"] == 1
        assert c.get("/readyz").status_code == 200


@pytest.fixture
def live_server(store_template: Path, tmp_path: Path) -> Iterator[Server]:
    srv = start_server((store_template, False), tmp_path / "live")
    try:
        yield srv
    finally:
        stop_server(srv)


def test_a_corrupt_version_activated_behind_a_running_server_is_refused(
    live_server: Server, os1_body: bytes, vlp_body: bytes
) -> None:
    """ACTIVE flipped on disk (another host, a hand edit) to a corrupt version: the reload
    loop refuses it, the loaded version keeps serving, /readyz says what was refused."""
    url = live_server.url
    v2 = _second_version(live_server.store)
    _flip_byte(v2 / "modes.json")
    (live_server.store / OUSTER / "ACTIVE").write_text("2\n")
    time.sleep(1.0)  # five reload polls
    ready = httpx.get(f"{url}/readyz").json()
    assert ready["profiles"][OUSTER]["active"] == 2
    assert ready["profiles"][OUSTER]["serving"] == 1
    assert "checksum" in ready["profiles"][OUSTER]["error"]
    assert served_version(url, os1_body) == "1"
    assert served_version(url, vlp_body, VELODYNE) == "1"
    # Activating the corrupt version through the API is refused as well (422, see
    # tests/api/test_profiles.py); rolling ACTIVE back clears the error.
    resp = httpx.post(f"{url}/profiles/{OUSTER}/activate", params={"version": 2}, headers=ADMIN)
    assert_sentence(resp, 422, contains="checksum")
    resp = httpx.post(f"{url}/profiles/{OUSTER}/activate", params={"version": 1}, headers=ADMIN)
    assert resp.status_code == 200
    ready = httpx.get(f"{url}/readyz").json()
    assert ready["profiles"][OUSTER] == {"active": 1, "serving": 1, "error": None}
    again = httpx.post(f"{url}/segment", params={"sensor": OUSTER}, content=os1_body,
                       headers={"Content-Type": OCTET})
    assert again.status_code == 200, again.text
    assert np.frombuffer(again.content, "<u4").size == len(os1_body) // 16
