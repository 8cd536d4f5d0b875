"""NPY scans: plain and structured arrays, header validation before allocation."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter, PayloadTooLarge
from app.formats import decode_scan, encode_scan
from app.scan import Scan
from tests.formats.helpers import assert_same_points, make_scan

NPY = "application/x-npy"


def save(array: np.ndarray) -> bytes:
    out = io.BytesIO()
    np.save(out, array, allow_pickle=False)
    return out.getvalue()


def raw_npy(
    header: dict[str, object], data: bytes = b"", version: tuple[int, int] = (1, 0)
) -> bytes:
    """An NPY file with an arbitrary (possibly lying) header."""
    out = io.BytesIO()
    if version == (1, 0):
        np.lib.format.write_array_header_1_0(out, header)
    else:
        np.lib.format.write_array_header_2_0(out, header)
    return out.getvalue() + data


def test_round_trip_plain_array_bit_exact() -> None:
    scan = make_scan(300)
    body = encode_scan(scan, NPY)
    stored = np.load(io.BytesIO(body), allow_pickle=False)
    assert stored.shape == (300, 4) and stored.dtype == np.float32
    assert_same_points(decode_scan(body, NPY), scan)


def test_float64_array_is_cast_to_float32() -> None:
    array = np.array([[1.5, 2.25, -3.0, 0.1], [4.0, 5.0, 6.0, 0.2]], dtype=np.float64)
    scan = decode_scan(save(array), NPY)
    np.testing.assert_array_equal(scan.xyz, array[:, :3].astype(np.float32))
    np.testing.assert_array_equal(scan.intensity, array[:, 3].astype(np.float32))


def test_extra_unnamed_columns_are_ignored() -> None:
    array = np.arange(12, dtype=np.float32).reshape(2, 6)
    scan = decode_scan(save(array), NPY)
    np.testing.assert_array_equal(scan.xyz, [[0, 1, 2], [6, 7, 8]])
    np.testing.assert_array_equal(scan.intensity, [3, 9])
    assert scan.extra == {}


def test_fields_name_every_column() -> None:
    array = np.array([[7, 1, 2, 3, 0.5]], dtype=np.float32)
    scan = decode_scan(save(array), NPY, fields="ring,x,y,z,intensity")
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3]])
    np.testing.assert_array_equal(scan.extra["ring"], [7])


def test_fields_count_must_match_columns() -> None:
    with pytest.raises(InvalidParameter, match="names 4 columns but the NPY array has 5"):
        decode_scan(save(np.zeros((3, 5), np.float32)), NPY, fields="x,y,z,intensity")


def test_structured_array_with_extras() -> None:
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("intensity", "<f4"),
            ("ring", "<u2"),
            ("time", "<f8"),
        ]
    )
    array = np.zeros(3, dtype=dtype)
    array["x"], array["y"], array["z"] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    array["intensity"] = [0.1, 0.2, 0.3]
    array["ring"] = [0, 5, 63]
    array["time"] = [1e-9, 2.5, 1e9]
    scan = decode_scan(save(array), NPY)
    np.testing.assert_array_equal(scan.xyz, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    np.testing.assert_array_equal(scan.intensity, array["intensity"])
    assert scan.extra["ring"].dtype == np.uint16
    np.testing.assert_array_equal(scan.extra["ring"], [0, 5, 63])
    np.testing.assert_array_equal(scan.extra["time"], [1e-9, 2.5, 1e9])


def test_structured_intensity_alias() -> None:
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectance", "<f4")])
    array = np.array([(1, 2, 3, 0.75)], dtype=dtype)
    scan = decode_scan(save(array), NPY)
    np.testing.assert_array_equal(scan.intensity, [0.75])
    assert scan.extra == {}


def test_fortran_order_and_big_endian() -> None:
    array = np.asfortranarray(np.arange(20, dtype=">f4").reshape(5, 4))
    scan = decode_scan(save(array), NPY)
    np.testing.assert_array_equal(scan.xyz, np.arange(20).reshape(5, 4)[:, :3])
    np.testing.assert_array_equal(scan.intensity, [3, 7, 11, 15, 19])
    assert scan.xyz.dtype == np.float32 and scan.xyz.dtype.isnative


def test_encode_with_extras_writes_a_structured_array() -> None:
    base = make_scan(50)
    ring = np.arange(50, dtype=np.uint16) % 64
    scan = Scan(base.xyz, base.intensity, extra={"ring": ring})
    body = encode_scan(scan, NPY)
    stored = np.load(io.BytesIO(body), allow_pickle=False)
    assert stored.dtype.names == ("x", "y", "z", "intensity", "ring")
    again = decode_scan(body, NPY)
    assert_same_points(again, scan)
    assert again.extra["ring"].dtype == np.uint16
    np.testing.assert_array_equal(again.extra["ring"], ring)


def test_version_3_header_with_utf8_field_name() -> None:
    dtype = np.dtype(
        [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("Δt", "<f4")]
    )
    array = np.array([(1, 2, 3, 4, 5)], dtype=dtype)
    with pytest.warns(UserWarning, match="format 3.0"):
        body = save(array)
    assert body[6:8] == b"\x03\x00"  # numpy picks format 3.0 for non-latin-1 names
    scan = decode_scan(body, NPY)
    np.testing.assert_array_equal(scan.extra["Δt"], [5])


def test_empty_body() -> None:
    with pytest.raises(BadInput, match="not an NPY file"):
        decode_scan(b"", NPY)


def test_one_byte() -> None:
    with pytest.raises(BadInput, match="not an NPY file"):
        decode_scan(b"\x93", NPY)


def test_kitti_bytes_are_not_npy() -> None:
    with pytest.raises(BadInput, match="magic"):
        decode_scan(np.zeros((4, 4), "<f4").tobytes(), NPY)


def test_npz_archive_is_refused() -> None:
    out = io.BytesIO()
    np.savez(out, scan=np.zeros((4, 4), np.float32))
    with pytest.raises(BadInput, match="not an NPY file"):
        decode_scan(out.getvalue(), NPY)


def test_truncated_data() -> None:
    body = save(np.zeros((10, 4), np.float32))[:-1]
    with pytest.raises(BadInput, match=r"claims shape \(10, 4\).*160 bytes.*159 bytes"):
        decode_scan(body, NPY)


@pytest.mark.parametrize("structured", [False, True])
def test_a_header_claiming_fewer_points_than_the_body_holds_is_refused(structured: bool) -> None:
    # A scan of 10 points whose header says 9: np.load would drop the last point silently.
    if structured:
        rows = np.zeros(10, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    else:
        rows = np.zeros((10, 4), np.float32)
    full = save(rows)
    header = save(rows[:9])[: -rows[:9].nbytes]
    body = header + full[len(full) - rows.nbytes :]
    with pytest.raises(BadInput, match=r"16 bytes after the shape \(9,.*header's point count"):
        decode_scan(body, NPY)
    # Garbage after a complete file is refused the same way; the file itself decodes.
    with pytest.raises(BadInput, match="1600 bytes after"):
        decode_scan(full + b"\x01" * 1600, NPY)
    assert len(decode_scan(full, NPY)) == 10


def test_lying_gigantic_header_is_refused_before_allocation() -> None:
    body = raw_npy({"shape": (10**12, 4), "fortran_order": False, "descr": "<f4"}, b"\0" * 64)
    start = time.perf_counter()
    with pytest.raises(BadInput, match="claims shape"):
        decode_scan(body, NPY)
    assert time.perf_counter() - start < 0.5  # np.load would try to allocate 16 TB first


def test_negative_dimension() -> None:
    body = raw_npy({"shape": (-3, 4), "fortran_order": False, "descr": "<f4"}, b"\0" * 64)
    with pytest.raises(BadInput, match="negative dimension"):
        decode_scan(body, NPY)


def test_garbage_header() -> None:
    body = b"\x93NUMPY\x01\x00\x10\x00{'shape': oops}  \n"
    with pytest.raises(BadInput, match="NPY header is invalid"):
        decode_scan(body, NPY)


def test_object_array_is_never_unpickled() -> None:
    body = raw_npy({"shape": (2, 4), "fortran_order": False, "descr": "|O"}, b"\x80\x04N.")
    with pytest.raises(BadInput, match="pickles are never loaded"):
        decode_scan(body, NPY)


def test_zero_points() -> None:
    with pytest.raises(BadInput, match="the scan has no points"):
        decode_scan(save(np.zeros((0, 4), np.float32)), NPY)


@pytest.mark.parametrize(
    "array",
    [
        np.zeros(8, np.float32),
        np.zeros((4, 3), np.float32),
        np.zeros((2, 2, 4), np.float32),
        np.array([["a", "b", "c", "d"]]),
    ],
    ids=["1-D", "3-columns", "3-D", "strings"],
)
def test_wrong_shape_or_dtype(array: np.ndarray) -> None:
    with pytest.raises(BadInput):
        decode_scan(save(array), NPY)


def test_structured_missing_intensity() -> None:
    array = np.zeros(2, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("ring", "<u2")])
    with pytest.raises(BadInput, match=r"lacks field.*intensity"):
        decode_scan(save(array), NPY)


@pytest.mark.parametrize("dtype", ["<U4", "V4", "<M8[s]", "<c8"])
def test_a_field_that_holds_no_numbers_is_refused(dtype: str) -> None:
    """A string, raw-byte, date or complex ``ring`` reached the routing and was a 500."""
    array = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                               ("intensity", "<f4"), ("ring", dtype)])
    with pytest.raises(BadInput, match=r"NPY field 'ring' has dtype .*every field must hold "
                                       "numbers"):
        decode_scan(save(array), NPY)


@pytest.mark.parametrize("dtype", ["|b1", "<u2", "<i8", "<f8"])
def test_number_and_bool_fields_are_kept(dtype: str) -> None:
    array = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                               ("intensity", "<f4"), ("ring", dtype)])
    assert decode_scan(save(array), NPY).extra["ring"].dtype == np.dtype(dtype)


def test_max_points_from_header() -> None:
    body = save(np.zeros((11, 4), np.float32))
    with pytest.raises(PayloadTooLarge, match="11 points"):
        decode_scan(body, NPY, max_points=10)


def test_non_finite_values_survive() -> None:
    array = np.array([[np.nan, np.inf, -np.inf, 1e30]], dtype=np.float32)
    scan = decode_scan(save(array), NPY)
    assert np.isnan(scan.xyz[0, 0]) and scan.xyz[0, 1] == np.inf and scan.xyz[0, 2] == -np.inf
    assert scan.intensity[0] == np.float32(1e30)
