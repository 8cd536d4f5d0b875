"""PLY scans (binary little/big endian and ascii) through ``plyfile``.

The ``vertex`` element must have scalar properties x, y, z and an intensity property
(``intensity``, else ``scalar_intensity``, else ``reflectance``); its other scalar properties
go to ``Scan.extra``. Other elements (faces, ...) are skipped.

plyfile parses the header (types, names, counts). The vertex data is then read with one
vectorised numpy call: ``np.frombuffer`` for binary, ``np.loadtxt`` for ascii. plyfile's own
readers go row by row on anything that is not a memory-mappable file (HTTP bodies are not),
and would allocate whatever count a lying header claims before noticing the data is short;
here every count is checked against the bytes actually present first.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Sequence

import numpy as np
from plyfile import PlyData, PlyElement, PlyListProperty, PlyParseError

from app.errors import BadInput, InvalidParameter
from app.formats._common import (
    check_no_trailing_data,
    check_point_count,
    describe_exception,
    flat_extras,
    native,
    pick_intensity,
    stack_xyz,
)
from app.scan import Scan

#: A PLY header longer than this is refused (real headers are a few hundred bytes); it keeps
#: plyfile's character-by-character header reader away from a 64 MiB body with no newline.
MAX_HEADER_BYTES = 64 * 1024
#: Rows of list-property elements (a mesh's faces) measured after the vertices at the most.
MAX_LIST_ROWS = 2_000_000
_EXPECTED = "a PLY file whose vertex element has float properties x, y, z, intensity"
#: numpy dtypes PLY can store, by (kind, itemsize).
_PLY_TYPES = {("i", 1), ("u", 1), ("i", 2), ("u", 2), ("i", 4), ("u", 4), ("f", 4), ("f", 8)}


def _split_header(body: memoryview) -> tuple[PlyData, int]:
    """Parse the header with plyfile; return it and the offset of the first data byte."""
    head = bytes(body[:MAX_HEADER_BYTES])
    if not head.startswith(b"ply"):
        raise BadInput(
            f"the body is not a PLY file (it must start with the line 'ply'); send {_EXPECTED}"
        )
    if head[3:5] == b"\r\n":
        newline = b"\r\n"
    elif head[3:4] in (b"\n", b"\r"):
        newline = head[3:4]
    else:
        raise BadInput("the PLY body must start with the line 'ply' followed by a newline")
    marker = newline + b"end_header" + newline
    at = head.find(marker)
    if at < 0:
        raise BadInput(
            f"the PLY header has no 'end_header' line within its first {MAX_HEADER_BYTES} "
            f"bytes; send {_EXPECTED}"
        )
    data_start = at + len(marker)
    try:
        # plyfile's header parser (PlyData.read minus the data): it knows every PLY type name
        # and rejects unknown ones. Fed only the header bytes, it cannot wander into the data.
        ply = PlyData._parse_header(io.BytesIO(head[:data_start]))
    except UnicodeDecodeError as exc:
        # The codec's own text ("'ascii' codec can't decode byte 0xc3 in position 0") counts
        # from the start of a line the client cannot see: name the file offset instead.
        offset = next((i for i, b in enumerate(head[:data_start]) if b >= 0x80), 0)
        raise BadInput(
            f"the PLY header holds a non-ASCII byte (0x{head[offset]:02x} at offset {offset}); "
            "PLY headers are ASCII text: remove it (usually from a comment or obj_info line)"
        ) from exc
    except (PlyParseError, ValueError) as exc:
        # PlyHeaderParseError for a malformed line or unknown type; ValueError for two
        # elements or properties of one name.
        raise BadInput(
            f"the PLY header is invalid ({describe_exception(exc)}); send {_EXPECTED}"
        ) from exc
    return ply, data_start


def _vertex_element(ply: PlyData) -> tuple[int, PlyElement, str]:
    """Locate and validate the vertex element; return (index, element, intensity name)."""
    for element in ply.elements:
        if element.count < 0:
            raise BadInput(
                f"the PLY header claims a negative count ({element.count}) for element "
                f"{element.name!r}; the file is corrupt"
            )
    index = next((i for i, e in enumerate(ply.elements) if e.name == "vertex"), None)
    if index is None:
        raise BadInput(f"the PLY file has no 'vertex' element; send {_EXPECTED}")
    vertex = ply.elements[index]
    lists = [p.name for p in vertex.properties if isinstance(p, PlyListProperty)]
    if lists:
        raise BadInput(
            f"the PLY vertex element has list properties ({', '.join(lists)}); a point cloud "
            "needs scalar properties only"
        )
    names = [p.name for p in vertex.properties]
    intensity = pick_intensity(names)
    missing = [name for name in ("x", "y", "z") if name not in names]
    if intensity is None:
        missing.append("intensity")
    if missing or intensity is None:
        raise BadInput(
            f"the PLY vertex element lacks {', '.join(missing)} (it has "
            f"{', '.join(names) or 'no properties'}); send {_EXPECTED}"
        )
    return index, vertex, intensity


def _binary_vertices(
    body: memoryview, ply: PlyData, index: int, data_start: int, max_points: int | None
) -> np.ndarray:
    """Structured (N,) view of the binary vertex data (no copy)."""
    order = ply.byte_order
    offset = data_start
    for element in ply.elements[:index]:
        if any(isinstance(p, PlyListProperty) for p in element.properties):
            raise BadInput(
                f"binary PLY element {element.name!r} with list properties comes before the "
                "vertex element; write the vertex element first"
            )
        offset += element.count * element.dtype(order).itemsize
    vertex = ply.elements[index]
    dtype = vertex.dtype(order)
    need = vertex.count * dtype.itemsize
    available = body.nbytes - offset
    if need > available:
        raise BadInput(
            f"the PLY header claims {vertex.count} vertices ({need} bytes) but only "
            f"{max(available, 0)} bytes of vertex data follow; the file is truncated or its "
            "header is wrong"
        )
    end = _binary_elements_end(body, ply, index + 1, offset + need)
    after = ply.elements[index + 1:]
    check_no_trailing_data(body[end:], "binary PLY", f"{vertex.count} vertices" + (
        f" and the {', '.join(repr(e.name) for e in after)} rows after them" if after else ""),
        dtype.itemsize)
    check_point_count(vertex.count, max_points, "the PLY vertex element")
    return np.frombuffer(body, dtype=dtype, count=vertex.count, offset=offset)


def _binary_elements_end(body: memoryview, ply: PlyData, first: int, offset: int) -> int:
    """Where the binary data of elements ``first``... (those after the vertex element) ends.

    Their bytes are measured, not decoded, so that a vertex count lower than the data holds
    cannot pass as a file with faces after its vertices (it silently lost points when only
    a vertex-last file was checked for trailing data). Scalar elements have a fixed row size;
    rows with list properties are walked one by one (a mesh's faces: ~1 s per million rows,
    so at most :data:`MAX_LIST_ROWS` of them).
    """
    order = ply.byte_order
    for element in ply.elements[first:]:
        if not any(isinstance(p, PlyListProperty) for p in element.properties):
            offset += element.count * element.dtype(order).itemsize
            continue
        if element.count > MAX_LIST_ROWS:
            raise BadInput(
                f"the PLY element {element.name!r} has {element.count} rows with list "
                f"properties (more than {MAX_LIST_ROWS}); send the points without it"
            )
        offset = _walk_list_rows(body, element, order, offset)
    if offset > body.nbytes:
        raise BadInput("the binary PLY data ends before the elements its header declares; "
                       "the file is truncated or its header is wrong")
    return offset


def _walk_list_rows(body: memoryview, element: PlyElement, order: str, offset: int) -> int:
    """The offset after ``element``'s binary rows, which start at ``offset`` (past the body's
    end when the rows do not fit in it)."""
    # Per property: (struct of its list length, item size) or (None, its own size).
    steps: list[tuple[struct.Struct | None, int]] = []
    for prop in element.properties:
        if isinstance(prop, PlyListProperty):
            length, item = (np.dtype(t) for t in prop.list_dtype(order))
            if length.kind not in "iu":
                raise BadInput(f"PLY list property {prop.name!r} has a {length} length; "
                               "list lengths are integers")
            # numpy's type characters are struct's: B b H h I i (standard sizes with < or >)
            steps.append((struct.Struct(("<" if order == "<" else ">") + length.char),
                          item.itemsize))
        else:
            steps.append((None, np.dtype(prop.dtype(order)).itemsize))
    size = body.nbytes
    try:
        for _ in range(element.count):
            for length_of, item in steps:
                if length_of is None:
                    offset += item
                    continue
                (n,) = length_of.unpack_from(body, offset)
                if n < 0:
                    raise BadInput(f"a row of PLY element {element.name!r} has a negative "
                                   "list length; the file is corrupt")
                offset += length_of.size + n * item
            if offset > size:
                break
    except struct.error:
        return size + 1  # a list length past the end of the body
    return offset


def _ascii_vertices(
    body: memoryview, ply: PlyData, index: int, data_start: int, max_points: int | None
) -> np.ndarray:
    """Structured (N,) array parsed from the ascii vertex lines (one row per line)."""
    try:
        text = str(body[data_start:], "ascii")
    except UnicodeDecodeError as exc:
        raise BadInput(
            f"the ascii PLY data holds a non-ASCII byte at offset {data_start + exc.start}; "
            "send plain ascii numbers or a binary PLY"
        ) from exc
    lines = text.splitlines()
    start = sum(element.count for element in ply.elements[:index])
    vertex = ply.elements[index]
    if start + vertex.count > len(lines):
        raise BadInput(
            f"the PLY header claims {vertex.count} vertices after {start} other rows but the "
            f"ascii data has only {len(lines)} lines; the file is truncated or its header is "
            "wrong"
        )
    check_point_count(vertex.count, max_points, "the PLY vertex element")
    try:
        data = np.loadtxt(
            lines[start : start + vertex.count],
            dtype=vertex.dtype("="),
            ndmin=1,
            comments=None,
        )
    except ValueError as exc:  # a token that is not a number of its type, a wrong column count
        raise BadInput(
            f"the ascii PLY vertex data is malformed ({describe_exception(exc)}); each vertex "
            "line must hold one number per vertex property"
        ) from exc
    if data.shape[0] != vertex.count:
        raise BadInput(
            f"the ascii PLY data holds {data.shape[0]} vertex lines, not the {vertex.count} "
            "its header claims (blank lines are not allowed)"
        )
    # One line per row of every element after the vertices too (a mesh's faces): a vertex
    # count lower than the data holds cannot pass as a file with faces after its vertices.
    later = sum(element.count for element in ply.elements[index + 1:])
    rest = sum(1 for line in lines[start + vertex.count:] if line.strip())
    if rest > later:
        raise BadInput(
            f"the ascii PLY data holds {rest - later} more lines than the {vertex.count} "
            f"vertices{' and the rows after them' if later else ''} its header declares; the "
            "header's point count is wrong (set it to the number of points in the file)"
        )
    if rest < later:
        raise BadInput(
            f"the ascii PLY data ends {later - rest} lines before the rows its header declares "
            "after the vertices; the file is truncated or its header is wrong"
        )
    return data


def decode(
    body: memoryview,
    *,
    fields: Sequence[str] | None = None,
    max_points: int | None = None,
) -> Scan:
    """PLY bytes -> Scan.

    Args:
        body: a complete PLY file.
        fields: ignored (PLY names its properties).
        max_points: refuse more vertices than this (checked from the header).

    Returns:
        Scan with ``xyz`` (N, 3) float32 metres, ``intensity`` (N,) float32 as stored, the
        other vertex properties in ``extra`` as (N,) arrays of their PLY type (native order).

    Raises:
        BadInput: not PLY, invalid or lying header, missing properties, short data, no points.
        PayloadTooLarge: more than ``max_points`` vertices.
    """
    del fields  # self-describing format
    ply, data_start = _split_header(body)
    index, vertex, intensity = _vertex_element(ply)
    if vertex.count == 0:
        check_point_count(0, max_points, "the PLY vertex element")  # "the scan has no points"
    if ply.text:
        data = _ascii_vertices(body, ply, index, data_start, max_points)
    else:
        data = _binary_vertices(body, ply, index, data_start, max_points)
    used = {"x", "y", "z", intensity}
    extra = {p.name: native(data[p.name]) for p in vertex.properties if p.name not in used}
    return Scan(
        xyz=stack_xyz(data["x"], data["y"], data["z"]),
        intensity=data[intensity].astype(np.float32),
        extra=extra,
    )


def _ply_dtype(name: str, values: np.ndarray) -> np.dtype:
    """The little-endian PLY-storable dtype for an extra column (lossless or refused)."""
    dtype = values.dtype
    if dtype.kind == "b":
        return np.dtype("<u1")
    if dtype.kind == "f" and dtype.itemsize < 4:
        return np.dtype("<f4")
    if (dtype.kind, dtype.itemsize) in _PLY_TYPES:
        return dtype.newbyteorder("<")
    if dtype.kind in "iu" and dtype.itemsize == 8:
        # PLY has no 64-bit integers: narrow to 32 bits only when no value changes.
        narrow = np.dtype(f"<{dtype.kind}4")
        info = np.iinfo(narrow)
        if values.size == 0 or (values.min() >= info.min and values.max() <= info.max):
            return narrow
    raise InvalidParameter(
        f"extra field {name!r} has dtype {dtype}, which PLY cannot store losslessly; convert "
        "it to a 32-bit integer or a float"
    )


def _vertex_array(scan: Scan) -> np.ndarray:
    """Scan -> structured (N,) little-endian array: float32 x, y, z, intensity, then extras."""
    columns = [
        ("x", scan.xyz[:, 0]),
        ("y", scan.xyz[:, 1]),
        ("z", scan.xyz[:, 2]),
        ("intensity", scan.intensity),
        *flat_extras(scan),
    ]
    seen: set[str] = set()
    descr: list[tuple[str, np.dtype]] = []
    for name, values in columns:
        if not name or any(c.isspace() or not c.isascii() for c in name) or name in seen:
            raise InvalidParameter(
                f"field name {name!r} cannot be a PLY property (names must be unique, ASCII, "
                "without spaces); rename it"
            )
        seen.add(name)
        descr.append((name, np.dtype("<f4") if len(descr) < 4 else _ply_dtype(name, values)))
    array = np.empty(len(scan), dtype=np.dtype(descr))
    for name, values in columns:
        array[name] = values
    return array


def _ascii_format(dtype: np.dtype) -> str:
    """printf format that writes a value of ``dtype`` so that it parses back bit-exactly."""
    if dtype.kind == "f":
        # 9 significant digits round-trip any float32, 17 any float64.
        return "%.9g" if dtype.itemsize == 4 else "%.17g"
    return "%d"


def encode(scan: Scan, *, ascii: bool = False) -> bytes:
    """Scan -> PLY bytes with one ``vertex`` element.

    Properties: float x, y, z, intensity, then every extra field (multi-column extras as
    ``name__0000`` ...). Binary output is little-endian; ascii output writes 9 significant
    digits for float32 (17 for float64) so it decodes to the same bits.

    Raises:
        InvalidParameter: an extra field's name or dtype cannot be stored in PLY.
    """
    array = _vertex_array(scan)
    element = PlyElement.describe(array, "vertex")
    out = io.BytesIO()
    if not ascii:
        PlyData([element], text=False, byte_order="<").write(out)
        return out.getvalue()
    # plyfile's ascii writer formats row by row through numpy.savetxt calls (seconds for an
    # OS1-64 scan); its header plus one savetxt over the whole array gives the same file.
    out.write(PlyData([element], text=True).header.encode("ascii") + b"\n")
    formats = [_ascii_format(array.dtype[name]) for name in array.dtype.names or ()]
    np.savetxt(out, array, fmt=formats, delimiter=" ", newline="\n")
    return out.getvalue()
