"""Shared fixtures: where the real data lives, and skipping politely when it does not."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
DATA_DIR = (REPO.parent / "shared" / "data").resolve()

RELLIS_OS1_SCAN = DATA_DIR / "rellis3d" / "os1" / "000001.bin"
RELLIS_OS1_LABELS = DATA_DIR / "rellis3d" / "os1" / "000001.label"
RELLIS_VLP_SCAN = DATA_DIR / "rellis3d" / "vlp32c" / "vel000104.bin"
RELLIS_VEL2OS1 = DATA_DIR / "rellis3d" / "vel2os1.yaml"


def require(*paths: Path) -> None:
    """Skip the calling test with a reason unless every path exists."""
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        pytest.skip(f"shared data not available: {', '.join(missing)}")


@pytest.fixture
def rellis_os1() -> tuple[Path, Path]:
    """(scan, labels) of the labelled RELLIS-3D OS1-64 scan; skips when absent."""
    require(RELLIS_OS1_SCAN, RELLIS_OS1_LABELS)
    return RELLIS_OS1_SCAN, RELLIS_OS1_LABELS


@pytest.fixture
def rellis_vlp() -> tuple[Path, Path]:
    """(scan, vel2os1.yaml) of the unlabelled RELLIS-3D VLP-32C scan; skips when absent."""
    require(RELLIS_VLP_SCAN, RELLIS_VEL2OS1)
    return RELLIS_VLP_SCAN, RELLIS_VEL2OS1


@pytest.fixture(autouse=True, scope="session")
def _fit_cache_in_a_temporary_folder(tmp_path_factory: pytest.TempPathFactory) -> None:
    """``lidarseg fit`` keeps per-scan results in a cache (default ~/.cache/lidarseg/fit):
    tests write only to temporary folders."""
    os.environ["LIDARSEG_FIT_CACHE"] = str(tmp_path_factory.mktemp("fit-cache"))
