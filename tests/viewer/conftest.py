"""Viewer fixtures: one real server process (``tests/e2e/server.py``) and one headless Debian
Chromium (driven by playwright's Python API, no browser download) for the whole package.

Chromium flags: the probe's set for this machine's closed network (no background connections)
plus ``--enable-unsafe-swiftshader``, which keeps WebGL on SwiftShader (CPU) in headless mode
without a GPU; measured here: WebGL renders through "ANGLE (Google, Vulkan 1.3.0 (SwiftShader
Device (Subzero)))" with or without the flag, which future Chromium versions may require.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.api.helpers import build_store, kitti_bytes
from tests.conftest import RELLIS_OS1_SCAN, REPO
from tests.e2e.server import BODY_LIMIT, REPO_STORE, Server, start_server, stop_server, usable_store
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--headless", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--enable-unsafe-swiftshader",
]
#: The README's screenshots, refreshed on purpose by ``make screenshots`` only.
DOCS_IMG = REPO / "docs" / "img"
#: Set (to a folder) by ``make screenshots``: the tests then save their screenshots there. Unset,
#: they go to a temporary folder, so that ``make test`` never rewrites a tracked file.
SCREENSHOTS_ENV = "LIDARSEG_SCREENSHOTS_DIR"


@pytest.fixture(scope="package")
def screenshots(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder the tests save their screenshots in: ``$LIDARSEG_SCREENSHOTS_DIR`` (created
    when missing) or a fresh temporary folder."""
    chosen = os.environ.get(SCREENSHOTS_ENV)
    if not chosen:
        return tmp_path_factory.mktemp("screenshots")
    folder = Path(chosen)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def save_screenshot(page: Any, folder: Path, name: str) -> Path:
    """Full-page PNG of ``page`` as ``folder/name``; fails unless a PNG was written."""
    path = folder / name
    page.screenshot(path=str(path), full_page=True)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    return path


@pytest.fixture(scope="package")
def store_template(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bool]:
    """(store to copy, whether it is the repository's real one), like the e2e tests."""
    if REPO_STORE.is_dir() and usable_store(REPO_STORE):
        return REPO_STORE, True
    return build_store(tmp_path_factory.mktemp("viewer-fixture-store") / "store"), False


@pytest.fixture(scope="package")
def server(store_template: tuple[Path, bool],
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(store_template, tmp_path_factory.mktemp("viewer-server"),
                       env={"LIDARSEG_MAX_BODY_BYTES": str(BODY_LIMIT)})
    try:
        yield srv
    finally:
        stop_server(srv)


@pytest.fixture(scope="package")
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (`make test` installs Debian's chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture
def csp_violations() -> list[str]:
    """Content-Security-Policy violations Chromium reports on the console of ``page``."""
    return []


@pytest.fixture
def page(browser: Any, csp_violations: list[str]) -> Iterator[Any]:
    """A fresh page (1600 x 1000) that fails the test on any script error or CSP violation
    (the pages run under the policies the server sends; a test that provokes a violation
    on purpose empties ``csp_violations``)."""
    context = browser.new_context(viewport={"width": 1600, "height": 1000},
                                  accept_downloads=True)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.on("console", lambda m: csp_violations.append(m.text)
          if "Content Security Policy" in m.text else None)
    try:
        yield pg
    finally:
        context.close()
    assert not errors, f"script errors in the page: {errors}"
    assert not csp_violations, f"content security policy violations: {csp_violations}"


@pytest.fixture(scope="package")
def scan_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The real RELLIS OS1-64 scan when present, else a simulated 64 x 2048 scan as .bin."""
    if RELLIS_OS1_SCAN.exists():
        return RELLIS_OS1_SCAN
    sim = simulate(default_scene(), rows=64, cols=2048, gain=OUSTER_LIKE_GAIN, quantize=True,
                   scale=65535.0)
    path = tmp_path_factory.mktemp("viewer-scan") / "simulated.bin"
    path.write_bytes(kitti_bytes(sim.scan))
    return path


def server_labels(server: Server, body: bytes, content_type: str,
                  params: dict[str, str] | None = None) -> tuple[np.ndarray, dict[str, str]]:
    """Labels (N,) uint32 and headers of POST /segment for ``body``: the truth to compare with."""
    import httpx

    resp = httpx.post(server.url + "/segment", content=body, params=params or {},
                      headers={"Content-Type": content_type}, timeout=60)
    assert resp.status_code == 200, resp.text
    return np.frombuffer(resp.content, dtype="<u4").copy(), dict(resp.headers)
