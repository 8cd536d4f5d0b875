"""The shipped ``model_store/`` is what the code fits from ../shared/data (issue 14).

The store is refitted into a temporary folder by the same command ``make model-store`` runs,
and every model file must match the shipped one byte for byte, every report number too (the
fit times aside). A change to a feature definition, a fit or the data therefore fails here
with the command that refreshes the store, instead of leaving a stale model shipped beside
green tests. Single-threaded BLAS on both sides: the fits are then bit-for-bit repeatable.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import DATA_DIR, REPO, require

STORE = REPO / "model_store"
REFRESH = "run `make model-store` and commit model_store/"
#: Report keys that measure the machine, not the fit.
TIMINGS = {"fit_seconds", "stage_seconds"}
#: The environment `make model-store` fits in (see the Makefile's FIT_ENV).
FIT_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _without_timings(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if k not in TIMINGS}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


@pytest.fixture(scope="module")
def refitted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    require(DATA_DIR / "rellis3d" / "os1" / "000001.bin",
            DATA_DIR / "semantickitti" / "seq00" / "000000.bin")
    out = tmp_path_factory.mktemp("refit") / "store"
    proc = subprocess.run(
        [sys.executable, "-m", "app.fitting.build_store", "--data", str(DATA_DIR),
         "--store", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=3600,
        env={**os.environ, **FIT_ENV},
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


def _versions(root: Path) -> dict[str, Path]:
    return {p.name: p / (p / "ACTIVE").read_text().strip() for p in sorted(root.iterdir())
            if (p / "ACTIVE").is_file()}


@pytest.mark.data
def test_the_shipped_store_is_what_the_code_fits(refitted: Path) -> None:
    shipped, fresh = _versions(STORE), _versions(refitted)
    assert set(shipped) == set(fresh), (
        f"profiles differ: {sorted(shipped)} vs {sorted(fresh)}; {REFRESH}")
    for name, version in fresh.items():
        old = shipped[name]
        files = sorted(p.name for p in version.iterdir())
        assert files == sorted(p.name for p in old.iterdir()), f"{name}: files differ; {REFRESH}"
        for f in files:
            if f in ("report.json", "checksums.json"):
                continue  # the report holds fit times; checksums follow the files
            assert (version / f).read_bytes() == (old / f).read_bytes(), (
                f"{name}/{f} is not what the code fits from the shared data; {REFRESH}")
        new_report = _without_timings(json.loads((version / "report.json").read_text()))
        old_report = _without_timings(json.loads((old / "report.json").read_text()))
        assert new_report == old_report, f"{name}/report.json numbers differ; {REFRESH}"
