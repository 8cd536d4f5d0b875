"""Fixtures of the onboarding tests: a copy of the shipped store, an app over it, and the
CLI's one-line refusal."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from tests.api.helpers import make_settings
from tests.conftest import REPO


@pytest.fixture
def store(tmp_path: Path) -> Path:
    """A copy of the shipped model store (registrations write into it)."""
    return Path(shutil.copytree(REPO / "model_store", tmp_path / "store"))


@pytest.fixture
def client(store: Path) -> Iterator[TestClient]:
    with TestClient(create_app(make_settings(store))) as c:
        yield c


def refusal_line(capsys: pytest.CaptureFixture[str]) -> str:
    """The CLI's stderr, asserted to be one non-empty line (a refusal in one sentence)."""
    _, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    return lines[0]
