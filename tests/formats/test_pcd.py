"""PCD scans: binary / ascii / compressed, organised grids, pypcd4 interop, lying headers."""

from __future__ import annotations

import io
import struct
import time

import lzf
import numpy as np
import pytest
from pypcd4 import Encoding, PointCloud

from app.errors import BadInput, InvalidParameter, PayloadTooLarge
from app.formats import decode_scan, encode_scan
from app.scan import Grid, Scan
from tests.formats.helpers import assert_same_points, make_scan

PCD = "application/x-pcd"


def pcd_header(
    *,
    fields: str = "x y z intensity",
    size: str = "4 4 4 4",
    type_: str = "F F F F",
    count: str = "1 1 1 1",
    width: int | str = 2,
    height: int | str = 1,
    points: int | str | None = None,
    data: str = "binary",
) -> bytes:
    points = points if points is not None else int(width) * int(height)
    return (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        f"VERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
        f"WIDTH {width}\nHEIGHT {height}\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
    ).encode("ascii")


def xyzi(n: int) -> np.ndarray:
    """(n, 4) float32 rows exactly representable in 10 decimals (ascii PCD is %.10f)."""
    return (np.arange(n * 4, dtype=np.float32).reshape(n, 4) - 7) / 1024


def pypcd4_bytes(points: np.ndarray, encoding: Encoding) -> bytes:
    out = io.BytesIO()
    PointCloud.from_xyzi_points(points).save(out, encoding=encoding)
    return out.getvalue()


# --- round trips and interop -------------------------------------------------------------


def test_round_trip_binary_bit_exact() -> None:
    scan = make_scan(300)
    body = encode_scan(scan, PCD)
    assert b"\nDATA binary\n" in body
    again = decode_scan(body, PCD)
    assert_same_points(again, scan)
    assert again.grid is None and again.extra == {}


@pytest.mark.parametrize(
    "encoding",
    [Encoding.ASCII, Encoding.BINARY, Encoding.BINARY_COMPRESSED],
    ids=["ascii", "binary", "binary_compressed"],
)
def test_reads_every_pypcd4_encoding(encoding: Encoding) -> None:
    points = xyzi(50)
    scan = decode_scan(pypcd4_bytes(points, encoding), PCD)
    np.testing.assert_array_equal(scan.xyz, points[:, :3])
    np.testing.assert_array_equal(scan.intensity, points[:, 3])


def test_ascii_non_finite_values_survive() -> None:
    points = xyzi(3)
    points[0, 0], points[1, 1], points[2, 3] = np.nan, np.inf, -np.inf
    scan = decode_scan(pypcd4_bytes(points, Encoding.ASCII), PCD)
    assert np.isnan(scan.xyz[0, 0]) and scan.xyz[1, 1] == np.inf
    assert scan.intensity[2] == -np.inf


def _reblank(data: bytes, style: str) -> bytes:
    """The ascii rows of ``data`` re-separated as other writers do (PCL reads them all)."""
    rows = [line.split(b" ") for line in data.splitlines()]
    if style == "tabs":
        return b"".join(b"\t".join(r) + b"\n" for r in rows)
    if style == "aligned":  # fixed-width columns, as a spreadsheet export
        return b"".join(b" ".join(v.rjust(16) for v in r) + b"\n" for r in rows)
    return b"".join(b" ".join(r) + b" \r\n" for r in rows)  # a blank before CRLF


@pytest.mark.parametrize("style", ["tabs", "aligned", "trailing-blank-crlf"])
def test_ascii_with_other_blanks_between_values(style: str) -> None:
    """pypcd4 splits at single spaces only, so tab-separated or aligned columns were a 400
    (numpy's "the dtype passed requires 4 columns but 1 were found")."""
    points = xyzi(40)
    body = pypcd4_bytes(points, Encoding.ASCII)
    head, sep, data = body.partition(b"DATA ascii\n")
    scan = decode_scan(head + sep + _reblank(data, style), PCD)
    np.testing.assert_array_equal(scan.xyz, points[:, :3])
    np.testing.assert_array_equal(scan.intensity, points[:, 3])


def test_compressed_round_trip_of_non_finite_bits() -> None:
    scan = make_scan(200)
    points = np.column_stack([scan.xyz, scan.intensity])
    again = decode_scan(pypcd4_bytes(points, Encoding.BINARY_COMPRESSED), PCD)
    assert_same_points(again, scan)


def test_our_output_reads_back_with_pypcd4() -> None:
    scan = make_scan(30)
    cloud = PointCloud.from_fileobj(io.BytesIO(encode_scan(scan, PCD)))  # type: ignore[arg-type]
    assert cloud.fields == ("x", "y", "z", "intensity")
    np.testing.assert_array_equal(cloud.numpy(("x", "y", "z")), scan.xyz)


def test_organised_beam_major_grid_round_trips() -> None:
    scan = make_scan(100, grid=Grid(rows=4, cols=25, order="beam-major"))
    body = encode_scan(scan, PCD)
    assert b"\nWIDTH 25\nHEIGHT 4\n" in body
    again = decode_scan(body, PCD)
    assert again.grid == Grid(rows=4, cols=25, order="beam-major")
    assert_same_points(again, scan)


def test_column_major_grid_is_written_unorganised_in_point_order() -> None:
    scan = make_scan(100, grid=Grid(rows=4, cols=25, order="column-major"))
    body = encode_scan(scan, PCD)
    assert b"\nWIDTH 100\nHEIGHT 1\n" in body
    again = decode_scan(body, PCD)
    assert again.grid is None
    assert_same_points(again, scan)


def test_hand_written_organised_cloud() -> None:
    rows = xyzi(6)
    scan = decode_scan(pcd_header(width=3, height=2) + rows.tobytes(), PCD)
    assert scan.grid == Grid(rows=2, cols=3, order="beam-major")
    # Row-major storage: image[row=1, col=0] is the 4th point.
    image = scan.grid.to_image(scan.intensity)
    assert image[1, 0] == rows[3, 3]


def test_extras_round_trip_with_types() -> None:
    base = make_scan(40)
    extra = {
        "ring": (np.arange(40) % 64).astype(np.uint16),
        "time": np.linspace(0.0, 0.1, 40),
        "valid": np.arange(40) % 3 == 0,
    }
    again = decode_scan(encode_scan(Scan(base.xyz, base.intensity, extra=extra), PCD), PCD)
    assert_same_points(again, base)
    assert again.extra["ring"].dtype == np.uint16
    np.testing.assert_array_equal(again.extra["ring"], extra["ring"])
    np.testing.assert_array_equal(again.extra["time"], extra["time"])
    np.testing.assert_array_equal(again.extra["valid"], extra["valid"].astype(np.uint8))


def test_count_padding_and_alias_fields() -> None:
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("_", "<u4"),
            ("reflectance", "<f4"),
            ("n0", "<f4"),
            ("n1", "<f4"),
        ]
    )
    rows = np.array([(1, 2, 3, 0xDEAD, 0.5, 7, 8), (4, 5, 6, 0xBEEF, 0.25, 9, 10)], dtype=dtype)
    body = (
        pcd_header(
            fields="x y z _ reflectance normal",
            size="4 4 4 4 4 4",
            type_="F F F U F F",
            count="1 1 1 1 1 2",
        )
        + rows.tobytes()
    )
    scan = decode_scan(body, PCD)
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(scan.intensity, [0.5, 0.25])
    assert sorted(scan.extra) == ["normal__0000", "normal__0001"]
    np.testing.assert_array_equal(scan.extra["normal__0001"], [8, 10])


def test_unstorable_extra_is_refused_on_encode() -> None:
    base = make_scan(2)
    scan = Scan(base.xyz, base.intensity, extra={"note": np.array(["a", "b"])})
    with pytest.raises(InvalidParameter, match=r"'note'.*PCD cannot store"):
        encode_scan(scan, PCD)


# --- malformed bodies ---------------------------------------------------------------------


def test_empty_body() -> None:
    with pytest.raises(BadInput, match="no DATA line"):
        decode_scan(b"", PCD)


def test_one_byte() -> None:
    with pytest.raises(BadInput, match="no DATA line"):
        decode_scan(b"V", PCD)


def test_truncated_binary_data() -> None:
    body = pcd_header(width=10) + xyzi(10).tobytes()
    with pytest.raises(BadInput, match=r"claims 10 points \(160 bytes\) but only 159 bytes"):
        decode_scan(body[:-1], PCD)


def test_gigantic_points_are_refused_before_allocation() -> None:
    body = pcd_header(width=10**12) + xyzi(4).tobytes()
    start = time.perf_counter()
    with pytest.raises(BadInput, match="claims 1000000000000 points"):
        decode_scan(body, PCD)
    assert time.perf_counter() - start < 0.5


def test_lying_compressed_sizes() -> None:
    body = pypcd4_bytes(xyzi(50), Encoding.BINARY_COMPRESSED)
    at = body.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    compressed, uncompressed = struct.unpack_from("<II", body, at)
    too_long = body[:at] + struct.pack("<II", compressed + 10, uncompressed) + body[at + 8 :]
    with pytest.raises(BadInput, match=r"claims .* bytes but only"):
        decode_scan(too_long, PCD)
    wrong_size = body[:at] + struct.pack("<II", compressed, uncompressed * 2) + body[at + 8 :]
    with pytest.raises(BadInput, match="expands to"):
        decode_scan(wrong_size, PCD)


def test_data_beyond_the_declared_points_is_refused() -> None:
    """POINTS smaller than the data: the rest of the scan would be dropped without a word."""
    body = pcd_header(width=8) + xyzi(10).tobytes()
    with pytest.raises(BadInput, match="binary PCD holds 32 bytes after the 8 points"):
        decode_scan(body, PCD)
    assert len(decode_scan(pcd_header(width=10) + xyzi(10).tobytes() + b"\n", PCD)) == 10
    packed = pypcd4_bytes(xyzi(50), Encoding.BINARY_COMPRESSED)
    with pytest.raises(BadInput, match="compressed PCD holds 5 bytes after the"):
        decode_scan(packed + b"junk!", PCD)


def test_a_viewpoint_other_than_the_identity_is_undone() -> None:
    """VIEWPOINT is the sensor's pose in the cloud's frame: points come back in the sensor's
    frame (ranges from the sensor), and (0, 0, 0) no-returns stay no-returns."""
    rng = np.random.default_rng(3)
    sensor = rng.uniform(-20, 20, (50, 3)).astype(np.float32)
    sensor[7] = 0.0  # a no-return
    half = np.deg2rad(30.0) / 2  # 30 degrees about z, then a translation
    q = (np.cos(half), 0.0, 0.0, np.sin(half))
    c, s_ = np.cos(2 * half), np.sin(2 * half)
    rot = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([100.0, -5.0, 2.0])
    world = (sensor.astype(np.float64) @ rot.T + t).astype(np.float32)
    world[7] = 0.0
    pts = np.column_stack([world, np.full(50, 7.0, np.float32)]).astype(np.float32)
    header = pcd_header(width=50).replace(
        b"VIEWPOINT 0 0 0 1 0 0 0", b"VIEWPOINT 100 -5 2 %r 0 0 %r" % (float(q[0]), float(q[3])))
    got = decode_scan(header + pts.tobytes(), PCD)
    np.testing.assert_allclose(got.xyz, sensor, atol=2e-4)
    assert np.all(got.xyz[7] == 0)
    identity = decode_scan(pcd_header(width=50) + pts.tobytes(), PCD)
    np.testing.assert_array_equal(identity.xyz, world)  # as stored
    bad = pcd_header(width=50).replace(b"VIEWPOINT 0 0 0 1 0 0 0", b"VIEWPOINT 0 0 0 0 0 0 0")
    with pytest.raises(BadInput, match="unit quaternion"):
        decode_scan(bad + pts.tobytes(), PCD)


def test_lzf_bomb_claim() -> None:
    payload = lzf.compress(b"\0" * 160 * 1000)
    # 160 kB of zeros compress ~87:1, the best LZF can do; a claim of 256 MB from it is a lie.
    body = pcd_header(width=16 * 10**6, data="binary_compressed")
    body += struct.pack("<II", len(payload), 16 * 16 * 10**6)
    with pytest.raises(BadInput, match="more than LZF can"):
        decode_scan(body + payload, PCD)


def test_corrupt_compressed_data() -> None:
    body = pcd_header(width=50, data="binary_compressed") + struct.pack("<II", 20, 800)
    with pytest.raises(BadInput, match="could not be decoded"):
        decode_scan(body + b"\xff" * 20, PCD)


def test_width_times_height_must_equal_points() -> None:
    with pytest.raises(BadInput, match="WIDTH 3 x HEIGHT 2 = 6 but POINTS 5"):
        decode_scan(pcd_header(width=3, height=2, points=5) + xyzi(6).tobytes(), PCD)


def test_unknown_type_size() -> None:
    body = pcd_header(size="4 4 4 2") + b"\0" * 64
    with pytest.raises(BadInput, match="TYPE F SIZE 2"):
        decode_scan(body, PCD)


def test_unknown_type_letter() -> None:
    with pytest.raises(BadInput, match="PCD header is invalid"):
        decode_scan(pcd_header(type_="F F F Q") + b"\0" * 64, PCD)


def test_negative_points() -> None:
    with pytest.raises(BadInput, match=r"PCD header is invalid.*points"):
        decode_scan(pcd_header(width=-2, points=-2) + b"\0" * 64, PCD)


def test_mismatched_header_lists() -> None:
    with pytest.raises(BadInput, match="4 FIELDS but 3 SIZE"):
        decode_scan(pcd_header(size="4 4 4") + b"\0" * 64, PCD)


def test_huge_count_is_refused() -> None:
    body = pcd_header(
        fields="x y z intensity n", size="4 4 4 4 4", type_="F F F F F", count=f"1 1 1 1 {10**9}"
    )
    with pytest.raises(BadInput, match="columns per point"):
        decode_scan(body + b"\0" * 64, PCD)


def test_missing_intensity() -> None:
    body = pcd_header(fields="x y z ring", type_="F F F U") + b"\0" * 32
    with pytest.raises(BadInput, match=r"lacks field.*intensity"):
        decode_scan(body, PCD)


def test_duplicate_field() -> None:
    body = pcd_header(fields="x y x intensity") + b"\0" * 32
    with pytest.raises(BadInput, match=r"field.s. x appear more than once"):
        decode_scan(body, PCD)


def test_xyz_with_count_above_one() -> None:
    body = pcd_header(count="2 1 1 1") + b"\0" * 64
    with pytest.raises(BadInput, match="'x' must have COUNT 1"):
        decode_scan(body, PCD)


def test_zero_points() -> None:
    with pytest.raises(BadInput, match="the scan has no points"):
        decode_scan(pcd_header(width=0), PCD)


def test_ascii_with_fewer_rows_than_points() -> None:
    body = pcd_header(width=3, data="ascii") + b"1 2 3 4\n5 6 7 8\n" + b"\n" * 40
    with pytest.raises(BadInput, match="holds 2 points, not the 3 its header claims"):
        decode_scan(body, PCD)


def test_ascii_with_more_rows_than_points() -> None:
    body = pcd_header(width=2, data="ascii") + b"1 2 3 4\n5 6 7 8\n9 10 11 12\n"
    with pytest.raises(BadInput, match="holds 3 points, not the 2 its header claims"):
        decode_scan(body, PCD)


def test_ascii_lying_points() -> None:
    body = pcd_header(width=1000, data="ascii") + b"1 2 3 4\n"
    with pytest.raises(BadInput, match="claims 1000 points but only 8 bytes of ascii data"):
        decode_scan(body, PCD)


def test_ascii_garbage() -> None:
    body = pcd_header(width=2, data="ascii") + b"1 2 3 4\n5 six 7 8\n"
    with pytest.raises(BadInput, match="could not be decoded"):
        decode_scan(body, PCD)


def test_non_utf8_header() -> None:
    with pytest.raises(BadInput, match="not text"):
        decode_scan(b"VERSION \xff\xfe\n" + pcd_header(), PCD)


def test_max_points_from_header() -> None:
    body = pcd_header(width=6) + xyzi(6).tobytes()
    assert len(decode_scan(body, PCD, max_points=6)) == 6
    with pytest.raises(PayloadTooLarge, match="6 points, more than the limit of 5"):
        decode_scan(body, PCD, max_points=5)


def test_best_case_compression_is_not_mistaken_for_a_bomb() -> None:
    points = np.zeros((20_000, 4), dtype=np.float32)
    scan = decode_scan(pypcd4_bytes(points, Encoding.BINARY_COMPRESSED), PCD)
    assert len(scan) == 20_000 and not scan.xyz.any()


def test_header_longer_than_the_limit() -> None:
    body = b"VERSION 0.7 " + b"7" * (70 * 1024) + b"\n" + pcd_header()
    with pytest.raises(BadInput, match="header is longer than 65536 bytes"):
        decode_scan(body, PCD)
