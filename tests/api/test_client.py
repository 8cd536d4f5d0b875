"""app.client against the real app (through a TestClient and an ASGI transport)."""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.client import AsyncLidarSegClient, LidarSegClient, LidarSegHTTPError
from app.formats import write_scan
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes
from tests.simulator import SimulatedScan


@pytest.fixture
def api(client: TestClient) -> Iterator[LidarSegClient]:
    yield LidarSegClient(str(client.base_url), token=TOKEN, http=client)


def test_segment_scan_bytes_and_array(api: LidarSegClient, sim: SimulatedScan) -> None:
    r = api.segment(sim.scan, sensor=OUSTER)
    assert r.labels.dtype == np.uint32 and r.labels.shape == (len(sim.scan),)
    assert r.sensor == OUSTER and r.profile_version == 1
    assert r.intensity_scale == 1.0 and r.routing == "explicit"
    assert {"decode", "alpha"} <= set(r.timing_ms)
    raw = api.segment(kitti_bytes(sim.scan))
    np.testing.assert_array_equal(raw.labels, r.labels)
    assert raw.routing.startswith("organised")
    arr = np.hstack([sim.scan.xyz, sim.scan.intensity[:, None]])
    np.testing.assert_array_equal(api.segment(arr, sensor=OUSTER).labels, r.labels)
    npy = api.segment(arr, sensor=OUSTER, media_type="application/x-npy")
    np.testing.assert_array_equal(npy.labels, r.labels)
    feats = api.segment(sim.scan, sensor=OUSTER, features=True)
    assert feats.features is not None
    np.testing.assert_array_equal(feats.labels, r.labels)
    assert set(feats.features.dtype.names or ()) == {"label", "reflectivity", "alpha",
                                                         "confidence"}


@pytest.mark.parametrize("ext", [".bin", ".npy", ".ply", ".pcd"])
def test_segment_file_by_extension(api: LidarSegClient, sim: SimulatedScan, tmp_path: Path,
                                   ext: str) -> None:
    path = tmp_path / f"scan{ext}"
    write_scan(path, sim.scan)
    r = api.segment_file(path, sensor=OUSTER)
    np.testing.assert_array_equal(r.labels, api.segment(sim.scan, sensor=OUSTER).labels)


def test_segment_passes_the_ego_box(api: LidarSegClient, sim: SimulatedScan) -> None:
    free = api.segment(sim.scan, sensor=OUSTER, ego_box="none").labels
    boxed = api.segment(sim.scan, sensor=OUSTER, ego_box="8,12,-3,3,-5,5").labels
    x = sim.scan.xyz
    inside = (x[:, 0] >= 8) & (x[:, 0] <= 12) & (np.abs(x[:, 1]) <= 3) & (np.abs(x[:, 2]) <= 5)
    assert np.count_nonzero(free[inside]) > 50 and not boxed[inside].any()
    np.testing.assert_array_equal(free[~inside], boxed[~inside])


def test_profiles_activate_and_errors(api: LidarSegClient, client: TestClient) -> None:
    assert [p["name"] for p in api.profiles()] == [OUSTER, VELODYNE]
    assert api.profile(VELODYNE)["q"]["coefficients"] == [2.0]
    assert api.activate(OUSTER, 1) == {"name": OUSTER, "active": 1, "serving": 1}
    assert api.health() == {"status": "ok"}
    assert api.ready()["ready"] is True
    with pytest.raises(LidarSegHTTPError) as info:
        api.profile("hokuyo")
    assert info.value.status == 404 and "hokuyo" in info.value.message
    with pytest.raises(LidarSegHTTPError) as info:
        api.activate(OUSTER, 0)
    assert info.value.status == 422 and "positive integer" in info.value.message
    with pytest.raises(LidarSegHTTPError) as info:
        api.segment(b"\0" * 13, sensor=OUSTER)
    assert info.value.status == 400
    anonymous = LidarSegClient(str(client.base_url), http=client)
    with pytest.raises(LidarSegHTTPError) as info:
        anonymous.activate(OUSTER, 1)
    assert info.value.status == 401


def test_a_routing_refusal_carries_its_candidates(api: LidarSegClient,
                                                 sim_unknown: SimulatedScan) -> None:
    with pytest.raises(LidarSegHTTPError) as info:
        api.segment(sim_unknown.scan)
    assert info.value.status == 422 and "no sensor profile matches" in info.value.message
    assert {c["sensor"] for c in info.value.candidates} == {OUSTER, VELODYNE}
    assert all(c["expects"] and c["mismatch"] for c in info.value.candidates)
    with pytest.raises(LidarSegHTTPError) as info:
        api.profile("hokuyo")
    assert info.value.candidates == []


def test_calibrate_modes_from_files(api: LidarSegClient, sim_fit: SimulatedScan,
                                    tmp_path: Path) -> None:
    scan_path, label_path = tmp_path / "s.bin", tmp_path / "s.label"
    scan_path.write_bytes(kitti_bytes(sim_fit.scan))
    label_path.write_bytes(sim_fit.labels.astype("<u4").tobytes())
    out = api.calibrate_modes([(scan_path, label_path)], sensor=OUSTER, activate=True)
    assert out["version"] == 2 and out["active"] is True
    assert api.segment(sim_fit.scan, sensor=OUSTER).profile_version == 2


def test_async_client_shares_the_api(client: TestClient, sim: SimulatedScan) -> None:
    app = client.app  # lifespan already ran in the TestClient context

    async def main() -> tuple[np.ndarray, list[str], int]:
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            api = AsyncLidarSegClient("http://test", token=TOKEN, http=http)
            r = await api.segment(sim.scan, sensor=OUSTER)
            names = [p["name"] for p in await api.profiles()]
            try:
                await api.profile("hokuyo")
            except LidarSegHTTPError as exc:
                return r.labels, names, exc.status
        raise AssertionError("no error raised")

    labels, names, status = asyncio.run(main())
    sync = LidarSegClient(str(client.base_url), http=client).segment(sim.scan, sensor=OUSTER)
    np.testing.assert_array_equal(labels, sync.labels)
    assert names == [OUSTER, VELODYNE] and status == 404
