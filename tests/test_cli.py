"""The ``lidarseg`` command: outputs, exit codes, and one-line errors without tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import app.cli as cli
from app.cli import main
from app.formats import read_labels, write_labels, write_scan
from tests.api.helpers import build_store
from tests.conftest import RELLIS_OS1_LABELS, RELLIS_OS1_SCAN, RELLIS_VEL2OS1, RELLIS_VLP_SCAN, REPO
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_store(tmp_path_factory.mktemp("cli") / "store")


@pytest.fixture(scope="module")
def scan_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A simulated organised scan as .bin and its true labels as .label."""
    d = tmp_path_factory.mktemp("scans")
    sim = simulate(default_scene(), rows=64, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True)
    write_scan(d / "scene.bin", sim.scan)
    write_labels(d / "scene.label", sim.labels)
    return d / "scene.bin", d / "scene.label"


def test_segment_writes_one_label_per_point(
    store: Path, scan_files: tuple[Path, Path], tmp_path: Path
) -> None:
    scan, truth = scan_files
    out = tmp_path / "out.label"
    assert (
        main(
            [
                "segment",
                str(scan),
                "--sensor",
                "ouster-os1-64",
                "--out",
                str(out),
                "--store",
                str(store),
            ]
        )
        == 0
    )
    labels = read_labels(out)
    assert labels.shape == read_labels(truth).shape
    assert set(np.unique(labels)) <= {0, 3, 4, 17, 19, 31}
    assert (labels != 0).sum() > 0


def test_segment_folder_with_progress_and_summary(
    store: Path, scan_files: tuple[Path, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scan, _ = scan_files
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(3):
        (folder / f"s{i}.bin").write_bytes(scan.read_bytes())
    out = tmp_path / "labels"
    assert main(["segment", str(folder), "--out", str(out), "--store", str(store)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["s0.label", "s1.label", "s2.label"]
    summary = json.loads(capsys.readouterr().err.strip().splitlines()[-1])
    assert summary["files"] == 3


def test_a_folder_run_counts_its_scans_with_the_progress_bar_disabled(
    store: Path, scan_files: tuple[Path, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``TQDM_DISABLE=1`` (read by tqdm when it is first imported) gives bars that count
    nothing: the run must still count every scan, exit 0 and report none as not tried."""
    from tqdm import tqdm

    monkeypatch.setattr(cli, "_bar", lambda total, desc, *, unit: tqdm(total=total,
                                                                      disable=True))
    scan, _ = scan_files
    folder = tmp_path / "in"
    folder.mkdir()
    for i in range(3):
        (folder / f"s{i}.bin").write_bytes(scan.read_bytes())
    out = tmp_path / "labels"
    assert main(["segment", str(folder), "--out", str(out), "--store", str(store)]) == 0
    err = capsys.readouterr().err
    summary = json.loads(err.strip().splitlines()[-1])
    assert (summary["labelled"], summary["failed"], summary["skipped"]) == (3, 0, 0)
    assert "segmented 3 of 3 scans" in err and "not tried" not in err


def test_eval_json_on_the_simulated_scene(
    store: Path, scan_files: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    scan, labels = scan_files
    assert (
        main(
            [
                "eval",
                "--sensor",
                "ouster-os1-64",
                "--scan",
                str(scan),
                "--labels",
                str(labels),
                "--json",
                "--store",
                str(store),
            ]
        )
        == 0
    )
    result = json.loads(capsys.readouterr().out)
    assert set(result) == {"sensor", "profile_version", "iou", "miou", "points"}
    assert set(result["iou"]) == {"grass", "tree", "person", "bush", "puddle"}
    assert result["profile_version"] == 1 and result["points"] > 0
    # the fixture's modes are the scene's true reflectivities; the wall (tree) faces the
    # sensor, so its calibration is robust (the ground beyond 6 m is grazing, alpha > 74 deg,
    # where the small fixture alpha network's error dominates 1/cos alpha)
    assert result["iou"]["tree"] > 50  # chance level is ~20
    assert 0 <= result["miou"] <= 100


def test_eval_all_labelled_scores_the_other_classes_too(
    store: Path, scan_files: tuple[Path, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    scan, labels = scan_files
    truth = read_labels(labels)
    # relabel the ground plane's returns concrete (23): none of the five
    concrete = truth.copy()
    concrete[truth == 3] = 23
    path = tmp_path / "concrete.label"
    write_labels(path, concrete)
    common = ["eval", "--sensor", "ouster-os1-64", "--scan", str(scan), "--labels", str(path),
              "--json", "--store", str(store)]
    assert main(common) == 0
    paper = json.loads(capsys.readouterr().out)
    assert main([*common, "--all-labelled"]) == 0
    every = json.loads(capsys.readouterr().out)
    assert set(every) == set(paper) and set(every["iou"]) == set(paper["iou"])
    # the concrete points are scored: every one the model calls grass is a false positive
    assert every["points"] > paper["points"]
    # no grass left in the truth: grass can only score 0 (predicted somewhere) or be undefined
    assert paper["iou"]["grass"] in (None, 0.0) and every["iou"]["grass"] in (None, 0.0)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["segment", "/no/such/scan.bin", "--sensor", "ouster-os1-64"], "no such file"),
        (["segment", "{scan}", "--sensor", "no-such-sensor"], "unknown sensor profile"),
        (
            ["eval", "--sensor", "ouster-os1-64", "--scan", "{scan}", "--labels", "{bad_labels}"],
            "label",
        ),
        (
            [
                "eval",
                "--sensor",
                "ouster-os1-64",
                "--scan",
                "{scan}",
                "--scan",
                "{scan}",
                "--labels",
                "{labels}",
            ],
            "one --labels for every --scan",
        ),
        (
            ["eval", "--sensor", "ouster-os1-64", "--scan", "{scan}", "--labels", "{labels}",
             "--ontology", "semantickitti"],
            "not semantickitti ids",
        ),
        (
            ["eval", "--sensor", "ouster-os1-64", "--scan", "{scan}", "--labels",
             "{kitti_labels}"],
            "not rellis-3d ids",
        ),
        (["segment", "{scan}", "--intensity-scale", "-3"], "intensity_scale"),
        (
            [
                "transfer-labels",
                "--from-scan",
                "{scan}",
                "--from-labels",
                "{labels}",
                "--to-scan",
                "{scan}",
                "--transform",
                "{labels}",
                "--out",
                "{tmp}/x.label",
            ],
            "transform",
        ),
    ],
)
def test_bad_input_exits_2_with_one_line(
    argv: list[str],
    message: str,
    store: Path,
    scan_files: tuple[Path, Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    scan, labels = scan_files
    bad_labels = tmp_path / "short.label"
    bad_labels.write_bytes(b"\x00" * 12)
    # SemanticKITTI ids (road 40, sidewalk 48, building 50) where RELLIS-3D ids are expected
    kitti_labels = tmp_path / "kitti.label"
    n = read_labels(labels).size
    write_labels(kitti_labels, np.resize(np.array([40, 48, 50], dtype=np.uint32), n))
    args = [a.format(scan=scan, labels=labels, bad_labels=bad_labels, tmp=tmp_path,
                     kitti_labels=kitti_labels) for a in argv]
    if args[0] in ("segment", "eval"):
        args += ["--store", str(store)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    assert err.startswith("lidarseg: error:") and message in err.lower()


def test_real_process_bad_input_has_no_traceback(store: Path) -> None:
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "app",
            "eval",
            "--sensor",
            "ouster-os1-64",
            "--scan",
            "/nonexistent.bin",
            "--labels",
            "/nonexistent.label",
            "--store",
            str(store),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr


def test_usage_error_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["eval", "--sensor"])
    assert exc.value.code == 2


def test_transfer_labels_on_the_real_pair(tmp_path: Path) -> None:
    for p in (RELLIS_OS1_SCAN, RELLIS_OS1_LABELS, RELLIS_VLP_SCAN, RELLIS_VEL2OS1):
        if not p.exists():
            pytest.skip(f"shared data not available: {p}")
    out = tmp_path / "vel.label"
    assert (
        main(
            [
                "transfer-labels",
                "--from-scan",
                str(RELLIS_OS1_SCAN),
                "--from-labels",
                str(RELLIS_OS1_LABELS),
                "--to-scan",
                str(RELLIS_VLP_SCAN),
                "--transform",
                str(RELLIS_VEL2OS1),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    labels = read_labels(out)
    assert labels.shape == (37_334,)
    # the data README: median neighbour distance ~0.2 m; matched points whose Ouster
    # neighbour is void stay 0 as well, so a bit over half of the scan gets a class
    assert 0.5 < np.mean(labels != 0) < 0.95
    assert set(np.unique(labels)) >= {3, 4, 19}


def test_segment_ego_box_option_masks_the_box_and_refuses_bad_values(
    store: Path, scan_files: tuple[Path, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    scan, _ = scan_files
    base = ["segment", str(scan), "--sensor", "ouster-os1-64", "--store", str(store)]
    free, boxed = tmp_path / "free.label", tmp_path / "boxed.label"
    assert main([*base, "--out", str(free), "--ego-box", "none"]) == 0
    assert main([*base, "--out", str(boxed), "--ego-box", "8,12,-3,3,-5,5"]) == 0
    a, b = read_labels(free), read_labels(boxed)
    xyz = np.fromfile(scan, "<f4").reshape(-1, 4)[:, :3]
    inside = ((xyz[:, 0] >= 8) & (xyz[:, 0] <= 12) & (np.abs(xyz[:, 1]) <= 3)
              & (np.abs(xyz[:, 2]) <= 5))
    assert np.count_nonzero(a[inside]) > 50 and not b[inside].any()
    np.testing.assert_array_equal(a[~inside], b[~inside])
    capsys.readouterr()
    assert main([*base, "--out", str(boxed), "--ego-box", "1,2,3"]) == 2
    err = capsys.readouterr().err
    assert "ego_box" in err and "Traceback" not in err


@pytest.mark.parametrize("value", ["-1", "0", "nan", "inf"])
def test_segment_timeout_must_be_a_positive_finite_number(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: -1 was an internal error (httpx's ValueError), 0 an exit 1 for every scan."""
    with pytest.raises(SystemExit) as exc:
        main(["segment", "s.bin", "--url", "http://127.0.0.1:18777", f"--timeout={value}"])
    assert exc.value.code == 2
    assert ("argument --timeout: must be a finite number greater than 0, got "
            f"'{value}'") in capsys.readouterr().err


@pytest.mark.parametrize("url", ["notaurl", "127.0.0.1:8000", "ftp://host", "http://",
                                 "http://host:99999", "http://host:8000?x=1"])
def test_segment_url_that_is_not_http_host_port_is_a_usage_error(
    url: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """Before: exit 1 "cannot reach the server" (httpx took it for a relative URL)."""
    with pytest.raises(SystemExit) as exc:
        main(["segment", "s.bin", f"--url={url}"])
    assert exc.value.code == 2
    assert "argument --url: must be http://HOST[:PORT] or https://HOST[:PORT]" in (
        capsys.readouterr().err)


@pytest.mark.parametrize("url", ["http://127.0.0.1:8000", "https://lidar.example.org",
                                 "http://[::1]:8000/lidarseg"])
def test_segment_url_accepts_http_host_port(url: str) -> None:
    assert cli.server_url(url) == url


def test_segment_folder_with_out_an_existing_file_is_exit_2_before_any_work(
    store: Path, scan_files: tuple[Path, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
) -> None:
    scan, _ = scan_files
    folder = tmp_path / "in"
    folder.mkdir()
    (folder / "s0.bin").write_bytes(scan.read_bytes())
    out = tmp_path / "labels.txt"
    out.write_text("not a folder")

    def no_work(*args: object) -> None:
        raise AssertionError("the store was loaded before --out was checked")

    monkeypatch.setattr(cli, "_service", no_work)
    assert main(["segment", str(folder), "--out", str(out), "--store", str(store)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"lidarseg: error: --out {out} exists and is not a folder")
    assert out.read_text() == "not a folder"


def test_output_folder_checks_a_missing_folder_and_leaves_nothing(tmp_path: Path) -> None:
    assert cli.output_folder(tmp_path / "a" / "b", "--out") == tmp_path / "a" / "b"
    assert not (tmp_path / "a").exists()
    (tmp_path / "f").write_text("")
    with pytest.raises(cli.InvalidParameter, match="cannot be made a folder"):
        cli.output_folder(tmp_path / "f" / "sub", "--out")


@pytest.mark.parametrize("argv", [["profiles", "list"], ["segment", "{scan}"]])
def test_a_missing_store_is_exit_2_naming_it(
    argv: list[str], scan_files: tuple[Path, Path], tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Before: ``profiles list`` printed an empty list (exit 0), ``segment`` said "name one
    with ?sensor=" (HTTP wording, and no sensor name helps without a store)."""
    missing = tmp_path / "no-store"
    args = [a.format(scan=scan_files[0]) for a in argv]
    assert main([*args, "--store", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (f"lidarseg: error: no model store at {missing}: give --store DIR (a folder "
                   "of profiles) or set LIDARSEG_STORE")
    assert not missing.exists()
