"""Streamed fused fits: the same model bytes in this process and on a real Dask
LocalCluster, bounded samples, held-out recordings, resumable after a kill, bad scans named.

Scans are simulated (tests.simulator) and written as KITTI ``.bin`` + ``.label`` files, so
everything runs the real readers; the base version carries a tiny fused configuration so the
fits take seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.fitting.cluster import DaskMapper, InProcessMapper
from app.fitting.fused_stream import FusedPlan, fit_fused_streaming
from app.fitting.fused_train import FusedConfig
from app.fitting.labelled import BLOCKS
from app.fitting.refit import refit_fused
from app.fitting.scans import folder_items
from app.pipeline.segmenter import FUSED_FILE, REPORT_FILE
from app.profiles import builtin_profiles
from app.store import ModelStore
from tests.api.helpers import OUSTER, build_store
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate

TINY = FusedConfig(hidden=(8,), epochs=2, max_rows_per_class=800, min_class_rows=20)
ROOT = Path(__file__).resolve().parents[2]


def write_scans(folder: Path, seeds: range | list[int]) -> list[Path]:
    """Simulated 64 x 1024 scans as ``<seed>.bin`` + ``<seed>.label`` in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for seed in seeds:
        sim = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, noise_range_m=0.01,
                       noise_intensity=0.05, seed=seed)
        stem = folder / f"{seed:04d}"
        np.column_stack([sim.scan.xyz, sim.scan.intensity]).astype(np.float32).tofile(
            stem.with_suffix(".bin"))
        sim.labels.astype(np.uint32).tofile(stem.with_suffix(".label"))
        out.append(stem.with_suffix(".bin"))
    return out


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The API fixture store plus an active Ouster version 2 whose fused model was fitted with
    :data:`TINY` (so refits from it use that configuration)."""
    root = build_store(tmp_path_factory.mktemp("stream-store") / "store")
    store = ModelStore(root)
    sim = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, seed=99)
    fitted = refit_fused(store.verify(OUSTER, 1), [(sim.scan, sim.labels)], cfg=TINY)
    store.publish(OUSTER, fitted.files, activate=True)
    return root


@pytest.fixture(scope="module")
def scans_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("scans")
    write_scans(folder, range(1, 5))
    return folder


def test_local_cluster_with_two_workers_gives_the_in_process_bytes(
    tiny_store: Path, scans_dir: Path
) -> None:
    base = ModelStore(tiny_store).verify(OUSTER, 2)
    items = folder_items(scans_dir)
    here = refit_fused(base, items=items, mapper=InProcessMapper())
    with DaskMapper(workers=2) as mapper:
        there = refit_fused(base, items=items, mapper=mapper)
        assert len(mapper.client.scheduler_info()["workers"]) == 2
    assert there.files[FUSED_FILE] == here.files[FUSED_FILE]
    assert there.report["validation"] == here.report["validation"]
    assert there.report["streaming"]["where"].startswith("dask LocalCluster, 2 worker")
    assert here.report["streaming"]["scans"] == 4
    # held-out blocks of the one recording; the base mode table scored on the same parts
    assert here.report["validation"]["method"].startswith("held-out blocks")
    assert here.report["validation"]["fused_smoothed"]["paper_protocol"]["points"] == (
        here.report["validation"]["base_mode_table"]["paper_protocol"]["points"])


def test_samples_stay_bounded_whatever_the_number_of_scans(scans_dir: Path) -> None:
    plan = FusedPlan(builtin_profiles()[OUSTER], None, TINY, BLOCKS)
    items = folder_items(scans_dir)
    few = fit_fused_streaming(plan, items[:1], final=False)
    many = fit_fused_streaming(plan, items, final=False)
    for fit in (few, many):
        ys = [fit.stats.sample.subset(s)[1] for s in range(plan.n_subsets)]
        assert max(int(np.bincount(y).max()) for y in ys) <= TINY.max_rows_per_class
    # four scans offer ~4x the rows of one, yet hold no more than the caps allow
    seen_few = sum(few.stats.sample.seen_counts(8).values())
    seen_many = sum(many.stats.sample.seen_counts(8).values())
    assert seen_many > 3.5 * seen_few
    n_classes = len(many.stats.sample.seen)
    assert many.stats.sample.y.size <= TINY.max_rows_per_class * n_classes * plan.n_subsets


def test_sub_folders_are_recordings_and_are_held_out_whole(tiny_store: Path,
                                                           tmp_path: Path) -> None:
    write_scans(tmp_path / "drive-a", [11, 12])
    write_scans(tmp_path / "drive-b", [13])
    items = folder_items(tmp_path)
    assert sorted({it.recording for it in items}) == ["drive-a", "drive-b"]
    fitted = refit_fused(ModelStore(tiny_store).verify(OUSTER, 2), items=items)
    val = fitted.report["validation"]
    assert val["method"].startswith("held-out recordings: the 2 recordings")
    # every labelled point of the five classes beyond 6 m is held out exactly once
    assert val["fused"]["paper_protocol"]["points"] > 0


def _fit_cmd(store: Path, scans: Path, cache: Path, *extra: str) -> list[str]:
    return ["fit", "fused", "--sensor", OUSTER, "--scans-dir", str(scans), "--store",
            str(store), "--cache-dir", str(cache), *extra]


def test_a_bad_label_file_is_named_and_nothing_is_published(
    tiny_store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    store = Path(shutil.copytree(tiny_store, tmp_path / "store"))
    scans = tmp_path / "scans"
    write_scans(scans, range(100, 201))  # 100 good scans and one bad label file
    bad = scans / "0150.label"
    bad.write_bytes(bad.read_bytes()[:-40])  # ten labels short
    before = ModelStore(store).versions(OUSTER)
    code = main(_fit_cmd(store, scans, tmp_path / "cache", "--no-cache"))
    err = capsys.readouterr().err
    assert code == 2
    assert "0150.label" in err and "--skip-bad" in err and "Traceback" not in err
    assert ModelStore(store).versions(OUSTER) == before
    code = main(_fit_cmd(store, scans, tmp_path / "cache", "--no-cache", "--skip-bad"))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    result = json.loads(captured.out)
    assert result["scans"] == 100 and result["skipped"] == [str(scans / "0150.bin")]
    report = json.loads(ModelStore(store).verify(OUSTER, result["version"])[REPORT_FILE])
    assert report["skipped"][0]["scan"] == str(scans / "0150.bin")
    assert "0150.label" in report["skipped"][0]["reason"]
    assert len(report["data"]) == 100


def test_an_unreadable_scan_is_named(tiny_store: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    scans = tmp_path / "scans"
    write_scans(scans, [30, 31])
    (scans / "0031.bin").write_bytes(b"\x00" * 10)  # not a whole number of points
    assert main(_fit_cmd(tiny_store, scans, tmp_path / "cache", "--no-cache")) == 2
    assert "0031.bin" in capsys.readouterr().err


def test_a_killed_fit_resumes_from_its_cache(tiny_store: Path, tmp_path: Path) -> None:
    import shutil

    store = Path(shutil.copytree(tiny_store, tmp_path / "store"))
    scans = tmp_path / "scans"
    write_scans(scans, range(40, 52))
    cache = tmp_path / "cache"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "app", *_fit_cmd(store, scans, cache)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    try:
        while len(list(cache.rglob("*.npz"))) < 4:
            assert proc.poll() is None, "the fit ended before it could be killed"
            assert time.monotonic() < deadline
            time.sleep(0.01)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    done = len(list(cache.rglob("*.npz")))
    assert 4 <= done < 2 * 12  # part-way: some scans' results, not all of both passes
    assert ModelStore(store).versions(OUSTER) == [1, 2]  # nothing published
    again = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr
    assert f"{done} per-scan results reused from the cache" in again.stderr
    resumed = json.loads(again.stdout)
    fresh = refit_fused(ModelStore(store).verify(OUSTER, 2), items=folder_items(scans))
    assert ModelStore(store).verify(OUSTER, resumed["version"])[FUSED_FILE] == (
        fresh.files[FUSED_FILE])


def test_an_existing_scheduler_is_used_by_address(tiny_store: Path, scans_dir: Path,
                                                  tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    from dask.distributed import LocalCluster

    store = Path(shutil.copytree(tiny_store, tmp_path / "store"))
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        code = main(_fit_cmd(store, scans_dir, tmp_path / "cache", "--no-cache",
                             "--scheduler", cluster.scheduler_address))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert f"dask scheduler {cluster.scheduler_address}" in captured.err
    version = json.loads(captured.out)["version"]
    here = refit_fused(ModelStore(store).verify(OUSTER, 2), items=folder_items(scans_dir))
    assert ModelStore(store).verify(OUSTER, version)[FUSED_FILE] == here.files[FUSED_FILE]


def test_an_unreachable_scheduler_is_exit_2(tiny_store: Path, scans_dir: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    code = main(_fit_cmd(tiny_store, scans_dir, tmp_path / "cache", "--scheduler",
                         "tcp://127.0.0.1:9"))
    assert code == 2
    err = capsys.readouterr().err
    assert "cannot reach the Dask scheduler at tcp://127.0.0.1:9" in err
