"""The README's screenshots are refreshed on purpose (``make screenshots``), never by a test run."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from tests.conftest import REPO
from tests.viewer.conftest import DOCS_IMG, SCREENSHOTS_ENV


def test_a_test_run_saves_screenshots_outside_the_repository(screenshots: Path) -> None:
    if os.environ.get(SCREENSHOTS_ENV):
        pytest.skip(f"{SCREENSHOTS_ENV} is set: this run refreshes the screenshots on purpose")
    assert not screenshots.resolve().is_relative_to(REPO.resolve()), screenshots


def test_make_screenshots_saves_them_where_the_readme_shows_them() -> None:
    makefile = (REPO / "Makefile").read_text()
    readme = (REPO / "README.md").read_text()
    folder = DOCS_IMG.relative_to(REPO).as_posix()
    assert f"{SCREENSHOTS_ENV}=$(CURDIR)/{folder} " in makefile
    for name in ("viewer.png", "report.png"):
        assert f"]({folder}/{name})" in readme, name
