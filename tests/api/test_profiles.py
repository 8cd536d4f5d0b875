"""GET /profiles, GET /profiles/{name}, reports, activation, and path-traversal refusals."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.store import ModelStore
from tests.api.helpers import OUSTER, VELODYNE, assert_error, mode_table


def tree_digest(root: Path) -> str:
    """Hash of every file name and content under ``root`` (detects any change)."""
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".lock":
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_list_profiles(client: TestClient) -> None:
    resp = client.get("/profiles")
    assert resp.status_code == 200
    items = resp.json()["profiles"]
    assert [p["name"] for p in items] == [OUSTER, VELODYNE]
    for p in items:
        assert p["versions"] == [1] and p["active"] == 1 and p["serving"] == 1
        assert p["error"] is None


def test_profile_detail(client: TestClient) -> None:
    resp = client.get(f"/profiles/{VELODYNE}")
    assert resp.status_code == 200
    d = resp.json()
    assert d["name"] == VELODYNE and d["versions"] == [1] and d["active"] == 1
    assert d["parameters"]["intensity_units"] == "velodyne-8bit"
    assert d["parameters"]["reference_profile"] == OUSTER
    assert d["modes"] == mode_table().to_dict()
    assert d["q"]["coefficients"] == [2.0]


def test_report_of_a_version(client: TestClient) -> None:
    resp = client.get(f"/profiles/{OUSTER}/versions/1/report")
    assert resp.status_code == 200
    assert resp.json()["kind"] == "tests/api fixture"
    assert_error(client.get(f"/profiles/{OUSTER}/versions/7/report"), 404, contains="7")
    assert_error(
        client.get(f"/profiles/{OUSTER}/versions/x/report"), 422, contains="positive integer"
    )


def test_unknown_profile_is_404(client: TestClient) -> None:
    assert_error(client.get("/profiles/hokuyo"), 404, contains="hokuyo")


@pytest.mark.parametrize(
    "raw_name",
    [
        "..%2F..%2Fetc",
        "%2e%2e",
        "..",
        "%2E%2E%2Fouster-os1-64",
        "ouster-os1-64%00",
        "Ouster-OS1-64",
        "a%5Cb",
        ".lock",
        "ouster-os1-64%2F1",
    ],
)
def test_traversal_names_never_reach_the_filesystem(
    client: TestClient, admin: dict[str, str], store_dir: Path, raw_name: str
) -> None:
    before = tree_digest(store_dir.parent)
    base = str(client.base_url)
    for method, path, params in (
        ("GET", f"/profiles/{raw_name}", {}),
        ("GET", f"/profiles/{raw_name}/versions/1/report", {}),
        ("POST", f"/profiles/{raw_name}/activate", {"version": "1"}),
    ):
        # A pre-encoded URL, so the client sends the name byte for byte.
        resp = client.request(method, base + path, params=params, headers=admin)
        if resp.request.url.path == "/" and method == "GET":
            continue  # the client folded "/profiles/.." into "/" (the viewer page)
        assert_error(resp, 404)
    assert tree_digest(store_dir.parent) == before


@pytest.mark.parametrize("version", ["0", "-1", "1.5", "..%2F1", "abc", "1e3", "", " ", "0x1"])
def test_bad_versions_are_422(
    client: TestClient, admin: dict[str, str], store_dir: Path, version: str
) -> None:
    before = tree_digest(store_dir)
    resp = client.post(
        f"{client.base_url}/profiles/{OUSTER}/activate?version={version}", headers=admin
    )
    assert_error(resp, 422, contains="version")
    assert tree_digest(store_dir) == before


def test_missing_version_is_422(client: TestClient, admin: dict[str, str]) -> None:
    assert_error(
        client.post(f"/profiles/{OUSTER}/activate", headers=admin), 422, contains="version"
    )


def test_unknown_version_is_404(client: TestClient, admin: dict[str, str]) -> None:
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": 99}, headers=admin)
    assert_error(resp, 404, contains="99")


def test_activating_a_corrupt_version_is_refused(
    client: TestClient, admin: dict[str, str], store_dir: Path
) -> None:
    store = ModelStore(store_dir)
    files = store.verify(OUSTER, 1)
    files.pop("checksums.json", None)
    v2 = store.publish(OUSTER, files)
    (store_dir / OUSTER / str(v2) / "modes.json").write_bytes(b"{tampered}")
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": v2}, headers=admin)
    assert_error(resp, 422, contains="checksum")  # the admin asked for something unloadable
    assert store.active_version(OUSTER) == 1
    assert client.get(f"/profiles/{OUSTER}").json()["serving"] == 1


def test_activate_then_roll_back(
    client: TestClient, admin: dict[str, str], store_dir: Path
) -> None:
    store = ModelStore(store_dir)
    files = store.verify(VELODYNE, 1)
    files.pop("checksums.json", None)
    assert store.publish(VELODYNE, files) == 2
    resp = client.post(f"/profiles/{VELODYNE}/activate", params={"version": 2}, headers=admin)
    assert resp.status_code == 200, resp.text
    assert resp.json() == {"name": VELODYNE, "active": 2, "serving": 2}
    assert store.active_version(VELODYNE) == 2
    resp = client.post(f"/profiles/{VELODYNE}/activate", params={"version": "1"}, headers=admin)
    assert resp.json() == {"name": VELODYNE, "active": 1, "serving": 1}


def test_a_profile_another_worker_just_registered_is_a_503_not_a_404(store_dir: Path) -> None:
    """With 2 workers, scans sent just after a 201 registration through the other worker got
    404 "unknown sensor profile" until this worker's reload (audit): not the client's fault."""
    from app.main import create_app
    from tests.api.helpers import make_settings

    root = store_dir  # a copy per test
    with TestClient(create_app(make_settings(root, reload_interval_s=3600))) as c:
        store = ModelStore(root)
        files = store.verify(OUSTER, store.active_version(OUSTER) or 1)
        store.publish("twin", files, activate=True, new_profile=True)  # "another worker"
        resp = c.post("/segment?sensor=twin", content=b"\0" * 16,
                      headers={"Content-Type": "application/octet-stream"})
        assert_error(resp, 503, contains="'twin' is not loaded in this worker yet")
        assert resp.headers["Retry-After"] == "1"
        assert_error(c.post("/segment?sensor=nope", content=b"\0" * 16,
                            headers={"Content-Type": "application/octet-stream"}), 404)


def test_activations_through_two_workers_answer_their_own_write(
        store_dir: Path, admin: dict[str, str]) -> None:
    """Two apps on one store stand for two workers: each activation's answer is the version
    it activated (across workers, 2 of 48 concurrent ones answered another's write: the lock
    that serialises activations is per process; the store's flock now covers the read-back)."""
    import threading

    from app.main import create_app
    from tests.api.helpers import make_settings

    store = ModelStore(store_dir)
    files = store.verify(VELODYNE, 1)
    files.pop("checksums.json", None)
    assert store.publish(VELODYNE, files) == 2
    wrong: list[tuple[int, dict[str, object]]] = []
    with TestClient(create_app(make_settings(store_dir))) as a, \
            TestClient(create_app(make_settings(store_dir))) as b:

        def activate(c: TestClient, version: int) -> None:
            for _ in range(40):
                got = c.post(f"/profiles/{VELODYNE}/activate", params={"version": version},
                             headers=admin).json()
                if got["active"] != version or got["serving"] != version:
                    wrong.append((version, got))

        threads = [threading.Thread(target=activate, args=(c, v))
                   for c in (a, b) for v in (1, 2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    assert wrong == []
