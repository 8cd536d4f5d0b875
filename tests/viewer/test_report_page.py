"""The calibration report pages in the browser, from the real server (screenshot for the README)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from app.fitting.refit import refit_modes
from app.formats import read_labels, read_scan
from app.reports.stats import plot_data_for_version
from app.store import ModelStore
from tests.api.helpers import OUSTER, VELODYNE
from tests.conftest import RELLIS_OS1_LABELS, RELLIS_OS1_SCAN
from tests.e2e.server import Server
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate
from tests.viewer.conftest import save_screenshot

pytestmark = pytest.mark.e2e

IMAGES_JS = """() => [...document.images].map(i => [i.alt, i.complete && i.naturalWidth > 0,
                                                   i.naturalWidth, i.naturalHeight])"""


def version_with_plots(server: Server) -> int:
    """The active Ouster version when its report records plot data; else a new version refitted
    here from it (mode table on RELLIS 000001 when present, else on the simulator; the α model
    is the active version's) with the plot data a fit records."""
    store = ModelStore(server.store)
    active = store.active_version(OUSTER)
    assert active is not None
    if isinstance(json.loads(store.read_file(OUSTER, active, "report.json")).get("plots"), dict):
        return active
    if RELLIS_OS1_SCAN.exists() and RELLIS_OS1_LABELS.exists():
        scan = read_scan(RELLIS_OS1_SCAN)
        pairs = [(scan, read_labels(RELLIS_OS1_LABELS, n_points=len(scan)))]
        sources = ["rellis3d/os1/000001.bin"]
    else:
        sim = simulate(default_scene(), rows=64, cols=2048, gain=OUSTER_LIKE_GAIN,
                       quantize=True, noise_intensity=0.05, scale=65535.0)
        pairs, sources = [(sim.scan, sim.labels)], ["simulated default scene"]
    fitted = refit_modes(store.verify(OUSTER, active), pairs, sources=sources)
    report = fitted.report | {"plots": plot_data_for_version(fitted.files, pairs)}
    files = fitted.files | {"report.json": json.dumps(report).encode()}
    return store.publish(OUSTER, files, activate=False)


def test_report_page_renders_every_plot(page: Any, server: Server, screenshots: Path) -> None:
    version = version_with_plots(server)
    resp = page.goto(f"{server.url}/profiles/{OUSTER}/{version}/report")
    assert resp is not None and resp.status == 200
    assert "default-src 'none'" in resp.headers["content-security-policy"]  # and no violation
    images = page.evaluate(IMAGES_JS)
    # intensity, calibrated, α, IoU (+ the confusion matrix once the fit records it)
    assert len(images) >= 4 and all(ok for _, ok, _, _ in images), images
    confusion = page.inner_html("#plot-confusion")
    assert "<img" in confusion or "does not record the validation confusion" in confusion
    assert all((w, h) == (840, 480) for _, _, w, h in images)
    assert "Mode table" in page.inner_text("main")
    titles = page.eval_on_selector_all("figure h2", "hs => hs.map(h => h.textContent)")
    assert titles[:3] == ["Raw intensity vs range per class",
                          "Calibrated intensity per class with the fitted modes",
                          "α ground truth vs α model"]
    assert "Validation (IoU %)" in page.inner_text("main")
    save_screenshot(page, screenshots, "report.png")


def test_velodyne_report_shows_q_and_links_back(page: Any, server: Server) -> None:
    store = ModelStore(server.store)
    version = store.active_version(VELODYNE)
    page.goto(f"{server.url}/profiles/{VELODYNE}/{version}/report")
    images = page.evaluate(IMAGES_JS)
    assert any(alt.startswith("Q(r)") and ok for alt, ok, _, _ in images), images
    page.click('a[href="/"]')
    page.wait_for_selector("body[data-meta=loaded]")
    links = page.eval_on_selector_all("#reports a", "as => as.map(a => a.getAttribute('href'))")
    assert f"/profiles/{VELODYNE}/{version}/report" in links

