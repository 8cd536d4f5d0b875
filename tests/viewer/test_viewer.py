"""The viewer page in real headless Chromium against the real server process.

A real scan goes through the page (file input, or a drop), the page draws it; the tests read the
canvases' pixels back and compare the legend with the labels ``POST /segment`` returns.
"""

from __future__ import annotations

import base64
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.formats import encode_scan
from app.reports.ontology import RELLIS_ONTOLOGY, UNLABELLED_DISPLAY_RGB
from tests.e2e.server import Server
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate
from tests.viewer.conftest import save_screenshot, server_labels

pytestmark = pytest.mark.e2e

#: Counts every colour of a canvas (WebGL or 2D): {0xRRGGBB: pixels}.
COLOURS_JS = """(id) => {
  const c = document.getElementById(id);
  const t = document.createElement("canvas");
  t.width = c.width; t.height = c.height;
  const x = t.getContext("2d");
  x.drawImage(c, 0, 0);
  const d = x.getImageData(0, 0, t.width, t.height).data;
  const m = {};
  for (let i = 0; i < d.length; i += 4) {
    const k = (d[i] << 16) | (d[i + 1] << 8) | d[i + 2];
    m[k] = (m[k] || 0) + 1;
  }
  return m;
}"""


def colour_pixels(page: Any, canvas: str) -> dict[tuple[int, int, int], int]:
    raw = page.evaluate(COLOURS_JS, canvas)
    return {((int(k) >> 16) & 255, (int(k) >> 8) & 255, int(k) & 255): v for k, v in raw.items()}


def near(pixels: dict[tuple[int, int, int], int], rgb: tuple[int, int, int], tol: int = 2) -> int:
    return sum(n for c, n in pixels.items() if max(abs(a - b) for a, b in zip(c, rgb,
                                                                              strict=True)) <= tol)


def legend(page: Any) -> dict[int, int]:
    rows = page.eval_on_selector_all(
        "#legend li", "els => els.map(e => [Number(e.dataset.id), Number(e.dataset.count)])")
    return {int(i): int(n) for i, n in rows}


def info(page: Any) -> dict[str, str]:
    rows = page.eval_on_selector_all(
        "#info tr", "trs => trs.map(t => [t.cells[0].textContent, t.cells[1].textContent])")
    return {k: v for k, v in rows}


def open_viewer(page: Any, server: Server, query: str = "") -> None:
    page.goto(server.url + "/" + query)
    page.wait_for_selector("body[data-meta=loaded]", timeout=15000)


def wait_ready(page: Any) -> None:
    page.wait_for_selector("body[data-state=ready], body[data-state=error]", timeout=30000)
    assert page.get_attribute("body", "data-state") == "ready", page.inner_text("#status")


def class_colours(ids: np.ndarray) -> dict[int, tuple[int, int, int]]:
    return {int(i): (UNLABELLED_DISPLAY_RGB if i == 0 else RELLIS_ONTOLOGY[int(i)][1])
            for i in ids}


@pytest.mark.parametrize("renderer", ["webgl", "auto"])
def test_a_real_scan_is_segmented_drawn_and_counted(page: Any, server: Server, scan_file: Path,
                                                    renderer: str, screenshots: Path) -> None:
    body = scan_file.read_bytes()
    truth, headers = server_labels(server, body, "application/octet-stream")
    ids, counts = np.unique(truth, return_counts=True)
    open_viewer(page, server, f"?renderer={renderer}")
    page.set_input_files("#file", str(scan_file))
    wait_ready(page)

    # the legend counts are the server's labels, class by class
    assert legend(page) == dict(zip(ids.tolist(), counts.tolist(), strict=True))
    texts = page.eval_on_selector_all("#legend li .n", "els => els.map(e => e.textContent)")
    assert sorted(int(t.replace(",", "")) for t in texts) == sorted(counts.tolist())
    meta = info(page)
    assert meta["points"] == f"{truth.size:,}"
    assert meta["profile"] == headers["x-sensor-profile"]
    assert meta["version"] == f"v{headers['x-profile-version']} (report)"
    assert meta["intensity scale"] == headers["x-intensity-scale"]
    assert float(meta["round trip (ms)"]) > 0

    # both views show the classes in their RELLIS-3D colours
    colours = class_colours(ids)
    used = page.get_attribute("#view3d", "data-renderer")
    # headless Chromium has no GPU: WebGL runs on SwiftShader, so "auto" takes the JS path
    assert used == ("webgl" if renderer == "webgl" else "canvas2d")
    for canvas in ("bev", "view3d"):
        pixels = colour_pixels(page, canvas)
        drawn = {cid: near(pixels, rgb) for cid, rgb in colours.items()}
        big = [cid for cid, n in zip(ids.tolist(), counts.tolist(), strict=True)
               if cid != 0 and n >= 500]
        assert big, "the scan has no labelled class to draw"
        for cid in big:
            assert drawn[cid] > 20, (canvas, cid, drawn)
        assert sum(drawn[c] for c in big) > 3000, (canvas, drawn)
    if renderer == "auto":
        save_screenshot(page, screenshots, "viewer.png")


def test_legend_toggles_a_class_and_the_3d_view_rotates(page: Any, server: Server,
                                                        scan_file: Path) -> None:
    open_viewer(page, server)
    page.set_input_files("#file", str(scan_file))
    wait_ready(page)
    counts = legend(page)
    cid = max((c for c in counts if c != 0), key=lambda c: counts[c])
    rgb = class_colours(np.array([cid]))[cid]
    assert near(colour_pixels(page, "bev"), rgb, 0) > 0
    page.click(f'#legend li[data-id="{cid}"]')
    assert near(colour_pixels(page, "bev"), rgb, 0) == 0
    assert "hidden" in (page.get_attribute(f'#legend li[data-id="{cid}"]', "class") or "")
    page.click(f'#legend li[data-id="{cid}"]')
    assert near(colour_pixels(page, "bev"), rgb, 0) > 0

    before = colour_pixels(page, "view3d")
    box = page.locator("#view3d").bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 150, y + 40, steps=5)
    page.mouse.up()
    page.wait_for_timeout(100)  # the redraw is scheduled on the next animation frame
    assert colour_pixels(page, "view3d") != before
    # one frame of the 131k-point scan, measured in the page (rotate + draw, GPU finished)
    frame_ms = page.evaluate("""() => {
      const v = window.lidarsegViewer.view3d;
      const px = new Uint8Array(4);
      const t = performance.now();
      for (let i = 0; i < 10; i++) {
        v.yaw += 0.05;
        v.draw();
        if (v.gl) v.gl.readPixels(0, 0, 1, 1, v.gl.RGBA, v.gl.UNSIGNED_BYTE, px);  // wait for it
      }
      return (performance.now() - t) / 10;
    }""")
    assert frame_ms < 50, frame_ms  # the JS path here: measured ~8 ms for 131k points


def test_dropped_ply_with_a_chosen_sensor_in_the_software_3d_view(page: Any,
                                                                   server: Server) -> None:
    sim = simulate(default_scene(), rows=64, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True)
    ply = encode_scan(sim.scan, "application/x-ply")
    truth, _ = server_labels(server, ply, "application/x-ply", {"sensor": "ouster-os1-64"})
    open_viewer(page, server, "?renderer=canvas2d")
    assert page.get_attribute("#view3d", "data-renderer") == "canvas2d"
    page.select_option("#sensor", "ouster-os1-64")
    page.evaluate("""([b64, name]) => {
      const bytes = Uint8Array.from(atob(b64), ch => ch.charCodeAt(0));
      const dt = new DataTransfer();
      dt.items.add(new File([bytes], name));
      document.getElementById("drop").dispatchEvent(
        new DragEvent("drop", { dataTransfer: dt, bubbles: true, cancelable: true }));
    }""", [base64.b64encode(ply).decode(), "scene.ply"])
    wait_ready(page)
    ids, counts = np.unique(truth, return_counts=True)
    assert legend(page) == dict(zip(ids.tolist(), counts.tolist(), strict=True))
    assert info(page)["routing"] == "explicit"
    pixels = colour_pixels(page, "view3d")
    for cid, rgb in class_colours(ids).items():
        if cid != 0 and counts[ids.tolist().index(cid)] >= 300:
            assert near(pixels, rgb, 0) > 5, (cid, rgb)


def test_labels_download_as_the_server_returned_them(page: Any, server: Server,
                                                     scan_file: Path) -> None:
    truth, _ = server_labels(server, scan_file.read_bytes(), "application/octet-stream")
    open_viewer(page, server)
    page.set_input_files("#file", str(scan_file))
    wait_ready(page)
    with page.expect_download() as dl:
        page.click("#download")
    download = dl.value
    assert download.suggested_filename == scan_file.stem + ".label"
    got = np.frombuffer(Path(download.path()).read_bytes(), dtype="<u4")
    np.testing.assert_array_equal(got, truth)


def test_errors_are_shown_not_thrown(page: Any, server: Server, tmp_path: Path) -> None:
    open_viewer(page, server)
    bad = tmp_path / "broken.bin"
    bad.write_bytes(b"\x00" * 7)
    page.set_input_files("#file", str(bad))
    page.wait_for_selector("body[data-state=error]", timeout=15000)
    status = page.inner_text("#status")
    assert status.startswith("HTTP 400:") and "16-byte rows" in status
    other = tmp_path / "notes.txt"
    other.write_text("hello")
    page.set_input_files("#file", str(other))
    assert re.search(r"unsupported file type", page.inner_text("#status"))


def test_the_page_runs_under_its_content_security_policy(page: Any, server: Server,
                                                         csp_violations: list[str]) -> None:
    """The policy reaches the browser and is enforced: an injected inline script does not
    run, a request to another origin is refused, and Chromium reports both."""
    open_viewer(page, server)
    assert page.evaluate("""() => {
      const s = document.createElement("script");
      s.textContent = "window.injected = true";
      document.head.appendChild(s);
      return window.injected === undefined;
    }""")
    refused = page.evaluate("""() => fetch("http://127.0.0.2:9/x").then(() => false,
                                                                      () => true)""")
    assert refused
    page.wait_for_timeout(200)  # console messages arrive asynchronously
    assert any("script-src" in v for v in csp_violations), csp_violations
    assert any("connect-src" in v for v in csp_violations), csp_violations
    csp_violations.clear()  # provoked on purpose
