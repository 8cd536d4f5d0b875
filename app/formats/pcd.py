"""PCD scans (ascii, binary, binary_compressed) through ``pypcd4``.

Fields x, y, z and an intensity field (``intensity``, ``scalar_intensity`` or
``reflectance``) are required; other fields go to ``Scan.extra`` (a field with COUNT k > 1
becomes ``name__0000`` ... ``name__{k-1}``, pypcd4's naming); ``_`` fields are padding and
dropped. An organised PCD (HEIGHT > 1) is row-major, row = beam, so it gets
``Grid(rows=HEIGHT, cols=WIDTH, order="beam-major")``.

pypcd4 trusts its header: it reads POINTS * row bytes, allocates POINTS rows for compressed
data and never compares WIDTH * HEIGHT with POINTS. The header is therefore parsed and checked
against the bytes present here first, and pypcd4 only decodes bodies that passed.
"""

from __future__ import annotations

import io
import re
import struct
from collections.abc import Sequence

import lzf
import numpy as np
from pypcd4 import Encoding, MetaData, PointCloud
from pypcd4.pypcd4 import HEADER_PATTERN, NUMPY_TYPE_TO_PCD_TYPE, PCD_TYPE_TO_NUMPY_TYPE

from app.errors import BadInput, InvalidParameter, first_error
from app.formats._common import (
    check_no_trailing_data,
    check_point_count,
    describe_exception,
    flat_extras,
    native,
    pick_intensity,
    stack_xyz,
)
from app.scan import Grid, Scan

#: Refuse headers longer than this (real ones are ~200 bytes).
MAX_HEADER_BYTES = 64 * 1024
#: Refuse more scalar columns than this: pypcd4 builds one numpy field per COUNT element.
MAX_COLUMNS = 1024
#: LZF cannot expand data by more than ~88x (a 3-byte back-reference copies <= 264 bytes), so
#: a compressed block claiming more is lying; the slack covers tiny blocks.
_LZF_MAX_RATIO = 100
_LZF_SLACK = 1024
#: pypcd4 reads at most this many non-comment header lines (it stops at DATA or the 10th).
_PYPCD4_HEADER_LINES = 10
_EXPECTED = "a PCD file with fields x, y, z, intensity"
_NAME = re.compile(r"\w+")
#: pypcd4 decodes every encoding other than ascii and binary as LZF-compressed.
_COMPRESSED = frozenset(e for e in Encoding if e not in (Encoding.ASCII, Encoding.BINARY))


def _header_lines(fp: io.BytesIO) -> list[str]:
    """The header lines exactly as ``pypcd4.PointCloud.from_fileobj`` collects them."""
    lines: list[str] = []
    while fp.tell() < MAX_HEADER_BYTES:
        raw = fp.readline(MAX_HEADER_BYTES - fp.tell())
        if not raw:
            break
        if not raw.endswith(b"\n") and fp.tell() >= MAX_HEADER_BYTES:
            raise BadInput(
                f"the PCD header is longer than {MAX_HEADER_BYTES} bytes; send {_EXPECTED}"
            )
        try:
            line = raw.decode("utf-8").strip()
        except UnicodeDecodeError as exc:
            raise BadInput(
                f"the PCD header is not text (undecodable byte in header line {len(lines) + 1})"
                f"; send {_EXPECTED}"
            ) from exc
        if line.startswith("#") or not line:
            continue
        lines.append(line)
        if line.startswith("DATA") or len(lines) >= _PYPCD4_HEADER_LINES:
            break
    if not lines or not lines[-1].startswith("DATA"):
        raise BadInput(
            f"the PCD header has no DATA line within its first {_PYPCD4_HEADER_LINES} lines; "
            f"send {_EXPECTED} (header: VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT "
            "VIEWPOINT POINTS DATA)"
        )
    return lines


def _raw_field_tokens(lines: list[str]) -> list[str]:
    """FIELDS names as written (pypcd4 renames ``_`` padding fields to random strings).

    Tokenised with pypcd4's own pattern, and the last FIELDS line wins, as in pypcd4.
    """
    tokens: list[str] = []
    for line in lines:
        match = HEADER_PATTERN.match(line)
        if match is not None and match.group(1).lower() == "fields":
            tokens = match.group(2).split()
    return tokens


def _row_dtype(meta: MetaData) -> np.dtype:
    """pypcd4's structured dtype of one point (the header must already be validated)."""
    try:
        return meta.build_dtype()
    except ValueError as exc:  # numpy refuses the record (types were checked: names only)
        raise BadInput(
            f"the PCD fields do not form a valid record ({describe_exception(exc)}); "
            "give every field a unique name"
        ) from exc


def _parse_header(fp: io.BytesIO) -> tuple[MetaData, list[str]]:
    """Parse and validate the header; return it and the as-written field names."""
    lines = _header_lines(fp)
    try:
        meta = MetaData.parse_header(lines)
    except (ValueError, IndexError) as exc:
        # ValueError: int() / float() of a header value, or pydantic's ValidationError (a
        # ValueError) for a value out of range; IndexError: a keyword followed by no value
        # that pypcd4's pattern still matches ("WIDTH  ,5").
        detail = (first_error(exc) if callable(getattr(exc, "errors", None))
                  else describe_exception(exc))
        raise BadInput(f"the PCD header is invalid ({detail}); send {_EXPECTED}") from exc
    raw = _raw_field_tokens(lines)
    n_fields = len(meta.fields)
    if not (len(meta.size) == len(meta.type) == len(meta.count) == n_fields == len(raw)):
        raise BadInput(
            f"the PCD header lists {n_fields} FIELDS but {len(meta.size)} SIZE, "
            f"{len(meta.type)} TYPE and {len(meta.count)} COUNT entries; give one per field"
        )
    for name, pcd_type, size in zip(raw, meta.type, meta.size, strict=True):
        if (pcd_type, size) not in PCD_TYPE_TO_NUMPY_TYPE:
            raise BadInput(
                f"PCD field {name!r} has TYPE {pcd_type} SIZE {size}, which is not supported; "
                "use F 4/8, I or U 1/2/4/8"
            )
    if sum(meta.count) > MAX_COLUMNS:
        raise BadInput(
            f"the PCD header declares {sum(meta.count)} columns per point (COUNT), more than "
            f"{MAX_COLUMNS}; the header is corrupt"
        )
    named = [name for name in raw if name != "_"]
    duplicates = sorted({name for name in named if named.count(name) > 1})
    if duplicates:
        raise BadInput(
            f"PCD field(s) {', '.join(duplicates)} appear more than once in FIELDS; "
            "name each field once"
        )
    counts = dict(zip(raw, meta.count, strict=True))
    intensity = pick_intensity(named)
    missing = [name for name in ("x", "y", "z") if name not in counts]
    if intensity is None:
        missing.append("intensity")
    if missing or intensity is None:
        raise BadInput(
            f"the PCD file lacks field(s) {', '.join(missing)} (it has {', '.join(named)}); "
            f"send {_EXPECTED}"
        )
    for name in ("x", "y", "z", intensity):
        if counts[name] != 1:
            raise BadInput(f"PCD field {name!r} must have COUNT 1, got {counts[name]}")
    if meta.width * meta.height != meta.points:
        raise BadInput(
            f"the PCD header says WIDTH {meta.width} x HEIGHT {meta.height} = "
            f"{meta.width * meta.height} but POINTS {meta.points}; the header is inconsistent"
        )
    return meta, raw


def _check_data_size(body: memoryview, offset: int, meta: MetaData) -> None:
    """Refuse a header whose POINTS claim more data than the body holds (before decoding)."""
    row = _row_dtype(meta).itemsize
    need = meta.points * row
    available = body.nbytes - offset
    if meta.data == Encoding.BINARY:
        if need > available:
            raise BadInput(
                f"the PCD header claims {meta.points} points ({need} bytes) but only "
                f"{available} bytes of binary data follow; the file is truncated or its header "
                "is wrong"
            )
        check_no_trailing_data(body[offset + need:], "binary PCD", f"{meta.points} points",
                               row)
    elif meta.data in _COMPRESSED:
        if available < 8:
            raise BadInput(
                "the compressed PCD data lacks its 8-byte size prefix; the file is truncated"
            )
        compressed, uncompressed = struct.unpack_from("<II", body, offset)
        if compressed > available - 8:
            raise BadInput(
                f"the compressed PCD block claims {compressed} bytes but only {available - 8} "
                "follow; the file is truncated"
            )
        check_no_trailing_data(body[offset + 8 + compressed:], "compressed PCD",
                               f"{compressed}-byte compressed block", row)
        if uncompressed != need:
            raise BadInput(
                f"the compressed PCD block expands to {uncompressed} bytes but {meta.points} "
                f"points of {row} bytes need {need}; the header is inconsistent"
            )
        if uncompressed > compressed * _LZF_MAX_RATIO + _LZF_SLACK:
            raise BadInput(
                f"the compressed PCD block claims to expand {compressed} bytes to "
                f"{uncompressed}, more than LZF can; the file is corrupt"
            )
        _check_lzf(body[offset + 8 : offset + 8 + compressed], uncompressed)
    else:  # ascii: every point needs at least 2 characters ("0 ") per column
        if meta.points * 2 * sum(meta.count) - 1 > available:
            raise BadInput(
                f"the PCD header claims {meta.points} points but only {available} bytes of "
                "ascii data follow; the file is truncated or its header is wrong"
            )


def _with_single_spaces(body: memoryview, offset: int) -> io.BytesIO:
    """The file with the ascii data from ``offset`` separated by single spaces.

    PCL's reader splits an ascii line at any run of spaces and tabs, so files written by
    other tools (tab-separated, aligned columns, a trailing space) are valid PCD; pypcd4 reads
    them with ``np.loadtxt(delimiter=" ")``, which takes each extra blank for an empty column.
    Files that already use single spaces (PCL's and pypcd4's own) are read as they are. Plain
    ``bytes.replace`` passes, not a regular expression: the RELLIS OS1-64 scan as a 7 MB
    tab-separated file decodes in 198 ms against 181 ms with single spaces (a regex: 706 ms).
    """
    data = bytes(body[offset:])
    if not (b"\t" in data or b"  " in data or b" \n" in data or b"\n " in data
            or data.startswith(b" ") or b" \r" in data):
        return io.BytesIO(body)
    data = data.replace(b"\t", b" ")
    while b"  " in data:
        data = data.replace(b"  ", b" ")
    for blank, end in ((b" \n", b"\n"), (b"\n ", b"\n"), (b" \r", b"\r")):
        data = data.replace(blank, end)
    data = data.removeprefix(b" ").removesuffix(b" ")
    return io.BytesIO(bytes(body[:offset]) + data)


def _check_lzf(block: memoryview, uncompressed: int) -> None:
    """Refuse a compressed block that does not decompress to exactly ``uncompressed`` bytes.

    pypcd4 cannot say so itself: python-lzf returns None for data that expands to more than
    asked (pypcd4 then fails with a TypeError on ``len(None)``) and raises ValueError for a
    corrupt stream. Checked here, the block costs one more decompression (the budget: a
    compressed block of at most the body size, expanding at most ~100x, checked above).
    """
    try:
        out = lzf.decompress(bytes(block), uncompressed)
    except ValueError as exc:  # "error in compressed data"
        raise BadInput(
            f"the compressed PCD data could not be decoded ({describe_exception(exc)}); "
            "the file is corrupt"
        ) from exc
    if out is None or len(out) != uncompressed:
        got = f"more than {uncompressed}" if out is None else str(len(out))
        raise BadInput(
            f"the compressed PCD block expands to {got} bytes, not the {uncompressed} its "
            "size prefix claims; the file is corrupt"
        )


#: The identity VIEWPOINT (tx ty tz qw qx qy qz): points already in the sensor frame.
IDENTITY_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


def _in_sensor_frame(xyz: np.ndarray, viewpoint: Sequence[float]) -> np.ndarray:
    """(N, 3) float32 points of a PCD file in the frame of the sensor that took them.

    PCD's ``VIEWPOINT tx ty tz qw qx qy qz`` is the sensor's pose in the cloud's frame (PCL's
    ``sensor_origin_`` / ``sensor_orientation_``). Every range, normal and angle of incidence
    here is measured from the sensor at the origin, so a cloud written in another frame is
    brought back: p_sensor = R(q)ᵀ (p - t). The identity (the common case) costs nothing.
    """
    vp = np.asarray(viewpoint, dtype=np.float64)
    if vp.shape != (7,) or not np.all(np.isfinite(vp)):
        raise BadInput("the PCD VIEWPOINT must be 7 finite numbers: tx ty tz qw qx qy qz")
    if tuple(vp) == IDENTITY_VIEWPOINT:
        return xyz
    t, q = vp[:3], vp[3:]
    norm = float(np.linalg.norm(q))
    if not 0.5 < norm < 2.0:
        raise BadInput(
            f"the PCD VIEWPOINT quaternion (qw qx qy qz) has norm {norm:.3g}, not 1; write the "
            "sensor's orientation as a unit quaternion (identity: 1 0 0 0)"
        )
    # Imported here: the decoders stay free of the pipeline's imports (only a cloud written in
    # another frame needs it).
    from app.pipeline.geometry import quaternion_to_rotation

    rot = quaternion_to_rotation(*q)
    # Row vectors: (p - t) R is Rᵀ (p - t) for each point.
    out = ((xyz.astype(np.float64) - t) @ rot).astype(np.float32)
    # (0, 0, 0) is a no-return by this service's convention, whatever the frame: kept.
    out[~np.any(xyz != 0, axis=1)] = 0.0
    return out


def decode(
    body: memoryview,
    *,
    fields: Sequence[str] | None = None,
    max_points: int | None = None,
) -> Scan:
    """PCD bytes -> Scan.

    Args:
        body: a complete PCD file.
        fields: ignored (PCD names its fields).
        max_points: refuse more points than this (checked from the header).

    Returns:
        Scan with ``xyz`` (N, 3) float32 metres in the sensor's frame (a VIEWPOINT other
        than the identity is undone), ``intensity`` (N,) float32 as stored, other
        fields in ``extra`` as (N,) arrays of their PCD type, and a beam-major ``grid`` when the
        cloud is organised (HEIGHT > 1).

    Raises:
        BadInput: not PCD, invalid or lying header, missing fields, short data, no points.
        PayloadTooLarge: more than ``max_points`` points.
    """
    del fields  # self-describing format
    fp = io.BytesIO(body)
    meta, raw = _parse_header(fp)
    _check_data_size(body, fp.tell(), meta)
    check_point_count(meta.points, max_points, "the PCD header")

    if meta.data == Encoding.ASCII:
        fp = _with_single_spaces(body, fp.tell())
    fp.seek(0)
    try:
        cloud = PointCloud.from_fileobj(fp)  # type: ignore[arg-type]  # any binary file object
    except ValueError as exc:  # ascii values that are no numbers of their type, wrong columns
        raise BadInput(
            f"the PCD data could not be decoded ({describe_exception(exc)}); send {_EXPECTED}"
        ) from exc
    data = np.atleast_1d(cloud.pc_data)
    if data.shape != (meta.points,):
        raise BadInput(
            f"the PCD data holds {data.shape[0] if data.ndim else 1} points, not the "
            f"{meta.points} its header claims; the file is truncated or its header is wrong"
        )

    # Map the as-written names onto pypcd4's columns (padding '_' got random names).
    intensity = pick_intensity(name for name in raw if name != "_")
    assert intensity is not None  # _parse_header checked it
    columns: dict[str, str] = {}
    for name, stored, count in zip(raw, meta.fields, meta.count, strict=True):
        if name == "_":
            continue
        if count == 1:
            columns[name] = stored
        else:
            columns.update({f"{name}__{j:04d}": f"{stored}__{j:04d}" for j in range(count)})
    used = {"x", "y", "z", intensity}
    extra = {name: native(data[stored]) for name, stored in columns.items() if name not in used}
    grid = Grid(meta.height, meta.width, "beam-major") if meta.height > 1 else None
    return Scan(
        xyz=_in_sensor_frame(stack_xyz(data["x"], data["y"], data["z"]), meta.viewpoint),
        intensity=data[intensity].astype(np.float32),
        grid=grid,
        extra=extra,
    )


def _pcd_dtype(name: str, values: np.ndarray) -> np.dtype:
    """The PCD-storable dtype for an extra column (lossless or refused)."""
    dtype = values.dtype
    if dtype.kind == "b":
        return np.dtype(np.uint8)
    if dtype.kind == "f" and dtype.itemsize < 4:
        return np.dtype(np.float32)
    native_dtype = dtype.newbyteorder("=")
    if native_dtype in NUMPY_TYPE_TO_PCD_TYPE:
        return native_dtype
    raise InvalidParameter(
        f"extra field {name!r} has dtype {dtype}, which PCD cannot store; convert it to an "
        "integer or float array"
    )


def encode(scan: Scan) -> bytes:
    """Scan -> binary PCD bytes (float32 x, y, z, intensity, then every extra field).

    A beam-major grid is written as WIDTH = cols, HEIGHT = rows; any other scan (including a
    column-major grid, which PCD's row-major organisation cannot express without reordering
    the points) is written unorganised (HEIGHT 1) in its own point order.

    Raises:
        InvalidParameter: an extra field's name or dtype cannot be stored in PCD.
    """
    names = ["x", "y", "z", "intensity"]
    arrays = [scan.xyz[:, 0], scan.xyz[:, 1], scan.xyz[:, 2], scan.intensity]
    types: list[np.dtype] = [np.dtype(np.float32)] * 4
    for name, values in flat_extras(scan):
        if not _NAME.fullmatch(name) or name == "_" or name in names:
            raise InvalidParameter(
                f"field name {name!r} cannot be a PCD field (names must be unique words of "
                "letters, digits and '_'); rename it"
            )
        dtype = _pcd_dtype(name, values)
        names.append(name)
        arrays.append(np.asarray(values, dtype=dtype))
        types.append(dtype)
    cloud = PointCloud.from_points(arrays, names, types)
    grid = scan.grid
    if grid is not None and grid.order == "beam-major":
        # Organised: WIDTH = columns, HEIGHT = beams; row-major is the beam-major flat order.
        update = {"width": grid.cols, "height": grid.rows}
        cloud.metadata = cloud.metadata.model_copy(update=update)
    out = io.BytesIO()
    cloud.save(out, encoding=Encoding.BINARY)
    return out.getvalue()
