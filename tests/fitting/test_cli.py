"""``lidarseg eval|fit|transfer-labels`` (app/fitting/cli.py): bad options and files are exit 2
with one sentence before any work, and a failing fit never changes the model store."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.store import ModelStore
from tests.api.helpers import OUSTER, VELODYNE
from tests.conftest import RELLIS_OS1_LABELS, RELLIS_OS1_SCAN, REPO, require
from tests.fitting.test_fused_stream import write_scans


@pytest.fixture
def store(tmp_path: Path) -> Path:
    """A copy of the shipped model store (a test may publish into it)."""
    return Path(shutil.copytree(REPO / "model_store", tmp_path / "store"))


@pytest.fixture(scope="module")
def sim_pair(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(scan, labels) of one simulated OS1-like 64 x 1024 scan: a fit of it succeeds."""
    scan, = write_scans(tmp_path_factory.mktemp("sim"), [5])
    return scan, scan.with_suffix(".label")


def _versions(root: Path) -> dict[str, tuple[list[int], int | None]]:
    """(versions, active version) of every profile of the store at ``root``."""
    store = ModelStore(root)
    return {p: (store.versions(p), store.active_version(p)) for p in store.profiles()}


def _one_error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and "internal error" not in err, err
    last = err.splitlines()[-1]
    assert last.startswith("lidarseg: error:"), err
    return last


@pytest.fixture(params=["rellis", "simulated"])
def os1_8bit(request: pytest.FixtureRequest, tmp_path: Path,
             sim_pair: tuple[Path, Path]) -> tuple[Path, Path]:
    """An OS1-64 scan (the RELLIS-3D one, or a simulated one) with its intensity rounded to 8
    bits (raw counts capped at 255): in a VLP-32C's units, so only its beam layout tells it
    is not a VLP-32C's scan."""
    if request.param == "rellis":
        require(RELLIS_OS1_SCAN, RELLIS_OS1_LABELS)
        scan, labels, scale = RELLIS_OS1_SCAN, RELLIS_OS1_LABELS, 65535.0  # raw / 65535
    else:
        scan, labels, scale = *sim_pair, 1.0
    a = np.fromfile(scan, "<f4").reshape(-1, 4).copy()
    a[:, 3] = np.minimum(np.round(a[:, 3] * scale), 255)
    folder = tmp_path / "scans"
    folder.mkdir()
    a.tofile(folder / "os1_8bit.bin")
    shutil.copy(labels, folder / "os1_8bit.label")
    return folder / "os1_8bit.bin", folder / "os1_8bit.label"


@pytest.mark.parametrize("kind", ["modes", "fused"])
@pytest.mark.parametrize("source", ["--scan", "--scans-dir"])
def test_a_fit_refuses_a_scan_of_another_sensor_and_publishes_nothing(
    store: Path, os1_8bit: tuple[Path, Path], kind: str, source: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Before, the CLI's scan files skipped the check uploads get: an OS1-64 scan fitted as
    the VLP-32C's was published (exit 0)."""
    scan, labels = os1_8bit
    files = (["--scan", str(scan), "--labels", str(labels)] if source == "--scan"
             else ["--scans-dir", str(scan.parent)])
    before = _versions(store)
    assert main(["fit", kind, "--sensor", VELODYNE, *files, "--store", str(store),
                 "--no-cache"]) == 2
    err = _one_error_line(capsys)
    assert f"is not a scan of {VELODYNE}: the scan is an organised 64 x " in err
    # A fit's advice, not /segment's ("omit sensor= to route it": a fit needs its profile).
    assert "fit it into its own sensor's profile" in err and "omit sensor" not in err
    assert "nothing was published" in err
    assert _versions(store) == before


def test_a_checked_fit_never_reuses_results_cached_by_an_unchecked_one() -> None:
    """A plan's digest (its cache keys) says whether it checks its scans; an unchecked plan's
    digest is as before, so caches of other fits stay valid."""
    from app.fitting.labelled import BLOCKS
    from app.fitting.modes_stream import ModesPlan
    from app.profiles import builtin_profiles
    from app.service import checked_fit_scan

    profile = builtin_profiles()[VELODYNE]
    plain = ModesPlan(profile, None, BLOCKS, "rellis", {})
    checked = ModesPlan(profile, None, BLOCKS, "rellis", {}, checked_fit_scan)
    assert plain.digest() != checked.digest()
    # The check travels to Dask workers with the plan: by reference, as a module function.
    import pickle

    assert pickle.loads(pickle.dumps(checked)).check is checked_fit_scan


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "-1", "six"])
def test_eval_refuses_a_min_range_that_is_not_a_finite_distance(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--sensor", OUSTER, "--scan", "s.bin", "--labels", "s.label",
              f"--min-range={value}"])
    assert exc.value.code == 2
    assert ("argument --min-range: must be a finite number at least 0, got "
            f"'{value}'") in capsys.readouterr().err


@pytest.mark.parametrize("value", ["nan", "0", "-0.5"])
def test_transfer_labels_refuses_a_max_distance_that_is_not_a_positive_distance(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["transfer-labels", "--from-scan", "a.bin", "--from-labels", "a.label",
              "--to-scan", "b.bin", "--transform", "t.yaml", "--out", "b.label",
              f"--max-distance={value}"])
    assert exc.value.code == 2
    assert "argument --max-distance: must be a finite number greater than 0" in (
        capsys.readouterr().err)


def test_eval_json_is_strict_when_no_point_is_scored(
    store: Path, sim_pair: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """Beyond every return nothing is scored: mIoU is null, never the invalid token NaN."""
    scan, labels = sim_pair
    assert main(["eval", "--sensor", OUSTER, "--scan", str(scan), "--labels", str(labels),
                 "--min-range", "1e9", "--json", "--store", str(store)]) == 0
    out = capsys.readouterr().out
    result = json.loads(out, parse_constant=lambda c: pytest.fail(f"{c} in {out}"))
    assert result["points"] == 0 and result["miou"] is None
    assert all(v is None for v in result["iou"].values())


def test_dumps_strict_writes_null_for_non_finite_numbers() -> None:
    from app.fitting.cli import dumps_strict

    text = dumps_strict({"a": math.nan, "b": [np.float32("inf"), 1.5, np.int64(3)],
                         "c": np.array([np.nan, 2.0])})
    assert json.loads(text) == {"a": None, "b": [None, 1.5, 3], "c": [None, 2.0]}


@pytest.mark.parametrize("cache_dir", ["{file}", "/proc/nonexist"])
def test_an_unusable_cache_dir_is_exit_2_before_the_fit(
    store: Path, sim_pair: tuple[Path, Path], tmp_path: Path, cache_dir: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    a_file = tmp_path / "a-file"
    a_file.write_text("not a folder")
    scan, labels = sim_pair
    before = _versions(store)
    assert main(["fit", "modes", "--sensor", OUSTER, "--scan", str(scan), "--labels",
                 str(labels), "--store", str(store),
                 "--cache-dir", cache_dir.format(file=a_file)]) == 2
    err = _one_error_line(capsys)
    assert "--cache-dir" in err and "--no-cache" in err
    assert _versions(store) == before


@pytest.mark.parametrize("kind", ["modes", "fused"])
def test_a_report_path_that_cannot_be_written_is_exit_2_before_anything_is_published(
    store: Path, sim_pair: tuple[Path, Path], tmp_path: Path, kind: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Before, the report was written after the new version was published: FileExistsError,
    exit 1, and the version in the store for good."""
    report = tmp_path / "report.html"
    report.write_text("an earlier report")
    scan, labels = sim_pair
    before = _versions(store)
    assert main(["fit", kind, "--sensor", OUSTER, "--scan", str(scan), "--labels", str(labels),
                 "--store", str(store), "--no-cache", "--report", str(report)]) == 2
    assert f"--report {report} exists and is not a folder" in _one_error_line(capsys)
    assert _versions(store) == before
    assert report.read_text() == "an earlier report"


def test_a_report_folder_that_does_not_exist_yet_is_checked_and_left_absent(
    store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The check makes the missing folders to see that it can, and removes them: a fit that
    fails for another reason (here: no scans) leaves no empty report folder behind."""
    report = tmp_path / "new" / "report"
    assert main(["fit", "modes", "--sensor", OUSTER, "--store", str(store), "--no-cache",
                 "--report", str(report)]) == 2
    assert "give --scan/--labels pairs or --scans-dir" in _one_error_line(capsys)
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("address", ["notaurl", "tcp://host-without-port"])
def test_a_scheduler_address_without_a_port_is_exit_2(
    store: Path, sim_pair: tuple[Path, Path], address: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    pytest.importorskip("dask.distributed")
    scan, labels = sim_pair
    before = _versions(store)
    assert main(["fit", "modes", "--sensor", OUSTER, "--scan", str(scan), "--labels",
                 str(labels), "--store", str(store), "--no-cache",
                 "--scheduler", address]) == 2
    err = _one_error_line(capsys)
    assert f"--scheduler {address!r} is not a Dask scheduler address" in err
    assert "tcp://HOST:PORT" in err
    assert _versions(store) == before
