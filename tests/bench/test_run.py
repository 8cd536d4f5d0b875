"""The benchmark's own logic (no server is started here: ``make bench`` runs the real thing)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.pipeline.segmenter import PROFILE_FILE
from app.profiles import SensorProfile
from app.store import ModelStore
from bench.reference import ReferenceWorkload
from bench.run import (
    check_targets,
    lookup,
    median_stages,
    parse_server_timing,
    percentiles,
    prepare_stores,
)
from tests.conftest import REPO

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


def test_targets_are_checked_against_the_issue_bounds() -> None:
    doc = {
        "http": {
            "os1_default": {"latency_ms": {"p50": 30.0, "p99": 71.0}},
            "os1_modes": {"latency_ms": {"p50": 25.0}},
            "vlp_default": {"latency_ms": {"p50": 12.0}},
            "os1_concurrent": {"scans_per_s": 49.9},
        },
        "speedup": {"os1_inprocess_vs_1thread": 8.0, "os1_vs_1thread": 6.0},
        "rss_mib_max": 401.0,
    }
    got = {t["key"]: t["pass"] for t in check_targets(doc)}
    assert got == {
        "http.os1_default.latency_ms.p50": True,
        "http.os1_default.latency_ms.p99": False,  # 71 > 70
        "http.os1_modes.latency_ms.p50": True,  # bounds are inclusive
        "http.vlp_default.latency_ms.p50": True,
        "speedup.os1_inprocess_vs_1thread": True,
        "http.os1_concurrent.scans_per_s": False,
        "rss_mib_max": False,
    }
    assert lookup(doc, "http.nope.p50") is None
    assert not check_targets({})[0]["pass"]  # a missing measurement never passes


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
