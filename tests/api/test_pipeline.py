"""The process pipeline (the server's default) through a TestClient: real pipeline child
processes behind the app, and what crosses the pipe from them.

The other API tests run the pipeline in the threadpool (``tests/api/helpers.make_settings``);
real servers (tests/hostile, tests/e2e) exercise the process pipeline from outside. To make a
decoder fail *inside* a child, the children here are started with the ``spawn`` context and
run :func:`_slot_with_a_failing_npy_decoder` (this module, imported by the child), which breaks
the npy decoder's ``np.load`` in the child only and then serves as a slot does. (Forking the
test process instead can hang the child: OpenMP's threads do not survive a fork.)
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import pickle
import subprocess
import sys
import time
from collections.abc import Iterator
from multiprocessing.connection import Connection
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from prometheus_client import REGISTRY

import app.api.pipeline as pipeline_module
import app.api.slot as slot_module
from app.api.pipeline import PipelineCrashed
from app.api.slot import crash_kind, slot_main
from app.config import Settings
from app.errors import NoMatchingProfile
from app.formats import DecoderFailure, encode_scan
from app.formats import npy as npy_format
from app.main import create_app
from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, assert_error, kitti_bytes, make_settings
from tests.simulator import SimulatedScan

NPY = "application/x-npy"
OCTET = "application/octet-stream"


def _errors(kind: str) -> float:
    return REGISTRY.get_sample_value("lidarseg_errors_total", {"kind": kind}) or 0.0


def _fail(*args: object, **kwargs: object) -> object:
    raise MemoryError("numpy could not allocate the array")


def _slot_with_a_failing_npy_decoder(conn: Connection, settings: Settings, index: int) -> None:
    """A pipeline slot whose npy decoder fails as numpy would without memory (child only)."""
    npy_format.np.load = _fail  # type: ignore[assignment]
    slot_main(conn, settings, index)


@pytest.fixture
def failing_npy_in_children(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """Pipeline children that run :func:`_slot_with_a_failing_npy_decoder`."""
    monkeypatch.setattr(pipeline_module, "forkserver_context",
                        lambda: multiprocessing.get_context("spawn"))
    monkeypatch.setattr(slot_module, "slot_main", _slot_with_a_failing_npy_decoder)
    yield


def test_a_decoder_failure_in_a_pipeline_process_is_counted_as_decoder_failure(
    store_dir: Path, sim: SimulatedScan, failing_npy_in_children: None,
    caplog: pytest.LogCaptureFixture,
) -> None:
    settings = make_settings(store_dir, pipeline="process", pipeline_slots=1)
    body = encode_scan(sim.scan, NPY)
    with TestClient(create_app(settings), raise_server_exceptions=False) as c:
        assert c.app.state.pipeline.status()["mode"] == "process"  # type: ignore[attr-defined]
        decoder, internal = _errors("decoder_failure"), _errors("internal")
        with caplog.at_level(logging.ERROR):
            resp = c.post("/segment", params={"sensor": OUSTER}, content=body,
                          headers={"Content-Type": NPY, "X-Request-ID": "rid-slot-decode"})
        msg = assert_error(resp, 500)
        assert msg == "internal error; see the server log (request id rid-slot-decode)"
        assert "MemoryError" not in resp.text and "decoder" not in resp.text
        assert _errors("decoder_failure") == decoder + 1
        assert _errors("internal") == internal
        logged = [r for r in caplog.records if "rid-slot-decode" in r.getMessage()]
        assert logged and logged[0].exc_info is not None
        crashed = logged[0].exc_info[1]
        assert isinstance(crashed, PipelineCrashed) and crashed.error_kind == "decoder_failure"
        # The slot keeps serving: a body the patched decoder does not touch is labelled.
        ok = c.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                    headers={"Content-Type": OCTET})
        assert ok.status_code == 200, ok.text


def test_crash_kinds() -> None:
    assert crash_kind(DecoderFailure("npy")) == "decoder_failure"
    assert crash_kind(ZeroDivisionError()) == "internal"
    assert PipelineCrashed("x").error_kind == "internal"


def test_a_routing_refusal_crosses_the_pipe_with_its_candidates(
    store_dir: Path, sim_unknown: SimulatedScan
) -> None:
    exc = NoMatchingProfile("no sensor profile matches this scan", [{"sensor": OUSTER}])
    again = pickle.loads(pickle.dumps(exc))
    assert type(again) is NoMatchingProfile and again.candidates == [{"sensor": OUSTER}]
    assert str(again) == str(exc)
    # Through a real child: a scan of a sensor no profile describes.
    settings = make_settings(store_dir, pipeline="process", pipeline_slots=1)
    with TestClient(create_app(settings)) as c:
        resp = c.post("/segment", content=kitti_bytes(sim_unknown.scan),
                      headers={"Content-Type": OCTET})
        assert_error(resp, 422, contains="no sensor profile matches")
        assert {cand["sensor"] for cand in resp.json()["candidates"]} == {OUSTER, VELODYNE}


def test_a_version_activated_through_the_worker_labels_the_next_scan(
    store_dir: Path, sim: SimulatedScan,
) -> None:
    """The pipeline child follows the worker at once, not at its next periodic refresh (an
    hour away here)."""
    store = ModelStore(store_dir)
    files = store.verify(OUSTER, 1)
    files.pop("checksums.json", None)
    assert store.publish(OUSTER, files, activate=False) == 2
    settings = make_settings(store_dir, pipeline="process", pipeline_slots=1,
                             reload_interval_s=3600.0)
    admin = {"Authorization": f"Bearer {TOKEN}"}

    def served() -> str:
        resp = c.post("/segment", params={"sensor": OUSTER}, content=kitti_bytes(sim.scan),
                      headers={"Content-Type": OCTET})
        assert resp.status_code == 200, resp.text
        return resp.headers["X-Profile-Version"]

    with TestClient(create_app(settings)) as c:
        assert served() == "1"
        assert c.post(f"/profiles/{OUSTER}/activate", params={"version": 2},
                      headers=admin).status_code == 200
        assert served() == "2"
        assert c.post(f"/profiles/{OUSTER}/activate", params={"version": 1},
                      headers=admin).status_code == 200
        assert served() == "1"


def _slot_with_small_shared_memory(conn: Connection, settings: Settings, index: int) -> None:
    """A pipeline slot with 256 KiB of shared memory (child only): a 512 KiB body and a
    917 KiB npy answer take the pipe, a 128 KiB label answer the shared memory."""
    slot_module.SHARED_BYTES = 256 << 10
    slot_main(conn, settings, index)


def _answers(c: TestClient, bodies: list[bytes]) -> list[tuple[bytes, list[int]]]:
    """(octet labels, JSON labels) of every body, npy with xyz included in the check."""
    out = []
    for body in bodies:
        octet = c.post("/segment", params={"sensor": OUSTER}, content=body,
                       headers={"Content-Type": OCTET})
        assert octet.status_code == 200, octet.text
        doc = c.post("/segment", params={"sensor": OUSTER}, content=body,
                     headers={"Content-Type": OCTET, "Accept": "application/json"})
        assert doc.status_code == 200, doc.text
        npy = c.post("/segment", params={"sensor": OUSTER, "xyz": "true"}, content=body,
                     headers={"Content-Type": OCTET, "Accept": NPY})
        assert npy.status_code == 200, npy.text
        out.append((octet.content + npy.content, doc.json()["labels"]))
    return out


def test_answers_through_shared_memory_and_the_pipe_equal_the_in_process_ones(
    store_dir: Path, sim: SimulatedScan, sim_fit: SimulatedScan,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Two scans of different sizes, alternately through one slot (nothing of the previous
    scan may leak from the reused shared memory), then through a slot whose shared memory is
    too small for them: the same bytes as the thread pipeline's."""
    bodies = [kitti_bytes(sim_fit.scan), kitti_bytes(sim.scan), kitti_bytes(sim_fit.scan)]
    with TestClient(create_app(make_settings(store_dir))) as c:
        expected = _answers(c, bodies)
    settings = make_settings(store_dir, pipeline="process", pipeline_slots=1)
    with TestClient(create_app(settings)) as c:
        assert c.app.state.pipeline.status()["shared_memory"] is True  # type: ignore[attr-defined]
        assert _answers(c, bodies) == expected
    monkeypatch.setattr(pipeline_module, "forkserver_context",
                        lambda: multiprocessing.get_context("spawn"))
    monkeypatch.setattr(slot_module, "slot_main", _slot_with_small_shared_memory)
    with TestClient(create_app(settings)) as c:
        assert _answers(c, bodies[1:2]) == expected[1:2]


@pytest.mark.parametrize(("cores", "workers", "slots"),
                         [(1, 1, 1), (2, 1, 2), (2, 2, 2), (2, 4, 2), (8, 2, 4), (8, 1, 8)])
def test_default_slots_are_at_least_two_per_worker_and_at_most_the_cores(
    monkeypatch: pytest.MonkeyPatch, store_dir: Path, cores: int, workers: int, slots: int,
) -> None:
    monkeypatch.setattr(pipeline_module.os, "sched_getaffinity", lambda pid: set(range(cores)))
    settings = make_settings(store_dir, server_workers=workers)
    assert pipeline_module.default_slots(settings) == slots
    assert pipeline_module.default_slots(make_settings(store_dir, pipeline_slots=3)) == 3


def _proc_stat_cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat", "rb") as fh:
        fields = fh.read().rsplit(b")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_a_processs_cpu_time_is_what_proc_counts_and_oserror_once_it_is_gone() -> None:
    """The CPU budget's clock (``process_cpu_s``) against ``/proc/<pid>/stat``."""
    spin = "import time\nt = time.process_time()\nwhile time.process_time() - t < 0.3: pass\n" \
           "time.sleep(30)"
    child = subprocess.Popen([sys.executable, "-c", spin])
    try:
        time.sleep(1.0)  # interpreter start-up, then 0.3 s of CPU, then asleep
        used = pipeline_module.process_cpu_s(child.pid)
        assert used >= 0.3
        assert abs(used - _proc_stat_cpu_s(child.pid)) < 0.05  # /proc counts 10 ms ticks
    finally:
        child.kill()
        child.wait()
    with pytest.raises(OSError):
        pipeline_module.process_cpu_s(child.pid)
