"""PLY scans: binary/ascii round trips, plyfile interop, aliases, lying headers."""

from __future__ import annotations

import io
import time

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from app.errors import BadInput, InvalidParameter, PayloadTooLarge
from app.formats import decode_scan, encode_scan
from app.scan import Scan
from tests.formats.helpers import assert_same_points, make_scan

PLY = "application/x-ply"
XYZI = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]


def header(fmt: str, *elements: tuple[str, int, list[str]], newline: str = "\n") -> bytes:
    """A PLY header; each element is (name, count, property lines)."""
    lines = ["ply", f"format {fmt} 1.0", "comment made by test_ply"]
    for name, count, props in elements:
        lines.append(f"element {name} {count}")
        lines.extend(f"property {p}" for p in props)
    lines.append("end_header")
    return (newline.join(lines) + newline).encode("ascii")


FLOAT_XYZI = ["float x", "float y", "float z", "float intensity"]


def xyzi_rows(n: int) -> np.ndarray:
    data = np.zeros(n, dtype=XYZI)
    data["x"] = np.arange(n)
    data["y"] = np.arange(n) * 2
    data["z"] = -np.arange(n)
    data["intensity"] = np.arange(n) / 8
    return data


def plyfile_bytes(array: np.ndarray, *, text: bool = False, byte_order: str = "<") -> bytes:
    out = io.BytesIO()
    PlyData([PlyElement.describe(array, "vertex")], text=text, byte_order=byte_order).write(out)
    return out.getvalue()


# --- round trips and interop -------------------------------------------------------------


@pytest.mark.parametrize("ascii", [False, True], ids=["binary", "ascii"])
def test_round_trip_bit_exact(ascii: bool) -> None:
    scan = make_scan(300)
    body = encode_scan(scan, PLY, ascii=ascii)
    assert body.startswith(b"ply\nformat " + (b"ascii" if ascii else b"binary_little_endian"))
    assert_same_points(decode_scan(body, PLY), scan)


@pytest.mark.parametrize("ascii", [False, True], ids=["binary", "ascii"])
def test_our_output_reads_back_with_plyfile(ascii: bool) -> None:
    scan = make_scan(20)
    ply = PlyData.read(io.BytesIO(encode_scan(scan, PLY, ascii=ascii)))
    vertex = ply["vertex"]
    np.testing.assert_array_equal(vertex["x"], scan.xyz[:, 0])
    np.testing.assert_array_equal(vertex["intensity"], scan.intensity)


@pytest.mark.parametrize(
    ("text", "order"), [(True, "="), (False, "<"), (False, ">")], ids=["ascii", "le", "be"]
)
def test_reads_files_written_by_plyfile(text: bool, order: str) -> None:
    data = xyzi_rows(7)
    scan = decode_scan(plyfile_bytes(data, text=text, byte_order=order), PLY)
    np.testing.assert_array_equal(scan.xyz, np.stack([data["x"], data["y"], data["z"]], 1))
    np.testing.assert_array_equal(scan.intensity, data["intensity"])
    assert scan.xyz.dtype == np.float32 and scan.xyz.dtype.isnative


def test_double_properties_are_cast_to_float32() -> None:
    data = np.array(
        [(0.1, 0.2, 0.3, 0.4)], dtype=[(n, "<f8") for n in ("x", "y", "z", "intensity")]
    )
    scan = decode_scan(plyfile_bytes(data), PLY)
    np.testing.assert_array_equal(scan.xyz, [[np.float32(0.1), np.float32(0.2), np.float32(0.3)]])
    assert scan.intensity.dtype == np.float32 and scan.intensity[0] == np.float32(0.4)


@pytest.mark.parametrize("alias", ["scalar_intensity", "reflectance"])
def test_intensity_aliases(alias: str) -> None:
    data = np.array(
        [(1, 2, 3, 0.5)], dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), (alias, "<f4")]
    )
    scan = decode_scan(plyfile_bytes(data), PLY)
    np.testing.assert_array_equal(scan.intensity, [0.5])
    assert scan.extra == {}


def test_intensity_has_priority_over_aliases() -> None:
    dtype = [
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("reflectance", "<f4"),
        ("scalar_intensity", "<f4"),
        ("intensity", "<f4"),
    ]
    data = np.array([(1, 2, 3, 0.25, 0.5, 0.75)], dtype=dtype)
    scan = decode_scan(plyfile_bytes(data), PLY)
    np.testing.assert_array_equal(scan.intensity, [0.75])
    np.testing.assert_array_equal(scan.extra["reflectance"], [0.25])
    np.testing.assert_array_equal(scan.extra["scalar_intensity"], [0.5])


def test_extra_properties_keep_their_types() -> None:
    dtype = [*XYZI, ("ring", "<u2"), ("time", "<f8"), ("flags", "u1")]
    data = np.zeros(3, dtype=dtype)
    data["ring"] = [0, 31, 63]
    data["time"] = [0.0, 1e-6, 123456.789]
    data["flags"] = [1, 0, 255]
    scan = decode_scan(plyfile_bytes(data, byte_order=">"), PLY)
    assert scan.extra["ring"].dtype == np.uint16 and scan.extra["ring"].dtype.isnative
    np.testing.assert_array_equal(scan.extra["ring"], [0, 31, 63])
    np.testing.assert_array_equal(scan.extra["time"], [0.0, 1e-6, 123456.789])
    np.testing.assert_array_equal(scan.extra["flags"], [1, 0, 255])


@pytest.mark.parametrize("ascii", [False, True], ids=["binary", "ascii"])
def test_extras_round_trip(ascii: bool) -> None:
    base = make_scan(40)
    extra = {
        "ring": (np.arange(40) % 64).astype(np.uint16),
        "time": np.linspace(0, 0.1, 40),
        "valid": np.arange(40) % 2 == 0,
        "label": np.arange(40, dtype=np.int64),
    }
    body = encode_scan(Scan(base.xyz, base.intensity, extra=extra), PLY, ascii=ascii)
    again = decode_scan(body, PLY)
    assert_same_points(again, base)
    assert again.extra["ring"].dtype == np.uint16
    np.testing.assert_array_equal(again.extra["ring"], extra["ring"])
    np.testing.assert_array_equal(again.extra["time"], extra["time"])  # float64, bit exact
    np.testing.assert_array_equal(again.extra["valid"], extra["valid"].astype(np.uint8))
    assert again.extra["label"].dtype == np.int32
    np.testing.assert_array_equal(again.extra["label"], extra["label"])


def test_int64_that_does_not_fit_is_refused() -> None:
    base = make_scan(3)
    scan = Scan(base.xyz, base.intensity, extra={"stamp": np.array([0, 1, 2**40])})
    with pytest.raises(InvalidParameter, match=r"'stamp'.*int64.*cannot store"):
        encode_scan(scan, PLY)


def test_faces_after_vertices_are_skipped() -> None:
    vertices = xyzi_rows(3)
    faces = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    out = io.BytesIO()
    PlyData([PlyElement.describe(vertices, "vertex"), PlyElement.describe(faces, "face")]).write(
        out
    )
    scan = decode_scan(out.getvalue(), PLY)
    np.testing.assert_array_equal(scan.intensity, vertices["intensity"])


def test_binary_element_before_vertex_is_skipped() -> None:
    other = np.array([(7, 8.0), (9, 10.0)], dtype=[("id", "<i2"), ("w", "<f8")])
    vertices = xyzi_rows(4)
    body = (
        header(
            "binary_little_endian",
            ("camera", 2, ["short id", "double w"]),
            ("vertex", 4, FLOAT_XYZI),
        )
        + other.tobytes()
        + vertices.tobytes()
    )
    scan = decode_scan(body, PLY)
    np.testing.assert_array_equal(scan.intensity, vertices["intensity"])
    np.testing.assert_array_equal(scan.xyz[:, 1], vertices["y"])


def test_ascii_element_with_lists_before_vertex_is_skipped() -> None:
    body = header("ascii", ("path", 2, ["list uchar int ids"]), ("vertex", 2, FLOAT_XYZI))
    body += b"3 1 2 3\n1 9\n1 2 3 0.5\n4 5 6 0.25\n"
    scan = decode_scan(body, PLY)
    np.testing.assert_array_equal(scan.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(scan.intensity, [0.5, 0.25])


def test_crlf_header() -> None:
    body = header("binary_little_endian", ("vertex", 3, FLOAT_XYZI), newline="\r\n")
    scan = decode_scan(body + xyzi_rows(3).tobytes(), PLY)
    np.testing.assert_array_equal(scan.xyz[:, 0], [0, 1, 2])


def test_non_finite_values_survive_ascii() -> None:
    body = header("ascii", ("vertex", 2, FLOAT_XYZI)) + b"nan inf -inf 1e30\n0 0 0 0\n"
    scan = decode_scan(body, PLY)
    assert np.isnan(scan.xyz[0, 0]) and scan.xyz[0, 1] == np.inf and scan.xyz[0, 2] == -np.inf
    assert scan.intensity[0] == np.float32(1e30)


# --- malformed bodies ---------------------------------------------------------------------


def test_empty_body() -> None:
    with pytest.raises(BadInput, match="not a PLY file"):
        decode_scan(b"", PLY)


def test_one_byte() -> None:
    with pytest.raises(BadInput, match="not a PLY file"):
        decode_scan(b"p", PLY)


def test_no_end_header() -> None:
    body = b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n" + b"\0" * 100_000
    with pytest.raises(BadInput, match="no 'end_header'"):
        decode_scan(body, PLY)


def test_truncated_binary_data() -> None:
    body = header("binary_little_endian", ("vertex", 10, FLOAT_XYZI)) + xyzi_rows(10).tobytes()
    with pytest.raises(BadInput, match=r"claims 10 vertices \(160 bytes\) but only 159 bytes"):
        decode_scan(body[:-1], PLY)


def test_a_header_claiming_fewer_vertices_than_the_data_holds_is_refused() -> None:
    """The rest of the scan would otherwise be dropped without a word (a 200 for part of it)."""
    rows = xyzi_rows(10)
    binary = header("binary_little_endian", ("vertex", 8, FLOAT_XYZI)) + rows.tobytes()
    with pytest.raises(BadInput, match="holds 32 bytes after the 8 vertices its header"):
        decode_scan(binary, PLY)
    text = "".join(" ".join(str(v) for v in r) + "\n" for r in rows.tolist()).encode()
    with pytest.raises(BadInput, match="holds 2 more lines than the 8 vertices"):
        decode_scan(header("ascii", ("vertex", 8, FLOAT_XYZI)) + text, PLY)


FACES = ["list uchar int vertex_indices"]


def _faces(n: int, byte_order: str = "<") -> bytes:
    rows = np.zeros(n, dtype=[("n", "u1"), ("i", f"{byte_order}i4", (3,))])
    rows["n"], rows["i"] = 3, np.arange(3 * n).reshape(n, 3)
    return rows.tobytes()


@pytest.mark.parametrize("faces", [0, 5])
def test_a_lying_vertex_count_cannot_hide_behind_a_later_element(faces: int) -> None:
    """The trailing-data check ran for vertex-last files only: `element face 0` after a
    vertex count of half the data gave a 200 for half the scan (audit)."""
    rows = xyzi_rows(10)
    binary = (header("binary_little_endian", ("vertex", 8, FLOAT_XYZI), ("face", faces, FACES))
              + rows.tobytes() + _faces(faces))
    with pytest.raises(BadInput, match=r"binary PLY (holds|data ends)"):
        decode_scan(binary, PLY)
    text = "".join(" ".join(str(v) for v in r) + "\n" for r in rows.tolist())
    text += "3 0 1 2\n" * faces
    with pytest.raises(BadInput, match=r"ascii PLY data (holds 2 more lines|ends)"):
        decode_scan(header("ascii", ("vertex", 8, FLOAT_XYZI), ("face", faces, FACES))
                    + text.encode(), PLY)


@pytest.mark.parametrize("order", ["<", ">"])
def test_faces_after_the_vertices_are_measured_to_the_last_byte(order: str) -> None:
    rows = xyzi_rows(10).astype([(n, f"{order}f4") for n in ("x", "y", "z", "intensity")])
    fmt = "binary_little_endian" if order == "<" else "binary_big_endian"
    head = header(fmt, ("vertex", 10, FLOAT_XYZI), ("face", 4, FACES),
                  ("stamp", 1, ["double t"]))
    body = head + rows.tobytes() + _faces(4, order) + b"\0" * 8
    np.testing.assert_array_equal(decode_scan(body, PLY).xyz[:, 1], rows["y"])
    with pytest.raises(BadInput, match=r"holds 1 bytes after the 10 vertices and the 'face', "
                                       r"'stamp' rows after them"):
        decode_scan(body + b"\x01", PLY)
    with pytest.raises(BadInput, match="ends before the elements its header declares"):
        decode_scan(body[:-1], PLY)
    text = head.replace(fmt.encode(), b"ascii") + "".join(
        " ".join(str(v) for v in r) + "\n" for r in rows.tolist()).encode()
    with pytest.raises(BadInput, match="ends 5 lines before the rows its header declares"):
        decode_scan(text, PLY)


def test_a_final_newline_after_the_data_is_accepted() -> None:
    rows = xyzi_rows(3)
    binary = header("binary_little_endian", ("vertex", 3, FLOAT_XYZI)) + rows.tobytes()
    assert len(decode_scan(binary + b"\n", PLY)) == 3
    text = "".join(" ".join(str(v) for v in r) + "\n" for r in rows.tolist()).encode()
    assert len(decode_scan(header("ascii", ("vertex", 3, FLOAT_XYZI)) + text + b"\n\n", PLY)) == 3


def test_lying_ascii_count() -> None:
    body = header("ascii", ("vertex", 5, FLOAT_XYZI)) + b"1 2 3 4\n5 6 7 8\n"
    with pytest.raises(BadInput, match=r"claims 5 vertices.*only 2 lines"):
        decode_scan(body, PLY)


def test_gigantic_count_is_refused_before_allocation() -> None:
    body = header("binary_little_endian", ("vertex", 10**15, FLOAT_XYZI)) + b"\0" * 64
    start = time.perf_counter()
    with pytest.raises(BadInput, match="claims 1000000000000000 vertices"):
        decode_scan(body, PLY)
    assert time.perf_counter() - start < 0.5


def test_gigantic_count_ascii() -> None:
    body = header("ascii", ("vertex", 10**15, FLOAT_XYZI)) + b"1 2 3 4\n"
    with pytest.raises(BadInput, match="claims 1000000000000000 vertices"):
        decode_scan(body, PLY)


def test_unknown_property_type() -> None:
    body = header(
        "binary_little_endian",
        ("vertex", 1, ["float128 x", "float y", "float z", "float intensity"]),
    )
    with pytest.raises(BadInput, match=r"PLY header is invalid.*float128"):
        decode_scan(body + b"\0" * 64, PLY)


def test_negative_count() -> None:
    body = header("binary_little_endian", ("vertex", -4, FLOAT_XYZI))
    with pytest.raises(BadInput, match="negative count"):
        decode_scan(body + b"\0" * 64, PLY)


def test_zero_vertices() -> None:
    with pytest.raises(BadInput, match="the scan has no points"):
        decode_scan(header("binary_little_endian", ("vertex", 0, FLOAT_XYZI)), PLY)


def test_missing_intensity() -> None:
    body = header("binary_little_endian", ("vertex", 1, ["float x", "float y", "float z"]))
    with pytest.raises(BadInput, match="lacks intensity"):
        decode_scan(body + b"\0" * 12, PLY)


def test_missing_vertex_element() -> None:
    body = header("ascii", ("point", 1, FLOAT_XYZI)) + b"1 2 3 4\n"
    with pytest.raises(BadInput, match="no 'vertex' element"):
        decode_scan(body, PLY)


def test_list_property_in_vertex() -> None:
    body = header("ascii", ("vertex", 1, [*FLOAT_XYZI, "list uchar float normal"]))
    with pytest.raises(BadInput, match="list properties"):
        decode_scan(body + b"1 2 3 4 3 0 0 1\n", PLY)


def test_binary_list_element_before_vertex() -> None:
    body = header(
        "binary_little_endian", ("path", 1, ["list uchar int ids"]), ("vertex", 1, FLOAT_XYZI)
    )
    with pytest.raises(BadInput, match="write the vertex element first"):
        decode_scan(body + b"\x01" + b"\0" * 20, PLY)


def test_unknown_format() -> None:
    body = b"ply\nformat binary_middle_endian 1.0\nelement vertex 1\nend_header\n"
    with pytest.raises(BadInput, match="PLY header is invalid"):
        decode_scan(body, PLY)


def test_malformed_ascii_number() -> None:
    body = header("ascii", ("vertex", 2, FLOAT_XYZI)) + b"1 2 3 4\n1 2 three 4\n"
    with pytest.raises(BadInput, match="ascii PLY vertex data is malformed"):
        decode_scan(body, PLY)


def test_ascii_row_with_too_few_values() -> None:
    body = header("ascii", ("vertex", 2, FLOAT_XYZI)) + b"1 2 3 4\n1 2 3\n"
    with pytest.raises(BadInput, match="malformed"):
        decode_scan(body, PLY)


def test_ascii_blank_line_is_refused() -> None:
    body = header("ascii", ("vertex", 2, FLOAT_XYZI)) + b"1 2 3 4\n\n1 2 3 4\n"
    with pytest.raises(BadInput, match="holds 1 vertex lines, not the 2"):
        decode_scan(body, PLY)


def test_non_ascii_data() -> None:
    body = header("ascii", ("vertex", 1, FLOAT_XYZI)) + "1 2 3 4µ\n".encode()
    with pytest.raises(BadInput, match="non-ASCII byte"):
        decode_scan(body, PLY)


def test_a_non_ascii_header_names_the_byte_and_its_offset() -> None:
    body = header("ascii", ("vertex", 1, FLOAT_XYZI)) + b"1 2 3 4\n"
    at = body.index(b"element")
    body = body[:at] + "comment café\n".encode() + body[at:]
    with pytest.raises(BadInput, match=rf"non-ASCII byte \(0xc3 at offset {at + 11}\); PLY "
                                       "headers are ASCII"):
        decode_scan(body, PLY)


def test_max_points_from_header() -> None:
    body = header("binary_little_endian", ("vertex", 5, FLOAT_XYZI)) + xyzi_rows(5).tobytes()
    assert len(decode_scan(body, PLY, max_points=5)) == 5
    with pytest.raises(PayloadTooLarge, match="5 points, more than the limit of 4"):
        decode_scan(body, PLY, max_points=4)


def test_bad_extra_name_is_refused_on_encode() -> None:
    base = make_scan(2)
    scan = Scan(base.xyz, base.intensity, extra={"two words": np.zeros(2)})
    with pytest.raises(InvalidParameter, match="cannot be a PLY property"):
        encode_scan(scan, PLY)


def test_more_list_rows_after_the_vertices_than_measured_is_refused() -> None:
    from app.formats.ply import MAX_LIST_ROWS

    body = (header("binary_little_endian", ("vertex", 2, FLOAT_XYZI),
                   ("face", MAX_LIST_ROWS + 1, FACES)) + xyzi_rows(2).tobytes())
    with pytest.raises(BadInput, match=f"has {MAX_LIST_ROWS + 1} rows with list properties"):
        decode_scan(body, PLY)
