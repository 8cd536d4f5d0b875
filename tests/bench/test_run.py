"""The benchmark's own logic (no server is started here: ``make bench`` runs the real thing)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import psutil
import pytest

from app.client import parse_server_timing
from app.config import Settings
from app.formats import decode_scan
from app.pipeline.segmenter import PROFILE_FILE
from app.profiles import SensorProfile
from app.service import LidarSegService
from app.store import ModelStore
from bench.measure import (
    DISTURBED_CORES,
    LoadMeter,
    PhaseRunner,
    median_stages,
    percentiles,
)
from bench.reference import ReferenceWorkload
from bench.results_doc import lookup
from bench.run import ONBOARDED, onboard, prepare_stores
from bench.targets import EXIT_DISTURBED, EXIT_FAIL, EXIT_PASS, TARGETS, check_targets, verdict
from tests.conftest import DATA_DIR, REPO, require

STORE = REPO / "model_store"


def require_store() -> None:
    if not (STORE / "ouster-os1-64" / "ACTIVE").exists():
        pytest.skip("the repository model store is not built (make model-store)")


def test_percentiles_are_numpy_linear_percentiles() -> None:
    p = percentiles([float(v) for v in range(1, 101)])  # 1..100 ms
    assert p["p50"] == 50.5 and p["p90"] == 90.1 and p["p99"] == 99.01
    assert p["min"] == 1.0 and p["max"] == 100.0 and p["mean"] == 50.5
    assert percentiles([]) == {}


def test_server_timing_header_is_parsed() -> None:
    header = "decode;dur=0.061, prepare;dur=2.5,normals;dur=9.25 , bad;dur=x, noduration"
    assert parse_server_timing(header) == {"decode": 0.061, "prepare": 2.5, "normals": 9.25}
    assert parse_server_timing("") == {}


def test_median_stages_keeps_first_seen_order_and_missing_keys() -> None:
    out = median_stages([{"a": 1.0, "b": 5.0}, {"a": 3.0, "c": 7.0}, {"a": 2.0, "b": 1.0}])
    assert list(out) == ["a", "b", "c"]
    assert out == {"a": 2.0, "b": 3.0, "c": 7.0}


def _measured(**disturbed: bool) -> dict[str, Any]:
    """A results document: every target's phase recorded, ``disturbed`` as given (by phase
    name with ``__`` for the dot), undisturbed otherwise."""
    phases = {p for t in TARGETS for p in t.phases}
    flags = {p: disturbed.get(p.replace(".", "__"), False) for p in phases}
    return {
        "http": {
            "os1_default": {"latency_ms": {"p50": 30.0, "p99": 71.0}},
            "os1_modes": {"latency_ms": {"p50": 25.0}},
            "vlp_default": {"latency_ms": {"p50": 12.0}},
            "os2_default": {"latency_ms": {"p50": 35.5}},
            "os1_concurrent": {"scans_per_s": 49.9},
        },
        "speedup": {"os1_inprocess_vs_1thread": 8.0, "os1_vs_1thread": 6.0},
        "rss_mib_max": 401.0,
        "phases": {p: {"disturbed": d, "foreign_cores": 1.0 if d else 0.0,
                       "attempts": 3 if d else 1} for p, d in flags.items()},
        "labels_match_inprocess": True,
    }


def test_targets_are_checked_against_the_issue_bounds() -> None:
    doc = _measured()
    got = {t["key"]: t["status"] for t in check_targets(doc)}
    assert got == {
        "http.os1_default.latency_ms.p50": "PASS",
        "http.os1_default.latency_ms.p99": "FAIL",  # 71 > 70
        "http.os1_modes.latency_ms.p50": "PASS",  # bounds are inclusive
        "http.vlp_default.latency_ms.p50": "PASS",
        "http.os2_default.latency_ms.p50": "FAIL",  # 35.5 > 35
        "speedup.os1_inprocess_vs_1thread": "PASS",
        "http.os1_concurrent.scans_per_s": "FAIL",
        "rss_mib_max": "FAIL",
    }
    assert all(t["pass"] == (t["status"] == "PASS") for t in check_targets(doc))
    assert lookup(doc, "http.nope.p50") is None
    assert check_targets({})[0]["status"] == "FAIL"  # a missing measurement never passes


def test_a_disturbed_phase_makes_its_targets_unchecked_whatever_the_value() -> None:
    """Foreign load slows the reference more than our path, so a disturbed reference makes
    the speed-up look better: it must not count, met or not."""
    doc = _measured(reference__os1_1t=True, http__os1_default=True)
    got = {t["key"]: t for t in check_targets(doc)}
    speed = got["speedup.os1_inprocess_vs_1thread"]
    assert speed["status"] == "DISTURBED" and speed["met"] and not speed["pass"]
    assert speed["disturbed_phases"] == ["reference.os1_1t"]
    assert got["http.os1_default.latency_ms.p99"]["status"] == "DISTURBED"  # a miss too
    assert got["http.os1_modes.latency_ms.p50"]["status"] == "PASS"
    assert got["rss_mib_max"]["status"] == "FAIL"  # reads no timed phase
    # a phase that was never recorded is not evidence of a quiet machine either
    del doc["phases"]["inprocess.os1_default"]
    doc["phases"]["reference.os1_1t"]["disturbed"] = False
    speed = {t["key"]: t for t in check_targets(doc)}["speedup.os1_inprocess_vs_1thread"]
    assert speed["status"] == "DISTURBED"
    assert speed["disturbed_phases"] == ["inprocess.os1_default"]


def _passing(**disturbed: bool) -> dict[str, Any]:
    doc = _measured(**disturbed)
    doc["http"]["os1_default"]["latency_ms"]["p99"] = 50.0
    doc["http"]["os1_concurrent"]["scans_per_s"] = 80.0
    doc["http"]["os2_default"]["latency_ms"]["p50"] = 30.0
    doc["rss_mib_max"] = 300.0
    doc["targets"] = check_targets(doc)
    return doc


def test_verdict_exit_status_says_which() -> None:
    doc = _passing()
    status, lines = verdict(doc)
    assert status == EXIT_PASS == 0 and lines[0].startswith("RESULT: PASS")

    # a disturbed phase that no target reads still makes the run inconclusive
    doc = _passing()
    doc["phases"]["http.vlp_concurrent"] = {"disturbed": True, "foreign_cores": 0.9,
                                            "attempts": 3}
    status, lines = verdict(doc)
    assert status == EXIT_DISTURBED != 0
    assert lines[0].startswith("RESULT: DISTURBED")
    assert any("http.vlp_concurrent" in line and "0.90" in line and "3 attempt" in line
               for line in lines)

    doc = _passing(reference__os1_1t=True)
    status, lines = verdict(doc)
    assert status == EXIT_DISTURBED
    assert any(line.startswith("NOT CHECKED: speed-up") and "reference.os1_1t" in line
               for line in lines)

    # a real failure wins over a disturbance
    doc = _passing(reference__os1_1t=True)
    doc["rss_mib_max"] = 401.0
    doc["targets"] = check_targets(doc)
    status, lines = verdict(doc)
    assert status == EXIT_FAIL == 1 and lines[0] == "RESULT: FAIL"
    assert any(line.startswith("FAIL: peak RSS") for line in lines)

    doc = _passing()
    doc["labels_match_inprocess"] = False
    status, lines = verdict(doc)
    assert status == EXIT_FAIL and any("labels over HTTP differ" in line for line in lines)


def _attempts(*foreign: float) -> Callable[[], dict[str, Any]]:
    """A phase whose successive measurements see ``foreign`` cores of other processes."""
    it = iter(foreign)

    def measure() -> dict[str, Any]:
        f = next(it)
        return {"value": f * 10, "foreign_cores": f, "disturbed": f > DISTURBED_CORES}

    return measure


def test_a_disturbed_phase_is_measured_again_until_it_is_quiet() -> None:
    doc: dict[str, Any] = {}
    waits: list[float] = []
    logs: list[str] = []
    runner = PhaseRunner(doc, retries=2, wait_s=7.0, sleep=waits.append, log=logs.append)
    res = runner.run("http.os1_default", _attempts(1.0, 0.1, 5.0))
    assert res["foreign_cores"] == 0.1 and not res["disturbed"]
    assert res["attempts"] == [1.0, 0.1]  # the third measurement is never taken
    assert waits == [7.0]
    assert doc["http"]["os1_default"] is res
    assert doc["phases"]["http.os1_default"] == {"disturbed": False, "foreign_cores": 0.1,
                                                 "attempts": 2}
    assert "http.os1_default: disturbed" in logs[0] and "attempt 2 of 3" in logs[0]

    quiet = runner.run("reference.os1_1t", _attempts(0.0))
    assert quiet["attempts"] == [0.0] and waits == [7.0]  # no retry, no wait


def test_a_phase_disturbed_every_time_keeps_the_least_disturbed_attempt() -> None:
    doc: dict[str, Any] = {}
    waits: list[float] = []
    logs: list[str] = []
    runner = PhaseRunner(doc, retries=2, wait_s=1.0, sleep=waits.append, log=logs.append)
    res = runner.run("inprocess.os1_default", _attempts(1.2, 0.8, 1.0, 0.0))
    assert res["disturbed"] and res["foreign_cores"] == 0.8 and res["value"] == 8.0
    assert res["attempts"] == [1.2, 0.8, 1.0]  # bounded: 1 + retries
    assert waits == [1.0, 1.0]
    assert doc["phases"]["inprocess.os1_default"]["disturbed"]
    assert "still disturbed after 3 attempts" in logs[-1]

    no_retry = PhaseRunner({}, retries=0, sleep=waits.append, log=logs.append)
    assert no_retry.run("http.x", _attempts(1.0, 0.0))["attempts"] == [1.0]
    with pytest.raises(ValueError):
        no_retry.run("no_section", _attempts(0.0))
    with pytest.raises(ValueError):
        PhaseRunner({}, retries=-1)


def test_the_load_meter_sees_a_busy_loop_on_one_core() -> None:
    """The issue's scenario: another process spinning on a core flags the phase, and a
    process the meter is told is ours is not foreign."""
    spin = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)  # past the interpreter's start-up
        theirs: dict[str, Any] = {}
        ours: dict[str, Any] = {}
        spin_cpu0 = sum(psutil.Process(spin.pid).cpu_times()[:2])
        t0 = time.perf_counter()
        with LoadMeter(lambda: [os.getpid()]).phase(theirs), \
                LoadMeter(lambda: [os.getpid(), spin.pid]).phase(ours):
            time.sleep(1.0)  # a quiet phase of ours; the spinner runs meanwhile
        share = (sum(psutil.Process(spin.pid).cpu_times()[:2]) - spin_cpu0) / (
            time.perf_counter() - t0)
    finally:
        spin.kill()
        spin.wait()
    # The spinner is always runnable and this process sleeps: a core is busy with the spinner,
    # or with other jobs when they take its place (on a loaded machine), foreign either way.
    assert theirs["disturbed"] and theirs["foreign_cores"] > 0.5, theirs
    # What the spinner got, however little, is exactly the difference between the two views.
    assert theirs["foreign_cores"] - ours["foreign_cores"] == pytest.approx(share, abs=0.15)


def test_mode_table_store_forces_the_classifier(tmp_path: Path) -> None:
    """A store whose profile selects another classifier gets a new, active version with
    ``classifier = "modes"`` and otherwise the same files; the default copy is untouched."""
    require_store()
    src = tmp_path / "src"
    shutil.copytree(STORE, src, ignore=shutil.ignore_patterns(".lock"))
    store = ModelStore(src)
    name = "ouster-os1-64"
    version = store.active_version(name)
    assert version is not None
    files = store.verify(name, version)
    prof = SensorProfile.model_validate_json(files[PROFILE_FILE])
    files[PROFILE_FILE] = prof.model_copy(update={"classifier": "fused"}).model_dump_json().encode()
    fused_version = store.publish(name, files, activate=True)

    info = prepare_stores(src, tmp_path / "work")
    assert info["differ"]
    entry = info["profiles"][name]
    assert entry == {"version": fused_version, "classifier": "fused",
                     "modes_version": fused_version + 1}
    modes = ModelStore(info["modes"])
    assert modes.active_version(name) == fused_version + 1
    forced = modes.verify(name, fused_version + 1)
    assert json.loads(forced[PROFILE_FILE])["classifier"] == "modes"
    assert {k: v for k, v in forced.items() if k != PROFILE_FILE} == {
        k: v for k, v in files.items() if k != PROFILE_FILE}
    assert ModelStore(info["default"]).active_version(name) == fused_version
    # Every other profile is forced too when (and only when) it does not use the mode table.
    vel = info["profiles"]["velodyne-vlp32c"]
    assert ("modes_version" in vel) == (vel["classifier"] != "modes")


def test_the_bench_registers_its_sensors_into_the_copy_only(tmp_path: Path) -> None:
    """``onboard`` runs ``lidarseg profiles create`` on the default store copy: the OS2-128
    gets a profile there (and routes to it), the repository store never changes."""
    require_store()
    sensor = ONBOARDED["os2"]
    require(DATA_DIR / sensor.metadata, DATA_DIR / sensor.scan)
    before = sorted(p.name for p in STORE.iterdir())
    info = prepare_stores(STORE, tmp_path / "work")
    with pytest.raises(SystemExit, match="refusing"):
        onboard(STORE, DATA_DIR, protected=STORE)
    made = onboard(info["default"], DATA_DIR, protected=STORE)
    assert made["os2"]["profile"] == sensor.profile and made["os2"]["version"] == 1
    assert (made["os2"]["model"], made["os2"]["beams"], made["os2"]["columns"]) == (
        "OS-2-128", 128, 1024)
    assert sorted(p.name for p in STORE.iterdir()) == before
    assert not (info["modes"] / sensor.profile).exists()
    svc = LidarSegService(Settings(store=info["default"]))
    svc.start()
    body = (DATA_DIR / sensor.scan).read_bytes()
    result, decision = svc.segment(decode_scan(body, "application/octet-stream"), sensor=None,
                                   intensity_scale=None)
    assert decision.profile == sensor.profile and result.features.organised
    assert result.labels.shape == (128 * 1024,)


def test_reference_workload_labels_every_return(tmp_path: Path) -> None:
    require_store()
    s = ModelStore(STORE)
    v = s.active_version("ouster-os1-64")
    assert v is not None
    work = ReferenceWorkload(s.verify("ouster-os1-64", v), threads=1)
    g = np.random.default_rng(0)
    xy = g.uniform(-15, 15, (3000, 2))
    rows = np.c_[xy, np.full(3000, -1.7), g.uniform(50, 300, 3000)].astype("<f4")
    rows[::10, :3] = 0.0  # no returns: dropped like the reference does
    labels, timing = work.run(rows.tobytes(), 1.0)
    assert labels.shape == (2700,)
    assert set(np.unique(labels)) <= {3, 4, 17, 19, 31}
    assert list(timing) == ["decode", "normals", "alpha", "calibration", "classify"]
    assert all(t >= 0 for t in timing.values())
