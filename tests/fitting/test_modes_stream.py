"""Streamed mode-table refits: histograms merge exactly, so a LocalCluster of two workers and
this process give the same table; bad scans are named or skipped like the fused fit's."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from app.fitting.cluster import DaskMapper
from app.fitting.refit import refit_modes
from app.fitting.scans import folder_items
from app.pipeline.segmenter import MODES_FILE
from app.store import ModelStore
from tests.api.helpers import OUSTER, build_store
from tests.fitting.test_fused_stream import write_scans


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_store(tmp_path_factory.mktemp("modes-store") / "store")


def test_two_workers_give_the_in_process_table(store: Path, tmp_path: Path) -> None:
    write_scans(tmp_path / "scans", range(60, 63))
    items = folder_items(tmp_path / "scans")
    base = ModelStore(store).verify(OUSTER, 1)
    here = refit_modes(base, items=items)
    with DaskMapper(workers=2) as mapper:
        there = refit_modes(base, items=items, mapper=mapper)
    assert there.files[MODES_FILE] == here.files[MODES_FILE]
    assert there.report["validation"] == here.report["validation"]
    assert here.report["plots_computed_on"] == "every scan"
    # the whole table counts every selected labelled point of the five classes of 3 scans
    counts = dict(zip(here.report["mode_table"]["names"], here.report["mode_table"]["counts"],
                      strict=True))
    assert counts["grass"] > 0 and sum(p["points"] for p in
                                       here.report["class_points"].values()) > 0


def test_skip_bad_leaves_the_bad_scan_out(store: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    scans = tmp_path / "scans"
    write_scans(scans, range(70, 73))
    (scans / "0071.label").write_bytes(b"\x01\x00")
    args = ["fit", "modes", "--sensor", OUSTER, "--scans-dir", str(scans), "--store",
            str(store), "--no-cache"]
    assert main(args) == 2
    assert "0071.label" in capsys.readouterr().err
    assert main([*args, "--skip-bad"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["scans"] == 2 and result["skipped"] == [str(scans / "0071.bin")]
