"""The default store's selections that are rules on held-out scores (the fits themselves are
checked by tests/test_model_store.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from app.fitting.build_store import COPIES_MAX_LOSS, keep_coarse_copies, main


def _validation(blocks: float, coarse: tuple[float, ...] | None) -> dict[str, Any]:
    v: dict[str, Any] = {"fused_smoothed": {"paper_protocol": {"miou": blocks}}}
    if coarse is not None:
        v["coarser_sampling"] = {"computed_on": "...", **{
            f"{i + 2}x": {"paper_protocol": {"miou": m}} for i, m in enumerate(coarse)}}
    return v


@pytest.mark.parametrize(("with_copies", "without", "keep"), [
    ((38.3, (36.5, 34.7)), (38.3, (32.8, 27.8)), True),   # same blocks, better coarse
    ((37.6, (36.5, 34.7)), (38.3, (32.8, 27.8)), True),   # within the one-point rule
    ((37.2, (36.5, 34.7)), (38.3, (32.8, 27.8)), False),  # more than a point lost
    ((39.0, (30.0, 30.0)), (38.0, (31.0, 30.0)), False),  # nothing gained at coarse
    ((39.0, None), (38.0, None), False),                  # no coarse scores: no evidence
])
def test_coarse_copies_are_kept_by_the_one_point_rule(
        with_copies: tuple[float, tuple[float, ...] | None],
        without: tuple[float, tuple[float, ...] | None], keep: bool) -> None:
    assert COPIES_MAX_LOSS == 1.0
    assert keep_coarse_copies(_validation(*with_copies), _validation(*without)) is keep


def test_workers_below_one_is_exit_2_before_anything_is_fitted(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    store = tmp_path / "store"
    assert main(["--data", str(tmp_path), "--store", str(store), "--workers", "0"]) == 2
    assert "--workers must be >= 1, got 0" in capsys.readouterr().err
    assert not store.exists()
