"""KITTI .bin rows: layouts, zero-copy decoding, malformed bodies."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter, PayloadTooLarge
from app.formats import decode_scan, encode_scan, kitti, read_scan
from tests.conftest import DATA_DIR, require
from tests.formats.helpers import assert_same_points, bits, make_scan

KITTI = "application/octet-stream"
NUSCENES = DATA_DIR / "nuscenes" / "nuscenes_demo_LIDAR_TOP_1532402927647951.pcd.bin"


def rows(*values: tuple[float, ...]) -> bytes:
    return np.asarray(values, dtype="<f4").tobytes()


def test_decodes_known_rows() -> None:
    scan = decode_scan(rows((1, 2, 3, 0.5), (-4, 5.25, 6, 0.125)), KITTI)
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3], [-4, 5.25, 6]])
    np.testing.assert_array_equal(scan.intensity, [0.5, 0.125])
    assert scan.grid is None and scan.extra == {}


@pytest.mark.parametrize("wrap", [bytes, bytearray, memoryview])
def test_decoding_is_zero_copy(wrap: type) -> None:
    body = wrap(kitti.encode(make_scan(100)))
    scan = decode_scan(body, KITTI)
    backing = np.frombuffer(body, dtype=np.uint8)
    assert np.shares_memory(scan.xyz, backing)
    assert np.shares_memory(scan.intensity, backing)


def test_round_trip_keeps_every_bit_including_non_finite() -> None:
    scan = make_scan(257)
    scan.xyz[5, 1] = np.frombuffer(np.uint32(0x7FC0_0123).tobytes(), np.float32)[0]  # NaN payload
    scan.xyz[6, 0] = -0.0
    body = encode_scan(scan, KITTI)
    assert len(body) == 257 * 16
    again = decode_scan(body, KITTI)
    assert_same_points(again, scan)
    assert bits(again.xyz)[5, 1] == 0x7FC0_0123
    assert np.isnan(again.xyz[1, 0]) and np.isinf(again.intensity[2])
    assert again.xyz[3, 2] == np.float32(1e30)


def test_five_columns_with_ring() -> None:
    body = rows((1, 2, 3, 40, 7), (4, 5, 6, 50, 31))
    scan = decode_scan(body, KITTI, fields=["x", "y", "z", "intensity", "ring"])
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(scan.intensity, [40, 50])
    np.testing.assert_array_equal(scan.extra["ring"], [7, 31])
    assert scan.extra["ring"].dtype == np.float32


def test_ignored_column_and_comma_separated_fields() -> None:
    body = rows((1, 2, 3, 99, 0.5), (4, 5, 6, 98, 0.25))
    scan = decode_scan(body, KITTI, fields="X, y, z, _, Intensity")
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(scan.intensity, [0.5, 0.25])
    assert scan.extra == {}


def test_two_ignored_columns_are_allowed() -> None:
    body = rows((9, 1, 2, 3, 8, 0.5))
    scan = decode_scan(body, KITTI, fields=("_", "x", "y", "z", "_", "intensity"))
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3]])
    np.testing.assert_array_equal(scan.intensity, [0.5])
    assert np.shares_memory(scan.xyz, np.frombuffer(body, np.uint8))


def test_non_adjacent_xyz_columns_are_gathered_in_order() -> None:
    scan = decode_scan(rows((2, 1, 0.5, 3)), KITTI, fields=["y", "x", "intensity", "z"])
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3]])
    np.testing.assert_array_equal(scan.intensity, [0.5])


def test_encode_writes_only_the_four_kitti_columns() -> None:
    body = rows((1, 2, 3, 4, 5))
    scan = decode_scan(body, KITTI, fields="x,y,z,intensity,ring")
    assert encode_scan(scan, KITTI) == rows((1, 2, 3, 4))


def test_empty_body() -> None:
    with pytest.raises(BadInput, match="no points"):
        decode_scan(b"", KITTI)


def test_one_byte() -> None:
    with pytest.raises(BadInput, match="last row is truncated"):
        decode_scan(b"\x00", KITTI)


def test_truncated_last_row() -> None:
    body = rows((1, 2, 3, 4), (5, 6, 7, 8))[:-3]
    with pytest.raises(BadInput, match=r"29 bytes.*16-byte rows.*last row is truncated"):
        decode_scan(body, KITTI)


def test_row_size_follows_fields() -> None:
    body = rows((1, 2, 3, 4))  # 16 bytes: not a whole number of 20-byte rows
    with pytest.raises(BadInput, match="20-byte rows"):
        decode_scan(body, KITTI, fields="x,y,z,intensity,ring")


def test_unknown_field() -> None:
    with pytest.raises(InvalidParameter, match="unknown field 'colour'"):
        decode_scan(rows((1, 2, 3, 4, 5)), KITTI, fields="x,y,z,intensity,colour")


def test_duplicate_field() -> None:
    with pytest.raises(InvalidParameter, match="'ring' appears more than once"):
        decode_scan(rows((1, 2, 3, 4, 5, 6)), KITTI, fields="x,y,z,intensity,ring,ring")


def test_missing_intensity_field() -> None:
    with pytest.raises(InvalidParameter, match="missing intensity"):
        decode_scan(rows((1, 2, 3, 4)), KITTI, fields="x,y,z,ring")


def test_empty_fields() -> None:
    with pytest.raises(InvalidParameter, match="fields is empty"):
        decode_scan(rows((1, 2, 3, 4)), KITTI, fields=[])


def test_max_points_from_size() -> None:
    body = kitti.encode(make_scan(10))
    assert len(decode_scan(body, KITTI, max_points=10)) == 10
    with pytest.raises(PayloadTooLarge, match="10 points, more than the limit of 9"):
        decode_scan(body, KITTI, max_points=9)


def test_real_rellis_scan(rellis_os1: tuple) -> None:
    scan = read_scan(rellis_os1[0])
    assert len(scan) == 131_072
    # data/README: no-return points are stored as (0, 0, 0); 52,517 of them in this scan,
    # intensity is raw/65535 with raw counts up to 783.
    assert int(np.all(scan.xyz == 0, axis=1).sum()) == 52_517
    assert round(float(scan.intensity.max()) * 65535) == 783
    assert float(scan.intensity.min()) >= 0.0


def test_real_nuscenes_sweep_with_ring() -> None:
    require(NUSCENES)
    scan = read_scan(NUSCENES, fields="x,y,z,intensity,ring")
    assert len(scan) == 34_688
    ring = scan.extra["ring"]
    # data/README: HDL-32E, ring 0..31, intensity 0..255.
    assert set(np.unique(ring).tolist()) <= set(range(32))
    assert float(ring.max()) == 31.0
    assert float(scan.intensity.min()) >= 0.0
    assert float(scan.intensity.max()) <= 255.0


def test_a_long_fields_layout_is_cut_in_the_message() -> None:
    """5,000 '_' fields made a 10,180-character error (audit)."""
    from app.errors import BadInput
    from app.formats import decode_scan

    fields = ["x", "y", "z", "intensity"] + ["_"] * 5000
    with pytest.raises(BadInput) as err:
        decode_scan(b"\0" * 48, "application/octet-stream", fields=fields)
    assert len(str(err.value)) < 300 and "5004 float32 fields x,y,z,intensity,_" in str(err.value)
