"""The viewer's routes without a browser: page, assets, ontology, and the xyz npy answer."""

from __future__ import annotations

import io
import re
from collections.abc import Iterator

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api.routes.segment import FEATURES_DTYPE, FEATURES_XYZ_DTYPE
from app.api.routes.viewer import STATIC_DIR
from app.formats import encode_scan
from app.main import create_app
from app.reports.ontology import RELLIS_ONTOLOGY
from tests.api.helpers import OUSTER, build_store, kitti_bytes, make_settings
from tests.simulator import OUSTER_LIKE_GAIN, SimulatedScan, default_scene, simulate


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    store = build_store(tmp_path_factory.mktemp("viewer-routes") / "store")
    with TestClient(create_app(make_settings(store))) as c:
        yield c


def test_the_page_carries_a_content_security_policy(client: TestClient) -> None:
    """Scripts from the app only (no inline script, no CDN), the app's own API only; the
    browser tests run the page under it (``tests/viewer/conftest.py`` fails on a violation)."""
    h = client.get("/").headers
    assert h["x-content-type-options"] == "nosniff"
    assert h["cache-control"] == "no-cache"
    csp = {d.split()[0]: d.split()[1:] for d in h["content-security-policy"].split("; ")}
    assert csp["default-src"] == ["'none'"]
    assert csp["script-src"] == ["'self'"] and csp["connect-src"] == ["'self'"]
    assert csp["frame-ancestors"] == ["'none'"] and csp["base-uri"] == ["'none'"]
    assert client.head("/").headers["content-security-policy"] == h["content-security-policy"]


@pytest.fixture(scope="module")
def sim() -> SimulatedScan:
    return simulate(default_scene(), rows=64, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True)


def test_the_page_and_every_asset_it_loads_are_served(client: TestClient) -> None:
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert client.head("/").status_code == 200
    refs = re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text)
    assert "/static/viewer.js" in refs and "/static/viewer.css" in refs
    modules = {"/static/viewer.js"}
    todo = ["viewer.js"]
    while todo:  # follow the ES module imports
        src = (STATIC_DIR / todo.pop()).read_text()
        for name in re.findall(r'from "\./([a-z0-9]+\.js)"', src):
            if f"/static/{name}" not in modules:
                modules.add(f"/static/{name}")
                todo.append(name)
    assert modules == {"/static/viewer.js", "/static/npy.js", "/static/bev.js",
                       "/static/view3d.js"}
    for ref in sorted(set(refs) | modules):
        resp = client.get(ref)
        assert resp.status_code == 200, ref
        kind = "javascript" if ref.endswith(".js") else "css"
        assert kind in resp.headers["content-type"], (ref, resp.headers["content-type"])
        assert resp.headers["x-content-type-options"] == "nosniff", ref
    # no way out of the static folder (app/static/../main.py is app/main.py)
    for raw in ("/static/%2e%2e/main.py", "/static/..%2Fmain.py", "/static/%2E%2E%2Fmain.py"):
        resp = client.get(str(client.base_url) + raw)
        assert resp.status_code == 404 and "create_app" not in resp.text, raw


@pytest.mark.parametrize("value", ["bytes=abc", "bytes=5-1", "items=0-1", "bytes=99999999-",
                                   "bytes=0-10"])
@pytest.mark.parametrize("path", ["/", "/static/viewer.js"])
def test_the_page_and_its_assets_are_always_sent_whole(client: TestClient, path: str,
                                                      value: str) -> None:
    """Starlette answered a Range it could not parse with a plain-text 400 and one past the
    end with an empty 416 (audit); RFC 9110 lets a server ignore Range."""
    whole = client.get(path)
    resp = client.get(path, headers={"Range": value})
    assert resp.status_code == 200 and resp.content == whole.content
    assert resp.headers["x-content-type-options"] == "nosniff"


def test_assets_use_nothing_from_the_network() -> None:
    for path in STATIC_DIR.iterdir():
        text = path.read_text()
        assert not re.search(r"https?://", text), path.name
        assert "cdn" not in text.lower(), path.name


def test_ontology_has_the_official_rellis_colours(client: TestClient) -> None:
    doc = client.get("/viewer/ontology").json()
    by_id = {c["id"]: (c["name"], tuple(c["rgb"])) for c in doc["classes"]}
    assert by_id == {k: (n, tuple(rgb)) for k, (n, rgb) in RELLIS_ONTOLOGY.items()}
    # the paper's five classes, as in RELLIS-3D's ontology
    assert by_id[3] == ("grass", (0, 102, 0)) and by_id[4] == ("tree", (0, 255, 0))
    assert by_id[17] == ("person", (204, 153, 255)) and by_id[19] == ("bush", (255, 153, 204))
    assert by_id[31] == ("puddle", (134, 255, 239))


def npy_answer(client: TestClient, body: bytes, media: str, **params: str) -> np.ndarray:
    resp = client.post("/segment", content=body, params={"sensor": OUSTER, **params},
                       headers={"Content-Type": media, "Accept": "application/x-npy"})
    assert resp.status_code == 200, resp.text
    return np.load(io.BytesIO(resp.content), allow_pickle=False)


@pytest.mark.parametrize("media", ["application/octet-stream", "application/x-ply",
                                   "application/x-pcd"])
def test_xyz_npy_answer_carries_the_decoded_points(client: TestClient, sim: SimulatedScan,
                                                   media: str) -> None:
    body = kitti_bytes(sim.scan) if media == "application/octet-stream" else encode_scan(
        sim.scan, media)
    rec = npy_answer(client, body, media, xyz="true")
    assert rec.dtype == FEATURES_XYZ_DTYPE and rec.shape == (len(sim.scan),)
    np.testing.assert_array_equal(np.stack([rec["x"], rec["y"], rec["z"]], axis=1), sim.scan.xyz)
    plain = npy_answer(client, body, media)
    assert plain.dtype == FEATURES_DTYPE
    for field in ("label", "reflectivity", "alpha"):
        np.testing.assert_array_equal(rec[field], plain[field])
    labels = client.post("/segment", content=body, params={"sensor": OUSTER},
                         headers={"Content-Type": media}).content
    np.testing.assert_array_equal(rec["label"], np.frombuffer(labels, dtype="<u4"))


def test_npy_data_offset_is_word_aligned_for_the_page(client: TestClient,
                                                      sim: SimulatedScan) -> None:
    resp = client.post("/segment", content=kitti_bytes(sim.scan),
                       params={"sensor": OUSTER, "xyz": "true"},
                       headers={"Content-Type": "application/octet-stream",
                                "Accept": "application/x-npy"})
    raw = resp.content
    header_len = int.from_bytes(raw[8:10], "little")
    assert raw[6] == 1 and (10 + header_len) % 16 == 0  # npy.js reads 32-bit words in place
    assert len(raw) == 10 + header_len + len(sim.scan) * FEATURES_XYZ_DTYPE.itemsize

