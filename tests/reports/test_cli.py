"""The CLI's long runs: progress bars and summaries on stderr, ``fit ... --report DIR``."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from app.formats import read_labels, write_labels, write_scan
from tests.api.helpers import OUSTER
from tests.reports.helpers import decode_png
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate

N_POINTS = 64 * 1024


@pytest.fixture
def store(fixture_store: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(fixture_store, tmp_path / "store"))


@pytest.fixture(scope="module")
def scans(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of 3 labelled simulated scans (different intensity noise), .bin + .label."""
    d = tmp_path_factory.mktemp("scans")
    for i in range(3):
        sim = simulate(default_scene(), rows=64, cols=1024, gain=OUSTER_LIKE_GAIN,
                       quantize=True, noise_intensity=0.05, seed=i)
        write_scan(d / f"s{i}.bin", sim.scan)
        write_labels(d / f"s{i}.label", sim.labels)
    return d


def scan_folder(scans: Path, tmp_path: Path, *, bad: bool = False) -> Path:
    folder = tmp_path / "in"
    folder.mkdir()
    for p in scans.glob("*.bin"):
        shutil.copy(p, folder / p.name)
    if bad:
        (folder / "broken.bin").write_bytes(b"\x00" * 7)
    return folder


def progress_lines(err: str, desc: str) -> list[str]:
    """tqdm's updates of the bar ``desc`` (it rewrites the line with carriage returns)."""
    return [s for s in re.split(r"[\r\n]", err) if s.startswith(f"{desc}:")]


def test_folder_segment_shows_progress_and_a_summary(
    store: Path, scans: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = scan_folder(scans, tmp_path)
    out = tmp_path / "labels"
    argv = ["segment", str(folder), "--out", str(out), "--store", str(store),
            "--sensor", OUSTER]
    assert main([*argv, "--concurrency", "2"]) == 0
    err = capsys.readouterr().err
    bar = progress_lines(err, "segment")
    assert bar and "3/3" in bar[-1] and "100%" in bar[-1]
    lines = err.strip().splitlines()
    summary = json.loads(lines[-1])
    assert summary["files"] == summary["labelled"] == 3
    assert summary["failed"] == summary["skipped"] == 0
    assert summary["points"] == 3 * N_POINTS
    assert sum(summary["label_counts"].values()) == 3 * N_POINTS
    assert lines[-2].startswith("segmented 3 of 3 scans (196,608 points)")
    # threads change nothing: the same labels as one file at a time
    for p in sorted(folder.glob("*.bin")):
        single = tmp_path / f"{p.stem}.single.label"
        assert main(["segment", str(p), "--out", str(single), "--store", str(store),
                     "--sensor", OUSTER]) == 0
        np.testing.assert_array_equal(read_labels(out / f"{p.stem}.label"), read_labels(single))


def test_a_bad_file_is_reported_and_the_others_are_labelled(
    store: Path, scans: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = scan_folder(scans, tmp_path, bad=True)
    out = tmp_path / "labels"
    assert main(["segment", str(folder), "--out", str(out), "--store", str(store),
                 "--concurrency", "3"]) == 2
    err = capsys.readouterr().err
    summary = json.loads(err.strip().splitlines()[-1])
    assert summary["files"] == 4 and summary["labelled"] == 3 and summary["failed"] == 1
    assert summary["errors"][0]["file"] == "broken.bin"
    assert "lidarseg: error: broken.bin:" in err and "Traceback" not in err
    assert sorted(p.name for p in out.iterdir()) == ["s0.label", "s1.label", "s2.label"]


def test_fit_over_a_folder_with_progress_summary_and_report(
    store: Path, scans: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    report = tmp_path / "report"
    assert main(["fit", "modes", "--sensor", OUSTER, "--scans-dir", str(scans),
                 "--store", str(store), "--report", str(report)]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["version"] == 2 and result["active"] is False
    err = captured.err
    assert "3/3" in progress_lines(err, "featurise")[-1]
    assert "3/3" in progress_lines(err, "score")[-1]
    # the fit records its plot data, so the report needs no second pass over the scans
    assert not progress_lines(err, "report")
    assert f"fitting the {OUSTER} mode table on 3 scans (in-process, cache " in err
    assert re.search(rf"published {OUSTER} version 2 \(not active\) from 3 scans in [0-9.]+ s; "
                     r"held-out blocks \(paper protocol\): alpha_model mIoU [0-9.]+", err)
    page = (report / "index.html").read_text()
    assert "recorded in report.json at fit time" in page
    pngs = sorted(report.glob("*.png"))
    assert {p.stem for p in pngs} == {"intensity_vs_range", "calibrated_intensity", "alpha",
                                      "validation_iou", "confusion"}
    for p in pngs:
        decode_png(p.read_bytes())
    # the report's histograms hold exactly the points the new mode table was fitted on
    for count in result["report"]["mode_table"]["counts"]:
        assert f"<td>{count:,}</td>" in page


@pytest.mark.parametrize(
    "extra, message",
    [
        ([], "give --scan/--labels pairs or --scans-dir"),
        (["--scan", "a.bin"], "one --labels for every --scan"),
        (["--scans-dir", "{nolabels}"], "no labels"),
        (["--scans-dir", "/no/such/folder"], "is not a folder"),
    ],
)
def test_fit_usage_errors_exit_2_with_one_line(
    store: Path, tmp_path: Path, scans: Path, extra: list[str], message: str,
    capsys: pytest.CaptureFixture[str],
) -> None:
    nolabels = tmp_path / "nolabels"
    nolabels.mkdir()
    shutil.copy(scans / "s0.bin", nolabels / "s0.bin")
    args = [a.format(nolabels=nolabels) for a in extra]
    assert main(["fit", "modes", "--sensor", OUSTER, "--store", str(store), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err and "Traceback" not in err


def test_fit_q_writes_a_report_with_the_q_plot(
    store: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.scan import Scan
    from app.sensors.known import KNOWN_LAYOUTS
    from tests.reports.conftest import Q_TRUE
    from tests.simulator import unorganised

    os_sim = simulate(default_scene(), rows=64, cols=2048, gain=OUSTER_LIKE_GAIN, quantize=True)
    # The VLP-32C's own beams: a refit refuses a scan that contradicts its profile's layout.
    vel = unorganised(simulate(default_scene(), rows=32, cols=1024, gain=OUSTER_LIKE_GAIN,
                               elevation_deg=KNOWN_LAYOUTS["velodyne-vlp32c"].elevations_deg))
    vel_scan = Scan(vel.scan.xyz,
                    np.clip(np.round(vel.scan.intensity / Q_TRUE), 0, 255).astype(np.float32))
    files = {"os.bin": os_sim.scan, "vel.bin": vel_scan}
    for name, scan in files.items():
        write_scan(tmp_path / name, scan)
    write_labels(tmp_path / "os.label", os_sim.labels)
    write_labels(tmp_path / "vel.label", vel.labels)
    report = tmp_path / "qreport"
    assert main(["fit", "q", "--ouster-scan", str(tmp_path / "os.bin"),
                 "--ouster-labels", str(tmp_path / "os.label"),
                 "--velodyne-scan", str(tmp_path / "vel.bin"),
                 "--velodyne-labels", str(tmp_path / "vel.label"),
                 "--store", str(store), "--report", str(report)]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert re.search(r"published velodyne-vlp32c version 2 \(not active\) from 1 scan sets",
                     captured.err)
    decode_png((report / "q.png").read_bytes())
    page = (report / "index.html").read_text()
    lo, hi = result["domain"]
    assert f"{lo:,.2f} – {hi:,.2f}" in page
