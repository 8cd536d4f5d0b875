"""The app factory: lifespan, injected service, background reload of ACTIVE, JSON logging."""

from __future__ import annotations

import gc
import time
import weakref
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

import app.main as main_module
from app.main import app_factory, create_app, freeze_heap, refreeze_heap
from app.service import LidarSegService
from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes, make_settings
from tests.simulator import SimulatedScan


@pytest.fixture
def unfreezes() -> Iterator[None]:
    """Gives the test process's heap back to the garbage collector after a frozen app."""
    try:
        yield
    finally:
        gc.unfreeze()


def version_served(c: TestClient, sim: SimulatedScan) -> str:
    resp = c.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                  headers={"Content-Type": "application/octet-stream"})
    assert resp.status_code == 200, resp.text
    return resp.headers["X-Profile-Version"]


@pytest.mark.parametrize("freeze", [False, True])
def test_a_version_activated_elsewhere_is_picked_up(store_dir: Path, sim: SimulatedScan,
                                                    freeze: bool, unfreezes: None) -> None:
    """Another worker (here: the store directly) activates v2; this app follows on its own
    (also when it freezes its heap: it refreezes after the swap)."""
    settings = make_settings(store_dir, reload_interval_s=0.1)
    with TestClient(create_app(settings, freeze=freeze)) as c:
        assert version_served(c, sim) == "1"
        store = ModelStore(store_dir)
        files = store.verify(OUSTER, 1)
        files.pop("checksums.json", None)
        store.publish(OUSTER, files, activate=True)
        deadline = time.monotonic() + 5.0
        while version_served(c, sim) != "2":
            assert time.monotonic() < deadline, "the new ACTIVE version was never loaded"
            time.sleep(0.05)
        metrics = c.get("/metrics").text
        assert f'lidarseg_profile_info{{profile="{OUSTER}",version="2"}} 1.0' in metrics
        assert f'lidarseg_profile_info{{profile="{OUSTER}",version="1"}} 0.0' in metrics


def test_an_injected_service_is_used_and_started(store_dir: Path) -> None:
    settings = make_settings(store_dir)
    svc = LidarSegService(settings)
    app = create_app(service=svc)
    assert app.state.settings is settings
    assert not svc.registry.ready  # nothing heavy before the lifespan
    with TestClient(app) as c:
        assert app.state.service is svc and svc.registry.ready
        assert c.get("/readyz").status_code == 200
    assert app.state.service is None


def test_a_server_app_freezes_its_heap_once_started(store_dir: Path, unfreezes: None) -> None:
    gc.unfreeze()
    with TestClient(create_app(make_settings(store_dir), freeze=True)) as c:
        assert gc.get_freeze_count() > 0
        assert c.get("/readyz").status_code == 200
    gc.unfreeze()
    with TestClient(create_app(make_settings(store_dir))) as c:  # tests, embedding: not frozen
        assert gc.get_freeze_count() == 0


def test_an_activation_through_this_worker_refreezes_the_heap(
    store_dir: Path, monkeypatch: pytest.MonkeyPatch, unfreezes: None
) -> None:
    refrozen: list[bool] = []
    monkeypatch.setattr(main_module, "refreeze_heap", lambda: refrozen.append(True))
    store = ModelStore(store_dir)
    files = store.verify(VELODYNE, 1)
    files.pop("checksums.json", None)
    assert store.publish(VELODYNE, files) == 2
    settings = make_settings(store_dir, reload_interval_s=0.05)
    with TestClient(create_app(settings, freeze=True)) as c:
        time.sleep(0.3)
        assert not refrozen  # nothing changed
        resp = c.post(f"/profiles/{VELODYNE}/activate", params={"version": 2},
                      headers={"Authorization": f"Bearer {TOKEN}"})
        assert resp.status_code == 200, resp.text
        deadline = time.monotonic() + 5.0
        while not refrozen:
            assert time.monotonic() < deadline, "the heap was never refrozen"
            time.sleep(0.05)
        time.sleep(0.3)
        assert len(refrozen) == 1


class _Node:
    other: _Node | None = None


def test_refreezing_freezes_the_new_objects_and_collects_young_cycles(unfreezes: None) -> None:
    """After a reload the new version's objects join the frozen heap; cyclic garbage made
    since the last freeze is collected first, not frozen for ever."""
    freeze_heap()
    frozen = gc.get_freeze_count()
    new_objects = [_Node() for _ in range(1000)]
    node = _Node()
    node.other = node  # a cycle: only the collector frees it
    gone = weakref.ref(node)
    del node
    refreeze_heap()
    assert gone() is None
    assert gc.get_freeze_count() >= frozen + len(new_objects)


def test_app_factory_reads_the_environment(store_dir: Path, monkeypatch: pytest.MonkeyPatch,
                                           unfreezes: None) -> None:
    monkeypatch.setenv("LIDARSEG_STORE", str(store_dir))
    monkeypatch.setenv("LIDARSEG_MAX_BODY_BYTES", "12345")
    app = app_factory()
    assert app.state.settings.store == store_dir
    assert app.state.settings.max_body_bytes == 12345
    with TestClient(app) as c:
        assert c.get("/readyz").status_code == 200
