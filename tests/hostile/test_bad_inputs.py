"""The bad-input matrix (issue 6, item 1) against the real app on the fixture store.

Every refusal is checked for the right 4xx, one actionable sentence (no traceback, no path, no
second sentence), a healthy server afterwards and a byte-identical model store. Extreme values
inside a well-formed scan (NaN, inf, 1e30, negative intensity) are *data*: 200, those points
labelled 0, every other point labelled exactly as in the same scan with those points removed
(turned into no-returns).

Cases already covered in ``tests/api`` (not repeated here; the last test of this module sends a
quick replay of them at the shared app and checks it is still healthy and the store intact):

======================================================  =========================================
case                                                    where
======================================================  =========================================
empty body, 13 bytes, garbage npy/ply/pcd               test_segment.test_malformed_bodies_are_400
missing / unknown content type                          test_segment.test_missing_or_unknown_...
invalid intensity_scale 0, -1, abc, nan, inf, ""        test_segment.test_invalid_intensity_...
unknown sensor, ``../ouster-os1-64``                    test_segment.test_unknown_sensor_is_404
``fields=x,y,z`` and an unknown name                    test_segment.test_bad_fields_are_422
more points than max_points                             test_segment.test_too_many_points_is_413
body over the limit (declared and chunked)              test_limits (+ the read-count proof here)
names with ``../``, ``%2F``, ``%00``; bad versions      test_profiles.test_traversal_names_..., ...
multipart: missing parts, unexpected parts, no form,    test_calibrate.test_incomplete_pairs_...,
label count mismatch, part over the limit, garbage      ..._label_count_mismatch_is_422, ...
======================================================  =========================================
"""

from __future__ import annotations

import asyncio
import io
import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.types import Message

from app.formats import encode_scan
from app.main import create_app
from app.scan import Scan
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, kitti_bytes, make_settings
from tests.hostile.helpers import (
    OCTET,
    assert_healthy,
    assert_sentence,
    assert_store_intact,
    labels_of,
    rows,
    store_digest,
)
from tests.simulator import SimulatedScan

ADMIN = {"Authorization": f"Bearer {TOKEN}"}


def post_scan(client: TestClient, body: bytes, media_type: str | None = OCTET,
              **params: object) -> object:
    headers = {"Content-Type": media_type} if media_type is not None else {}
    return client.post("/segment", content=body, headers=headers, params=params)


def refused(client: TestClient, store: Path, digest: str, resp: object, status: int,
            contains: str | None = None) -> str:
    """The refusal is right, and the server and the store are unharmed by it."""
    msg = assert_sentence(resp, status, contains=contains)  # type: ignore[arg-type]
    assert_healthy(client)
    assert_store_intact(store, digest)
    return msg


# ------------------------------------------------------------------ file builders
def npy_file(header: str, data: bytes) -> bytes:
    """An NPY 1.0 file with a literal header dict (which may lie) followed by ``data``."""
    h = header.encode("latin-1")
    pad = (64 - (10 + len(h) + 1) % 64) % 64
    h = h + b" " * pad + b"\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h + data


def ply_file(props: list[str], count: str, data: bytes,
             fmt: str = "binary_little_endian") -> bytes:
    head = f"ply\nformat {fmt} 1.0\nelement vertex {count}\n"
    head += "".join(f"property {p}\n" for p in props) + "end_header\n"
    return head.encode() + data


def pcd_file(data: bytes, *, fields: str = "x y z intensity", size: str = "4 4 4 4",
             type_: str = "F F F F", count: str = "1 1 1 1", width: str = "10",
             height: str = "1", points: str = "10", encoding: str = "binary") -> bytes:
    head = (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\n"
            f"COUNT {count}\nWIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\n"
            f"POINTS {points}\nDATA {encoding}\n")
    return head.encode() + data


TEN = rows(np.tile(np.array([[10.0, 1.0, -1.0]], np.float32), (10, 1)),
           np.full(10, 100.0, np.float32))
TEN_BYTES = TEN.tobytes()
XYZI = ["float x", "float y", "float z", "float intensity"]
F4 = "{'descr': '<f4', 'fortran_order': False, 'shape': %s, }"

#: (id, body, media type, status, a word the message must contain).
LYING_FILES: list[tuple[str, bytes, str, int, str]] = [
    ("npy-count-larger-than-data", npy_file(F4 % "(1000000000, 4)", TEN_BYTES),
     "application/x-npy", 400, "claims"),
    ("npy-negative-dimension", npy_file(F4 % "(-10, 4)", TEN_BYTES), "application/x-npy", 400,
     "negative"),
    ("npy-object-dtype", npy_file("{'descr': '|O', 'fortran_order': False, 'shape': (10,), }",
                                  b"\0" * 80), "application/x-npy", 400, "pickle"),
    ("npy-unknown-dtype", npy_file("{'descr': '<q9', 'fortran_order': False, 'shape': (10, 4), }",
                                   TEN_BYTES), "application/x-npy", 400, "npy"),
    ("npy-complex-dtype", npy_file("{'descr': '<c8', 'fortran_order': False, 'shape': (10, 2), }",
                                   TEN_BYTES), "application/x-npy", 400, "npy"),
    ("npy-three-columns", npy_file(F4 % "(10, 3)", TEN_BYTES[:120]), "application/x-npy", 400,
     "columns"),
    ("npy-header-longer-than-body", b"\x93NUMPY\x01\x00\xff\xff{'descr'", "application/x-npy",
     400, "npy"),
    ("npy-version-9", b"\x93NUMPY\x09\x00" + TEN_BYTES, "application/x-npy", 400, "version"),
    ("ply-count-larger-than-data", ply_file(XYZI, "1000000", TEN_BYTES), "application/x-ply",
     400, "claims"),
    ("ply-count-huge", ply_file(XYZI, "99999999999999999999", TEN_BYTES), "application/x-ply",
     400, "ply"),
    ("ply-negative-count", ply_file(XYZI, "-5", TEN_BYTES), "application/x-ply", 400,
     "negative"),
    ("ply-unknown-property-type", ply_file(["float128 x", *XYZI[1:]], "10", TEN_BYTES),
     "application/x-ply", 400, "header"),
    ("ply-no-intensity", ply_file(XYZI[:3], "10", TEN_BYTES[:120]), "application/x-ply", 400,
     "intensity"),
    ("ply-list-property", ply_file([*XYZI, "list uchar int idx"], "10", TEN_BYTES),
     "application/x-ply", 400, "list"),
    ("ply-no-end-header", b"ply\nformat ascii 1.0\nelement vertex 1\n" + b"comment x\n" * 8000,
     "application/x-ply", 400, "end_header"),
    ("ply-ascii-short", ply_file(XYZI, "10", b"1 2 3 4\n", fmt="ascii"), "application/x-ply",
     400, "claims"),
    ("ply-ascii-words", ply_file(XYZI, "1", b"a b c d\n", fmt="ascii"), "application/x-ply",
     400, "malformed"),
    ("pcd-points-larger-than-data", pcd_file(TEN_BYTES, width="100000", points="100000"),
     "application/x-pcd", 400, "claims"),
    ("pcd-negative-width", pcd_file(TEN_BYTES, width="-10", points="-10"), "application/x-pcd",
     400, "pcd"),
    ("pcd-unknown-type", pcd_file(TEN_BYTES, type_="F F F X"), "application/x-pcd", 400, "pcd"),
    ("pcd-unsupported-size", pcd_file(TEN_BYTES, size="4 4 4 3"), "application/x-pcd", 400,
     "size"),
    ("pcd-width-height-mismatch", pcd_file(TEN_BYTES, width="7", height="3"),
     "application/x-pcd", 400, "inconsistent"),
    ("pcd-compressed-bomb",
     pcd_file(struct.pack("<II", 16, 160) + b"\0" * 16, encoding="binary_compressed"),
     "application/x-pcd", 400, "pcd"),
    ("pcd-compressed-claims-more",
     pcd_file(struct.pack("<II", 10**6, 160) + b"\0" * 16, encoding="binary_compressed"),
     "application/x-pcd", 400, "truncated"),
    ("pcd-huge-count", pcd_file(TEN_BYTES, count="1 1 1 100000"), "application/x-pcd", 400,
     "pcd"),
    ("pcd-unknown-encoding", pcd_file(TEN_BYTES, encoding="zip"), "application/x-pcd", 400,
     "pcd"),
    ("pcd-no-intensity", pcd_file(TEN_BYTES[:120], fields="x y z", size="4 4 4", type_="F F F",
                                  count="1 1 1"), "application/x-pcd", 400, "intensity"),
    ("kitti-sent-as-ply", TEN_BYTES, "application/x-ply", 400, "ply"),
    ("kitti-sent-as-pcd", TEN_BYTES, "application/x-pcd", 400, "pcd"),
]


@pytest.mark.parametrize(("body", "media_type", "status", "word"),
                         [case[1:] for case in LYING_FILES], ids=[c[0] for c in LYING_FILES])
def test_lying_headers_and_mislabelled_files(
    module_client: TestClient, module_store: Path, digest: str, body: bytes, media_type: str,
    status: int, word: str,
) -> None:
    resp = post_scan(module_client, body, media_type, sensor=OUSTER)
    refused(module_client, module_store, digest, resp, status, contains=word)


def test_one_byte_and_truncated_last_row(
    module_client: TestClient, module_store: Path, digest: str, sim: SimulatedScan
) -> None:
    msg = refused(module_client, module_store, digest, post_scan(module_client, b"\x00"), 400,
                  contains="truncated")
    assert "1 bytes" in msg
    body = kitti_bytes(sim.scan)[:-3]
    msg = refused(module_client, module_store, digest,
                  post_scan(module_client, body, sensor=OUSTER), 400, contains="truncated")
    assert "13 bytes left over" in msg
    # The same with a 5-column layout: 16-byte rows are not 20-byte rows.
    resp = post_scan(module_client, kitti_bytes(sim.scan)[:16 * 5], sensor=OUSTER,
                     fields="x,y,z,intensity,ring")
    assert resp.status_code == 200  # 80 bytes are exactly four 20-byte rows: data
    resp = post_scan(module_client, kitti_bytes(sim.scan)[:16 * 4], sensor=OUSTER,
                     fields="x,y,z,intensity,ring")
    refused(module_client, module_store, digest, resp, 400, contains="20-byte rows")


@pytest.mark.parametrize(
    ("fields", "word"),
    [
        ("x,y,z,_", "intensity"),
        ("x,y,intensity,_", "z"),
        ("x,y,z,intensity,x", "more than once"),
        ("", "empty"),
        (",,,", "empty"),
        ("x,y,z,intensity,colour", "colour"),
        ("x,y,z,intensity," + "q" * 3000, "unknown field"),
        ("x;y;z;intensity", "unknown field"),
    ],
)
def test_bad_fields(module_client: TestClient, module_store: Path, digest: str,
                    sim: SimulatedScan, fields: str, word: str) -> None:
    resp = post_scan(module_client, kitti_bytes(sim.scan), sensor=OUSTER, fields=fields)
    refused(module_client, module_store, digest, resp, 422, contains=word)


def test_fields_that_do_not_fit_an_npy_array(
    module_client: TestClient, module_store: Path, digest: str, sim: SimulatedScan
) -> None:
    buf = io.BytesIO()
    np.save(buf, rows(sim.scan.xyz, sim.scan.intensity))
    resp = post_scan(module_client, buf.getvalue(), "application/x-npy", sensor=OUSTER,
                     fields="x,y,z,intensity,ring")
    refused(module_client, module_store, digest, resp, 422, contains="columns")


@pytest.mark.parametrize("value", ["1e400", "-inf", "1e-400", "-0", "0x10", "1,5", "true", "[1]"])
def test_more_invalid_intensity_scales(module_client: TestClient, module_store: Path,
                                       digest: str, sim: SimulatedScan, value: str) -> None:
    resp = post_scan(module_client, kitti_bytes(sim.scan), sensor=OUSTER, intensity_scale=value)
    refused(module_client, module_store, digest, resp, 422, contains="intensity_scale")


@pytest.mark.parametrize(
    "raw_sensor",
    ["..%2F..%2Fetc%2Fpasswd", "%2E%2E", "ouster-os1-64%2F..%2Fvelodyne-vlp32c", "ouster%00",
     "%2Fetc%2Fpasswd", "OUSTER-OS1-64", "ouster-os1-64%20", "x" * 3000, "", "ACTIVE", "1"],
)
def test_hostile_sensor_names(module_client: TestClient, module_store: Path, digest: str,
                              sim: SimulatedScan, raw_sensor: str) -> None:
    # A pre-encoded URL, so the query reaches the server byte for byte.
    url = f"{module_client.base_url}/segment?sensor={raw_sensor}"
    resp = module_client.post(url, content=kitti_bytes(sim.scan), headers={"Content-Type": OCTET})
    refused(module_client, module_store, digest, resp, 404, contains="profile")


@pytest.mark.parametrize(
    ("path", "status"),
    [
        (f"/profiles/{OUSTER}/versions/..%2F..%2Fetc%2Fpasswd/report", 404),
        (f"/profiles/{OUSTER}/versions/%2E%2E/report", 422),
        (f"/profiles/{OUSTER}/versions/1%2F..%2F1/report", 404),
        (f"/profiles/{OUSTER}/versions/9999999999/report", 422),
        (f"/profiles/{OUSTER}/versions/%EF%BC%91/report", 422),  # a full-width digit one
        (f"/profiles/{OUSTER}/versions/-1/report", 422),
        (f"/profiles/{OUSTER}/versions/1.0/report", 422),
        ("/profiles/..%2F" + OUSTER, 404),
        ("/profiles/%2E%2E%2F%2E%2E%2Fapp", 404),
    ],
)
def test_hostile_report_paths(module_client: TestClient, module_store: Path, digest: str,
                              path: str, status: int) -> None:
    resp = module_client.get(f"{module_client.base_url}{path}")
    refused(module_client, module_store, digest, resp, status)


def test_hostile_activation_versions(module_client: TestClient, module_store: Path,
                                     digest: str) -> None:
    for version, status in (("..%2F..%2F1", 422), ("%2E%2E", 422), ("1%00", 422),
                            ("999999999", 404), ("9" * 10, 422), ("1;2", 422)):
        resp = module_client.post(
            f"{module_client.base_url}/profiles/{OUSTER}/activate?version={version}",
            headers=ADMIN)
        refused(module_client, module_store, digest, resp, status, contains="version")


@pytest.mark.parametrize(
    ("content_type", "body"),
    [("application/json", b'{"points": [[1, 2, 3, 4]]}'), ("multipart/form-data; boundary=x",
      b"--x--\r\n"), ("text/plain", b"1 2 3 4"), ("application/x-www-form-urlencoded", b"a=1"),
     ("application/octet-stream-but-not", b"\0" * 16), ("image/png", b"\x89PNG\r\n")],
)
def test_wrong_content_types_are_415(module_client: TestClient, module_store: Path, digest: str,
                                     content_type: str, body: bytes) -> None:
    resp = post_scan(module_client, body, content_type, sensor=OUSTER)
    msg = refused(module_client, module_store, digest, resp, 415, contains="application/x-ply")
    assert content_type.split(";")[0] in msg


# ------------------------------------------------------------------ extreme values are data
def segment_rows(client: TestClient, data: np.ndarray, sensor: str | None = OUSTER
                 ) -> tuple[np.ndarray, dict[str, str]]:
    params = {"sensor": sensor} if sensor else {}
    resp = post_scan(client, data.tobytes(), **params)
    return labels_of(resp), dict(resp.headers)


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf, 1e30, -1e30])
@pytest.mark.parametrize("column", ["x", "y", "z", "intensity"])
@pytest.mark.parametrize("units", ["raw", "rellis"])
def test_non_finite_and_huge_values_are_data(
    module_client: TestClient, module_store: Path, digest: str, sim: SimulatedScan,
    sim_rellis: SimulatedScan, value: float, column: str, units: str,
) -> None:
    s = sim if units == "raw" else sim_rellis
    clean = rows(s.scan.xyz, s.scan.intensity)
    poisoned_idx = np.flatnonzero(s.hit)[::37]  # ~2.7 % of the returns, spread over the scan
    poisoned = clean.copy()
    poisoned[poisoned_idx, "xyzi".index(column[0])] = np.float32(value)
    # The same scan with those points turned into no-returns: the exact expectation.
    removed = clean.copy()
    removed[poisoned_idx] = 0.0

    got, headers = segment_rows(module_client, poisoned)
    want, _ = segment_rows(module_client, removed)
    base, base_headers = segment_rows(module_client, clean)
    assert got.shape == (len(s.scan),)
    assert np.all(got[poisoned_idx] == 0), "extreme values must get label 0"
    np.testing.assert_array_equal(got, want)
    # The rest is labelled normally: only the neighbours of the removed points may differ from
    # the clean scan (their normals lose a neighbour), and the intensity scale is unchanged.
    assert headers["x-intensity-scale"] == base_headers["x-intensity-scale"]
    assert headers["x-intensity-scale"] == ("1" if units == "raw" else "65535")
    others = np.setdiff1d(np.arange(len(s.scan)), poisoned_idx)
    assert np.mean(got[others] == base[others]) > 0.99
    # Omitting the sensor: still routed to the organised Ouster profile, same labels.
    routed, routed_headers = segment_rows(module_client, poisoned, sensor=None)
    assert routed_headers["x-sensor-profile"] == OUSTER
    np.testing.assert_array_equal(routed, got)
    assert_store_intact(module_store, digest)


@pytest.mark.parametrize("value", [-1.0, -0.5, -65535.0, -1e-6])
def test_negative_intensity_is_data(module_client: TestClient, sim_rellis: SimulatedScan,
                                    value: float) -> None:
    """One negative value must not make a RELLIS-style scan look un-normalised (it did)."""
    s = sim_rellis
    clean = rows(s.scan.xyz, s.scan.intensity)
    idx = np.flatnonzero(s.hit)[:5]
    poisoned = clean.copy()
    poisoned[idx, 3] = value
    removed = clean.copy()
    removed[idx] = 0.0
    got, headers = segment_rows(module_client, poisoned)
    assert headers["x-intensity-scale"] == "65535"
    assert np.all(got[idx] == 0)
    np.testing.assert_array_equal(got, segment_rows(module_client, removed)[0])


def test_extreme_intensities_do_not_sway_routing_of_a_velodyne_scan(
    module_client: TestClient, sim_velodyne: SimulatedScan
) -> None:
    s = sim_velodyne
    clean = rows(s.scan.xyz, s.scan.intensity)
    idx = np.arange(0, len(s.scan), 97)
    poisoned = clean.copy()
    poisoned[idx[::2], 3] = 1e30
    poisoned[idx[1::2], 3] = -3.0
    removed = clean.copy()
    removed[idx] = 0.0
    got, headers = segment_rows(module_client, poisoned, sensor=None)
    assert headers["x-sensor-profile"] == VELODYNE
    assert np.all(got[idx] == 0)
    np.testing.assert_array_equal(got, segment_rows(module_client, removed, sensor=VELODYNE)[0])


@pytest.mark.parametrize("value", [1e6, -5.0, np.nan])
def test_a_velodyne_scan_without_one_usable_intensity_is_still_routed_by_its_beams(
    module_client: TestClient, sim_velodyne: SimulatedScan, value: float
) -> None:
    """Every intensity impossible: every label 0, but the answer names the scan's own sensor
    (its beam layout) and says why, rather than the first reference profile."""
    data = rows(sim_velodyne.scan.xyz, np.full(len(sim_velodyne.scan), value, np.float32))
    resp = module_client.post("/segment", content=data.tobytes(),
                              headers={"Content-Type": OCTET, "Accept": "application/json"})
    assert resp.status_code == 200, resp.text
    body = resp.json()
    assert body["sensor"] == VELODYNE
    assert body["routing"].startswith("no usable intensity")
    assert set(body["counts"]) == {"unlabelled"}


@pytest.mark.parametrize("sensor", [OUSTER, VELODYNE, None])
def test_degenerate_scans_are_labelled_zero(module_client: TestClient, sensor: str | None) -> None:
    cases = {
        "all zero": np.zeros((4096, 4), "<f4"),
        "all nan": np.full((64 * 512, 4), np.nan, "<f4"),
        "all 1e30": np.full((1000, 4), 1e30, "<f4"),
        "one point": rows(np.array([[12.0, 3.0, -1.5]], np.float32), np.array([300], np.float32)),
        "one no-return": np.zeros((1, 4), "<f4"),
        "two identical": rows(np.full((2, 3), 10.0, np.float32), np.full(2, 50.0, np.float32)),
    }
    for name, data in cases.items():
        labels, headers = segment_rows(module_client, data, sensor=sensor)
        assert labels.shape == (data.shape[0],), name
        assert np.all(labels == 0), name
        assert headers["x-points"] == str(data.shape[0])
    assert_healthy(module_client)


@pytest.mark.parametrize("media_type", ["application/x-npy", "application/x-ply",
                                        "application/x-pcd"])
def test_one_point_in_every_format(module_client: TestClient, media_type: str) -> None:
    one = Scan(np.array([[12.0, 3.0, -1.5]], np.float32), np.array([300.0], np.float32))
    resp = post_scan(module_client, encode_scan(one, media_type), media_type, sensor=OUSTER)
    assert labels_of(resp).tolist() == [0]


# ------------------------------------------------------------------ size limits
def test_too_many_points_in_every_format(store_template: Path, tmp_path: Path,
                                         sim: SimulatedScan) -> None:
    """Over max_points: 413 from the header alone, whatever the format (KITTI in tests/api)."""
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    before = store_digest(store)
    with TestClient(create_app(make_settings(store, max_points=1000))) as c:
        for media_type in ("application/x-npy", "application/x-ply", "application/x-pcd"):
            resp = post_scan(c, encode_scan(sim.scan, media_type), media_type, sensor=OUSTER)
            msg = refused(c, store, before, resp, 413, contains="1000")
            assert str(len(sim.scan)) in msg
        # A lying header claiming more points than the limit is refused as a lie (400) when
        # the data is short, and as too large (413) only when the data is really there.
        lie = ply_file(XYZI, "5000", TEN_BYTES)
        refused(c, store, before, post_scan(c, lie, "application/x-ply", sensor=OUSTER), 400,
                contains="claims")


def _drive(app: object, headers: list[tuple[bytes, bytes]], chunks: list[bytes]
           ) -> tuple[int, dict[str, object], int]:
    """Send one POST /segment through the whole ASGI app, counting the body bytes it pulls.

    Returns (status, JSON body, body bytes the app consumed through ``receive``).
    """
    consumed = 0
    sent: list[Message] = []
    chunk_iter = iter(chunks)

    async def receive() -> Message:
        nonlocal consumed
        try:
            chunk = next(chunk_iter)
        except StopIteration:
            return {"type": "http.request", "body": b"", "more_body": False}
        consumed += len(chunk)
        return {"type": "http.request", "body": chunk, "more_body": True}

    async def send(message: Message) -> None:
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
        "scheme": "http", "path": "/segment", "raw_path": b"/segment",
        "query_string": f"sensor={OUSTER}".encode(), "root_path": "",
        "headers": [(b"host", b"test"), (b"content-type", OCTET.encode()), *headers],
        "client": ("127.0.0.1", 1), "server": ("test", 80),
    }
    asyncio.run(app(scope, receive, send))  # type: ignore[operator]
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    status = int(start["status"])
    return status, (json.loads(body) if status != 200 else {}), consumed


def test_body_over_the_limit_is_refused_before_it_is_read(store_template: Path,
                                                          tmp_path: Path) -> None:
    """413 while the body streams in: the app pulls at most one chunk past the limit.

    The body is a 64 MiB stream of 64 KiB chunks against a 1 MiB limit; ``receive`` counts
    what the app really consumed (TestClient would buffer the whole body first, so the ASGI
    app is driven directly, lifespan started by a TestClient around it).
    """
    store = Path(shutil.copytree(store_template, tmp_path / "store"))
    before = store_digest(store)
    limit, chunk, total = 1 << 20, 64 << 10, 64 << 20
    app = create_app(make_settings(store, max_body_bytes=limit))
    with TestClient(app) as c:
        chunks = [b"\0" * chunk] * (total // chunk)
        # Chunked (no Content-Length): cut as soon as the count passes the limit.
        status, body, consumed = _drive(app, [], chunks)
        assert status == 413 and "limit" in str(body["error"])
        assert limit < consumed <= limit + chunk, consumed
        # Declared Content-Length over the limit: refused before a single byte is read.
        status, body, consumed = _drive(app, [(b"content-length", str(total).encode())], chunks)
        assert status == 413 and consumed == 0
        # Just under the limit: read whole and decoded (zero rows are no-returns, label 0).
        status, _, consumed = _drive(app, [], [b"\0" * chunk] * (limit // chunk))
        assert status == 200 and consumed == limit
        assert_healthy(c)
    assert_store_intact(store, before)


# ------------------------------------------------------------------ multipart uploads
def _pair(scan_body: bytes, label_body: bytes, scan_name: str = "s.bin"
          ) -> list[tuple[str, tuple[str, bytes, str]]]:
    return [("scan", (scan_name, scan_body, OCTET)), ("labels", ("l.label", label_body, OCTET))]


def _labels(values: np.ndarray) -> bytes:
    return values.astype("<u4").tobytes()


def test_labels_with_no_fitted_class(module_client: TestClient, module_store: Path, digest: str,
                                     sim_fit: SimulatedScan) -> None:
    scan = kitti_bytes(sim_fit.scan)
    lab = sim_fit.labels.astype(np.uint32)
    person = np.flatnonzero(lab == 17)
    few_persons = lab.copy()
    few_persons[person[3:]] = 0
    cases = {
        "all void": (np.zeros_like(lab), "grass"),
        "only grass": (np.where(lab == 3, 3, 0), "tree"),
        "three persons": (few_persons, "person"),
        "ids outside the paper's classes": (np.full_like(lab, 23), "grass"),
        "labels only on no-return points": (np.where(sim_fit.hit, 0, 3), "grass"),
    }
    for name, (values, word) in cases.items():
        for activate in ("false", "true"):
            resp = module_client.post("/calibrate/modes",
                                      params={"sensor": OUSTER, "activate": activate},
                                      files=_pair(scan, _labels(values)), headers=ADMIN)
            msg = refused(module_client, module_store, digest, resp, 422, contains=word)
            assert "needed" in msg, name
    # ids RELLIS-3D does not define (e.g. a SemanticKITTI file): refused, naming them
    resp = module_client.post("/calibrate/modes", params={"sensor": OUSTER},
                              files=_pair(scan, _labels(np.full_like(lab, 99))), headers=ADMIN)
    refused(module_client, module_store, digest, resp, 422, contains="not RELLIS-3D ids")


def test_malformed_parts(module_client: TestClient, module_store: Path, digest: str,
                         sim_fit: SimulatedScan) -> None:
    scan = kitti_bytes(sim_fit.scan)
    lab = _labels(sim_fit.labels)
    cases = [
        (_pair(scan, b""), 400, "label body is empty"),
        (_pair(scan, lab + b"\0"), 400, "multiple of 4"),
        (_pair(b"", lab), 400, "empty"),
        (_pair(ply_file(XYZI, "1000000", TEN_BYTES), lab, "s.ply"), 400, "claims"),
        (_pair(scan, lab[:-4]), 422, "labels for a scan of"),
    ]
    for files, status, word in cases:
        resp = module_client.post("/calibrate/modes", params={"sensor": OUSTER}, files=files,
                                  headers=ADMIN)
        msg = refused(module_client, module_store, digest, resp, status, contains=word)
        if status == 400:
            assert "set 1" in msg


def test_malformed_q_uploads(module_client: TestClient, module_store: Path, digest: str,
                             sim_fit: SimulatedScan, sim_velodyne: SimulatedScan) -> None:
    os_scan, os_lab = kitti_bytes(sim_fit.scan), _labels(sim_fit.labels)
    vel_scan, vel_lab = kitti_bytes(sim_velodyne.scan), _labels(sim_velodyne.labels)

    def q(ol: bytes, vl: bytes) -> list[tuple[str, tuple[str, bytes, str]]]:
        return [("ouster_scan", ("o.bin", os_scan, OCTET)),
                ("ouster_labels", ("o.label", ol, OCTET)),
                ("velodyne_scan", ("v.bin", vel_scan, OCTET)),
                ("velodyne_labels", ("v.label", vl, OCTET))]

    zeros_o = _labels(np.zeros(len(sim_fit.scan)))
    zeros_v = _labels(np.zeros(len(sim_velodyne.scan)))
    for files, status in ((q(os_lab, vel_lab[:-8]), 422), (q(zeros_o, zeros_v), 422),
                          (q(os_lab, b"\1\2\3"), 400)):
        resp = module_client.post("/calibrate/q", params={"sensor": VELODYNE}, files=files,
                                  headers=ADMIN)
        refused(module_client, module_store, digest, resp, status)


def test_too_many_parts_and_fields(module_client: TestClient, module_store: Path,
                                   digest: str) -> None:
    many_files = [("scan", (f"s{i}.bin", b"\0" * 16, OCTET)) for i in range(300)]
    resp = module_client.post("/calibrate/modes", params={"sensor": OUSTER}, files=many_files,
                              headers=ADMIN)
    refused(module_client, module_store, digest, resp, 400, contains="files")
    resp = module_client.post("/calibrate/modes", params={"sensor": OUSTER},
                              data={f"f{i}": "x" for i in range(40)},
                              files=_pair(b"\0" * 16, b"\0" * 4), headers=ADMIN)
    refused(module_client, module_store, digest, resp, 400, contains="fields")


def test_hand_made_hostile_multipart(module_client: TestClient, module_store: Path,
                                     digest: str) -> None:
    def raw(body: bytes, boundary: str = "b0und") -> object:
        return module_client.post(
            "/calibrate/modes", params={"sensor": OUSTER}, content=body,
            headers={**ADMIN, "Content-Type": f"multipart/form-data; boundary={boundary}"})

    no_name = (b"--b0und\r\nContent-Disposition: form-data; filename=\"a.bin\"\r\n\r\n"
               + b"\0" * 16 + b"\r\n--b0und--\r\n")
    refused(module_client, module_store, digest, raw(no_name), 400, contains="name")
    unterminated = b"--b0und\r\nContent-Disposition: form-data; name=\"scan\"; filename=\"a\"\r\n"
    refused(module_client, module_store, digest, raw(unterminated), 400,
            contains="closing boundary")
    cut = (b"--b0und\r\nContent-Disposition: form-data; name=\"scan\"; filename=\"a.bin\"\r\n\r\n"
           + b"\0" * 16 + b"\r\n--b0und\r\nContent-Disposition: form-data; name=\"labels\"; "
           + b"filename=\"a.label\"\r\n\r\n" + b"\0" * 4)  # cut short inside the labels
    refused(module_client, module_store, digest, raw(cut), 400, contains="cut short")
    refused(module_client, module_store, digest, raw(b"\xff" * 1000), 400, contains="multipart")
    refused(module_client, module_store, digest, raw(b"--x--", boundary=""), 400,
            contains="multipart")


# ------------------------------------------------------------------ the replay
def test_replay_of_the_tests_api_cases_leaves_the_shared_app_unharmed(
    module_client: TestClient, module_store: Path, digest: str, sim: SimulatedScan
) -> None:
    """The tests/api cases of the table above, once more at this module's app, for the
    aftermath only: statuses are asserted there; here the server and the store must be intact.
    """
    body = kitti_bytes(sim.scan)
    requests = [
        ("POST", "/segment", {"sensor": OUSTER}, b"", OCTET),
        ("POST", "/segment", {"sensor": OUSTER}, b"\0" * 13, OCTET),
        ("POST", "/segment", {}, body, None),
        ("POST", "/segment", {"sensor": OUSTER, "intensity_scale": "nan"}, body, OCTET),
        ("POST", "/segment", {"sensor": "../ouster-os1-64"}, body, OCTET),
        ("POST", "/segment", {"sensor": OUSTER, "fields": "x,y,z"}, body, OCTET),
        ("GET", "/profiles/..%2F..%2Fetc", {}, b"", None),
        ("POST", f"/profiles/{OUSTER}/activate", {"version": "1.5"}, b"", None),
        ("POST", "/calibrate/modes", {"sensor": OUSTER}, b"garbage", "multipart/form-data"),
    ]
    for method, path, params, content, ctype in requests:
        headers = {**ADMIN, **({"Content-Type": ctype} if ctype else {})}
        resp = module_client.request(method, f"{module_client.base_url}{path}", params=params,
                                     content=content, headers=headers)
        assert 400 <= resp.status_code < 500, (path, resp.text)
        assert_sentence(resp, resp.status_code)
    assert_healthy(module_client)
    assert_store_intact(module_store, digest)


@pytest.mark.parametrize("sensor", [None, OUSTER])
def test_a_scan_in_millimetres_is_a_422_that_says_metres(
    module_client: TestClient, module_store: Path, digest: str, sim: SimulatedScan,
    sensor: str | None,
) -> None:
    """Before: 200 and label 0 on every point, nothing to say why."""
    data = rows(sim.scan.xyz * np.float32(1000.0), sim.scan.intensity)
    params = {"sensor": sensor} if sensor else {}
    msg = refused(module_client, module_store, digest,
                  post_scan(module_client, data.tobytes(), **params), 422,
                  contains="coordinates in metres in the sensor's frame")
    assert msg.startswith("the median return is ")
