"""POST /segment: content types, response representations, headers, routing and errors."""

from __future__ import annotations

import asyncio
import io
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from httpx import Response

from app.api.routes.segment import FEATURES_DTYPE, negotiate
from app.config import Settings
from app.formats import MEDIA_TYPES, encode_scan
from app.main import create_app
from app.pipeline.segmenter import SegmentResult
from app.profiles import EgoBox
from app.scan import Scan
from app.service import LidarSegService
from tests.api.helpers import OUSTER, VELODYNE, assert_error, kitti_bytes, make_settings
from tests.hostile.helpers import assert_sentence
from tests.simulator import SimulatedScan

OCTET = "application/octet-stream"


@pytest.fixture
def reference(settings: Settings) -> Iterator[LidarSegService]:
    """The same store segmented in-process: what the HTTP layer must reproduce exactly."""
    svc = LidarSegService(settings)
    svc.start()
    yield svc


def expected(svc: LidarSegService, scan: Scan, sensor: str | None = OUSTER,
             scale: float | None = None) -> SegmentResult:
    return svc.segment(scan, sensor=sensor, intensity_scale=scale)[0]


def post(client: TestClient, body: bytes, media_type: str = OCTET, *,
         accept: str | None = None, **params: object) -> Response:
    headers = {"Content-Type": media_type}
    if accept is not None:
        headers["Accept"] = accept
    return client.post("/segment", content=body, headers=headers, params=params)


def labels_of(resp: Response) -> np.ndarray:
    return np.frombuffer(resp.content, dtype="<u4")


def test_default_response_is_little_endian_uint32_labels_with_headers(
    client: TestClient, reference: LidarSegService, sim: SimulatedScan
) -> None:
    resp = post(client, kitti_bytes(sim.scan), sensor=OUSTER)
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"] == OCTET
    n = len(sim.scan)
    assert len(resp.content) == 4 * n
    labels = labels_of(resp)
    want = expected(reference, sim.scan)
    np.testing.assert_array_equal(labels, want.labels)
    # No return -> no label (SPEC: 0 where no label can be given).
    assert np.all(labels[~sim.hit] == 0)
    assert set(np.unique(labels)) <= {0, 3, 4, 17, 19, 31}
    assert (labels != 0).sum() > 0.5 * sim.hit.sum()
    h = resp.headers
    assert h["X-Sensor-Profile"] == OUSTER
    assert h["X-Profile-Version"] == "1"
    assert h["X-Intensity-Scale"] == "1"
    assert h["X-Routing"] == "explicit"
    assert h["X-Points"] == str(n)
    stages = dict(item.strip().split(";dur=") for item in h["Server-Timing"].split(","))
    assert {"decode", "normals", "alpha", "classify", "encode"} <= set(stages)
    assert all(float(v) >= 0 for v in stages.values())
    assert h["X-Request-ID"]


@pytest.mark.parametrize("media_type", sorted(MEDIA_TYPES))
def test_every_content_type_gives_identical_labels(
    client: TestClient, reference: LidarSegService, sim: SimulatedScan, media_type: str
) -> None:
    body = encode_scan(sim.scan, media_type)
    resp = post(client, body, media_type, sensor=OUSTER)
    assert resp.status_code == 200, resp.text
    np.testing.assert_array_equal(labels_of(resp), expected(reference, sim.scan).labels)
    assert resp.headers["X-Points"] == str(len(sim.scan))


def test_content_type_parameters_and_aliases_are_accepted(
    client: TestClient, sim: SimulatedScan
) -> None:
    base = labels_of(post(client, kitti_bytes(sim.scan), sensor=OUSTER))
    resp = post(client, kitti_bytes(sim.scan), "Application/Octet-Stream; charset=binary",
                sensor=OUSTER)
    np.testing.assert_array_equal(labels_of(resp), base)
    npy = encode_scan(sim.scan, "application/x-npy")
    resp = post(client, npy, "application/npy", sensor=OUSTER)
    assert resp.status_code == 200, resp.text
    np.testing.assert_array_equal(labels_of(resp), base)


def test_fields_names_other_row_layouts(client: TestClient, sim: SimulatedScan) -> None:
    scan = sim.scan
    ring = np.tile(np.arange(64, dtype=np.float32), len(scan) // 64)
    rows = np.hstack([scan.xyz, scan.intensity[:, None], ring[:, None]]).astype("<f4")
    resp = post(client, rows.tobytes(), sensor=OUSTER, fields="x,y,z,intensity,ring")
    assert resp.status_code == 200, resp.text
    base = labels_of(post(client, kitti_bytes(scan), sensor=OUSTER))
    np.testing.assert_array_equal(labels_of(resp), base)


def test_json_response(client: TestClient, reference: LidarSegService, sim: SimulatedScan) -> None:
    resp = post(client, kitti_bytes(sim.scan), accept="application/json", sensor=OUSTER)
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"] == "application/json"
    doc = resp.json()
    assert set(doc) == {"labels", "sensor", "profile_version", "counts", "timing_ms",
                        "intensity_scale", "routing"}
    want = expected(reference, sim.scan)
    assert doc["labels"] == want.labels.tolist()
    assert doc["sensor"] == OUSTER and doc["profile_version"] == 1
    assert doc["counts"] == want.counts
    assert sum(doc["counts"].values()) == len(sim.scan)
    assert doc["intensity_scale"] == 1.0 and doc["routing"] == "explicit"
    assert {"decode", "normals", "alpha", "classify"} <= set(doc["timing_ms"])
    assert resp.headers["X-Sensor-Profile"] == OUSTER


def test_npy_response_carries_per_point_features(
    client: TestClient, reference: LidarSegService, sim: SimulatedScan
) -> None:
    resp = post(client, kitti_bytes(sim.scan), accept="application/x-npy", sensor=OUSTER)
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"] == "application/x-npy"
    rec = np.load(io.BytesIO(resp.content), allow_pickle=False)
    assert rec.dtype == FEATURES_DTYPE and rec.shape == (len(sim.scan),)
    want = expected(reference, sim.scan)
    np.testing.assert_array_equal(rec["label"], want.labels)
    np.testing.assert_array_equal(rec["reflectivity"], want.features.reflectivity)
    np.testing.assert_array_equal(rec["alpha"], want.features.alpha)
    # NaN exactly where the pipeline did not compute a value; finite α in [0, π/2] elsewhere.
    sel = want.features.selected
    assert np.all(np.isnan(rec["alpha"][~sel])) and np.all(np.isfinite(rec["alpha"][sel]))
    assert np.all((rec["alpha"][sel] >= 0) & (rec["alpha"][sel] <= np.pi / 2 + 1e-6))
    assert np.all(rec["label"][~sel] == 0)


def test_rellis_style_intensity_is_detected_and_reported(
    client: TestClient, reference: LidarSegService, sim_rellis: SimulatedScan
) -> None:
    body = kitti_bytes(sim_rellis.scan)
    resp = post(client, body, sensor=OUSTER)
    assert resp.status_code == 200, resp.text
    assert resp.headers["X-Intensity-Scale"] == "65535"
    want = expected(reference, sim_rellis.scan)
    assert want.features.intensity_scale == 65535.0
    np.testing.assert_array_equal(labels_of(resp), want.labels)
    explicit = post(client, body, sensor=OUSTER, intensity_scale=65535)
    assert explicit.headers["X-Intensity-Scale"] == "65535"
    np.testing.assert_array_equal(labels_of(explicit), want.labels)


def test_explicit_intensity_scale_is_applied(
    client: TestClient, reference: LidarSegService, sim: SimulatedScan
) -> None:
    resp = post(client, kitti_bytes(sim.scan), sensor=OUSTER, intensity_scale=0.5)
    assert resp.status_code == 200, resp.text
    assert resp.headers["X-Intensity-Scale"] == "0.5"
    np.testing.assert_array_equal(labels_of(resp), expected(reference, sim.scan, scale=0.5).labels)


def test_ego_box_parameter_overrides_the_profile_box(
    client: TestClient, reference: LidarSegService, sim: SimulatedScan
) -> None:
    body = kitti_bytes(sim.scan)
    seg = reference.registry.get(OUSTER)
    free = seg.segment(sim.scan, ego_box=None).labels
    box = EgoBox(x=(8.0, 12.0), y=(-3.0, 3.0), z=(-5.0, 5.0))
    resp = post(client, body, sensor=OUSTER, ego_box="8,12,-3,3,-5,5")
    assert resp.status_code == 200, resp.text
    got = labels_of(resp)
    inside = box.contains(sim.scan.xyz, np.linalg.norm(sim.scan.xyz, axis=1).astype(np.float32))
    assert inside.size > 100 and np.count_nonzero(free[inside]) > 100
    assert not got[inside].any()
    np.testing.assert_array_equal(np.delete(got, inside), np.delete(free, inside))
    resp = post(client, body, sensor=OUSTER, ego_box="none")
    np.testing.assert_array_equal(labels_of(resp), free)
    resp = post(client, body, sensor=OUSTER)  # the profile's box
    np.testing.assert_array_equal(labels_of(resp), expected(reference, sim.scan).labels)


@pytest.mark.parametrize("value", ["", "1,2,3", "a,b,c,d,e,f", "2,1,0,1,0,1", "0,inf,0,1,0,1",
                                   "0,1,0,1,0,1,5", "nan,1,0,1,0,1"])
def test_invalid_ego_box_is_422_naming_the_parameter(
    client: TestClient, sim: SimulatedScan, value: str
) -> None:
    resp = post(client, kitti_bytes(sim.scan), sensor=OUSTER, ego_box=value)
    assert_error(resp, 422, contains="ego_box")


@pytest.mark.parametrize("value", ["0", "-1", "abc", "nan", "inf", ""])
def test_invalid_intensity_scale_is_422_naming_the_parameter(
    client: TestClient, sim: SimulatedScan, value: str
) -> None:
    resp = post(client, kitti_bytes(sim.scan), sensor=OUSTER, intensity_scale=value)
    assert_error(resp, 422, contains="intensity_scale")


@pytest.mark.parametrize("value", ["1e39", "1e308", "1e-39", "1e-300"])
def test_an_intensity_scale_outside_float32_is_422(
    client: TestClient, sim: SimulatedScan, value: str
) -> None:
    # float32(1e39) is inf and float32(1e-300) is 0: every intensity would become inf or 0.
    resp = post(client, kitti_bytes(sim.scan), sensor=OUSTER, intensity_scale=value)
    assert_error(resp, 422, contains="within float32's range")


@pytest.mark.parametrize("sensor", [OUSTER, None])
def test_an_intensity_scale_that_makes_every_intensity_impossible_is_422(
    client: TestClient, sim: SimulatedScan, sensor: str | None
) -> None:
    # Finite in float32, but every return would be masked as impossible and labelled 0.
    params = {"intensity_scale": "3e38"} | ({"sensor": sensor} if sensor else {})
    resp = post(client, kitti_bytes(sim.scan), **params)
    err = assert_error(resp, 422, contains="intensity_scale=3e+38 puts every intensity")
    assert "ouster-os1-64" in err


def test_routing_without_sensor(
    client: TestClient, sim: SimulatedScan, sim_velodyne: SimulatedScan
) -> None:
    resp = post(client, kitti_bytes(sim.scan))
    assert resp.status_code == 200, resp.text
    assert resp.headers["X-Sensor-Profile"] == OUSTER
    assert "organised 64x512" in resp.headers["X-Routing"]

    resp = post(client, kitti_bytes(sim_velodyne.scan))
    assert resp.status_code == 200, resp.text
    assert resp.headers["X-Sensor-Profile"] == VELODYNE
    assert "8-bit" in resp.headers["X-Routing"]
    assert resp.headers["X-Points"] == str(len(sim_velodyne.scan))
    labels = labels_of(resp)
    assert labels.shape == (len(sim_velodyne.scan),)


def test_a_scan_no_profile_matches_is_422_with_candidates(
    client: TestClient, sim_unknown: SimulatedScan
) -> None:
    """SPEC: without sensor=, a profile only when the scan's structure matches it; else 422
    ``{"error", "candidates"}``: one short sentence, the numbers in the candidates."""
    resp = post(client, kitti_bytes(sim_unknown.scan))
    msg = assert_sentence(resp, 422, contains="no sensor profile matches this scan")
    assert "unorganised" in msg and "POST /profiles" in msg and len(msg) <= 300
    candidates = {c["sensor"]: c for c in resp.json()["candidates"]}
    assert set(candidates) == {OUSTER, VELODYNE}
    assert "OS1-64, 64 beams" in candidates[OUSTER]["expects"]
    assert "Velodyne VLP-32C, 32 beams" in candidates[VELODYNE]["expects"]
    assert "expected beam elevations" in candidates[VELODYNE]["mismatch"]
    # The same scan named as either profile's: refused too, saying what was expected.
    for name, model in ((OUSTER, "OS1-64"), (VELODYNE, "Velodyne VLP-32C")):
        resp = post(client, kitti_bytes(sim_unknown.scan), sensor=name)
        assert f"expects {model}" in assert_sentence(resp, 422)
        assert [c["sensor"] for c in resp.json()["candidates"]] == [name]


def test_a_sensor_the_scan_contradicts_is_422_saying_what_was_seen_and_expected(
    client: TestClient, sim: SimulatedScan, sim_velodyne: SimulatedScan
) -> None:
    resp = post(client, kitti_bytes(sim.scan), sensor=VELODYNE)
    msg = assert_sentence(resp, 422, contains="organised 64 x 512 column-major range image")
    assert f"profile {VELODYNE!r} expects Velodyne VLP-32C, 32 beams" in msg
    assert "64 beams seen, 32 expected" in msg and "omit sensor=" in msg
    (cand,) = resp.json()["candidates"]
    assert cand["sensor"] == VELODYNE and "64 beams seen, 32 expected" in cand["mismatch"]
    resp = post(client, kitti_bytes(sim_velodyne.scan), sensor=OUSTER)
    msg = assert_sentence(resp, 422, contains=f"profile {OUSTER!r} expects OS1-64, 64 beams")
    assert resp.json()["candidates"][0]["sensor"] == OUSTER
    # Each scan is served by its own sensor's profile.
    assert post(client, kitti_bytes(sim.scan), sensor=OUSTER).status_code == 200
    assert post(client, kitti_bytes(sim_velodyne.scan), sensor=VELODYNE).status_code == 200


def test_accept_negotiation() -> None:
    assert negotiate(None) == OCTET
    assert negotiate("*/*") == OCTET
    assert negotiate("application/json") == "application/json"
    assert negotiate("text/html, application/json;q=0.9") == "application/json"
    assert negotiate("application/json;q=0.2, application/x-npy") == "application/x-npy"
    assert negotiate("application/json;q=0") == OCTET
    assert negotiate("text/html") == OCTET  # nothing we produce: the default, not a 406


# ------------------------------------------------------------------ errors
def test_missing_or_unknown_content_type_is_415_listing_the_supported(
    client: TestClient, sim: SimulatedScan
) -> None:
    resp = client.post("/segment", content=kitti_bytes(sim.scan))
    msg = assert_error(resp, 415)
    for mt in MEDIA_TYPES:
        assert mt in msg
    msg = assert_error(post(client, b"x,y,z", "text/csv"), 415, contains="text/csv")
    assert "application/x-ply" in msg


@pytest.mark.parametrize(
    ("body", "media_type"),
    [
        (b"", OCTET),
        (b"\x00" * 13, OCTET),
        (b"not an npy file at all", "application/x-npy"),
        (b"ply\nformat nonsense\n", "application/x-ply"),
        (b"# .PCD v0.7\nFIELDS x y\n", "application/x-pcd"),
    ],
)
def test_malformed_bodies_are_400(client: TestClient, body: bytes, media_type: str) -> None:
    assert_error(post(client, body, media_type, sensor=OUSTER), 400)


def test_unknown_sensor_is_404(client: TestClient, sim: SimulatedScan) -> None:
    assert_error(post(client, kitti_bytes(sim.scan), sensor="hokuyo-utm"), 404,
                 contains="hokuyo-utm")
    assert_error(post(client, kitti_bytes(sim.scan), sensor="../ouster-os1-64"), 404)


def test_bad_fields_are_422(client: TestClient, sim: SimulatedScan) -> None:
    assert_error(post(client, kitti_bytes(sim.scan), sensor=OUSTER, fields="x,y,z"), 422,
                 contains="intensity")
    assert_error(post(client, kitti_bytes(sim.scan), sensor=OUSTER, fields="x,y,z,intensity,zz"),
                 422, contains="zz")


def test_too_many_points_is_413(store_dir: Path, sim: SimulatedScan) -> None:
    settings = make_settings(store_dir, max_points=1000)
    with TestClient(create_app(settings)) as c:
        assert_error(post(c, kitti_bytes(sim.scan), sensor=OUSTER), 413, contains="1000")


def test_segment_before_startup_is_503(settings: Settings, sim: SimulatedScan) -> None:
    c = TestClient(create_app(settings))  # lifespan not run: nothing loaded
    assert_error(post(c, kitti_bytes(sim.scan), sensor=OUSTER), 503)


def test_a_body_that_stops_arriving_is_408_and_frees_its_place(store_dir: Path,
                                                               sim: SimulatedScan) -> None:
    app = create_app(make_settings(store_dir, body_timeout_s=0.3))
    body = kitti_bytes(sim.scan)

    async def stalled() -> AsyncIterator[bytes]:
        yield body[:4096]
        await asyncio.sleep(30)

    async def run() -> tuple[Response, Response]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as c:
                headers = {"Content-Type": "application/octet-stream"}
                slow = await c.post("/segment", params={"sensor": OUSTER}, content=stalled(),
                                    headers=headers)
                assert app.state.admission.pending == 0  # its ticket was given up
                whole = await c.post("/segment", params={"sensor": OUSTER}, content=body,
                                     headers=headers)
                return slow, whole

    slow, whole = asyncio.run(run())
    assert_error(slow, 408, contains="LIDARSEG_BODY_TIMEOUT_S")
    assert whole.status_code == 200
