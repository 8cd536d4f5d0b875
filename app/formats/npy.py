"""NumPy ``.npy`` scans: an (N, C >= 4) numeric array or a structured (N,) array.

Plain arrays: columns are x, y, z, intensity (further columns are ignored) unless ``fields``
names every column. Structured arrays: fields ``x``, ``y``, ``z`` and an intensity field
(``intensity``, ``scalar_intensity`` or ``reflectance``); the other fields go to
``Scan.extra``. The header is validated with ``numpy.lib.format`` before anything is
allocated, because ``np.load`` on a file-like object allocates what the header claims.
Pickled object arrays are never loaded.
"""

from __future__ import annotations

import io
import math
import tokenize
from collections.abc import Sequence

import numpy as np

from app.errors import BadInput, InvalidParameter
from app.formats._common import (
    DEFAULT_FIELDS,
    IGNORED_FIELD,
    REQUIRED_FIELDS,
    check_no_trailing_data,
    check_point_count,
    describe_exception,
    native,
    parse_fields,
    pick_intensity,
    quoted,
    stack_xyz,
)
from app.scan import Scan

_NUMERIC_KINDS = "fiu"
#: What numpy's header reader raises on a malformed header (checked on mutated and hand-made
#: headers): ValueError (wrong magic, short file, not a dict, wrong keys, bad shape or descr,
#: undecodable text), SyntaxError (``ast.literal_eval`` of a header that is no literal) and
#: tokenize.TokenError (numpy re-tokenises a 1.0/2.0 header that failed to parse, in case it
#: came from Python 2, and unbalanced brackets fail there).
_BAD_HEADER = (ValueError, SyntaxError, tokenize.TokenError)
_EXPECTED = "an (N, >=4) float array or a structured array with fields x, y, z, intensity"


def _read_header(fp: io.BytesIO) -> tuple[tuple[int, ...], np.dtype]:
    """Parse the NPY magic and header at the start of ``fp``; return (shape, dtype)."""
    try:
        version = np.lib.format.read_magic(fp)
    except ValueError as exc:
        raise BadInput(
            "the body is not an NPY file (it does not start with the \\x93NUMPY magic); "
            f"send {_EXPECTED} saved with numpy.save"
        ) from exc
    try:
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fp)
        elif version in ((2, 0), (3, 0)):
            # 3.0 only differs from 2.0 by a UTF-8 (not latin-1) header: the shape and the
            # item size, all we check here, parse the same; np.load decodes the names properly.
            shape, _, dtype = np.lib.format.read_array_header_2_0(fp)
        else:
            raise BadInput(
                f"NPY format version {version[0]}.{version[1]} is not supported; "
                "save the array with numpy.save (versions 1.0 to 3.0)"
            )
    except BadInput:
        raise
    except _BAD_HEADER as exc:
        raise BadInput(
            f"the NPY header is invalid ({describe_exception(exc)}); send {_EXPECTED} "
            "saved with numpy.save"
        ) from exc
    return tuple(shape), dtype


def _check_dtype(shape: tuple[int, ...], dtype: np.dtype, fields: Sequence[str] | None) -> int:
    """Validate shape and dtype from the header alone; return the number of points."""
    if dtype.hasobject:
        raise BadInput(
            f"NPY arrays of Python objects are refused (pickles are never loaded); send {_EXPECTED}"
        )
    if any(d < 0 for d in shape):
        raise BadInput(
            f"the NPY header claims a negative dimension in shape {shape}; the file is corrupt"
        )
    if dtype.names is not None:
        if len(shape) != 1:
            raise BadInput(
                f"a structured NPY array must be one-dimensional (N,), got shape {shape}; "
                "save one record per point"
            )
        _structured_intensity(dtype)
        return shape[0]
    if dtype.kind not in _NUMERIC_KINDS or len(shape) != 2:
        raise BadInput(f"the NPY array has shape {shape} and dtype {dtype}; send {_EXPECTED}")
    if fields is not None:
        if len(fields) != shape[1]:
            raise InvalidParameter(
                f"fields names {len(fields)} columns but the NPY array has {shape[1]}; name "
                "every column (use '_' for columns to ignore)"
            )
    elif shape[1] < len(DEFAULT_FIELDS):
        raise BadInput(
            f"the NPY array has {shape[1]} columns, fewer than the 4 needed "
            f"(x, y, z, intensity); send {_EXPECTED}"
        )
    return shape[0]


def decode(
    body: memoryview,
    *,
    fields: Sequence[str] | None = None,
    max_points: int | None = None,
) -> Scan:
    """NPY bytes -> Scan.

    Args:
        body: a complete ``.npy`` file.
        fields: for plain 2-D arrays, the name of every column (``_`` skips one); ignored for
            structured arrays, whose names come from the file.
        max_points: refuse more points than this (checked from the header).

    Returns:
        Scan with ``xyz`` (N, 3) float32 metres, ``intensity`` (N,) float32 as stored; other
        named columns / structured fields in ``extra`` ((N, ...) in the file's dtype, native
        byte order).

    Raises:
        BadInput: not NPY, corrupt or lying header, unsupported dtype/shape, no points.
        InvalidParameter: ``fields`` does not fit the array.
        PayloadTooLarge: more than ``max_points`` points.
    """
    names = parse_fields(fields) if fields is not None else None
    fp = io.BytesIO(body)
    shape, dtype = _read_header(fp)
    n = _check_dtype(shape, dtype, names)
    claimed = math.prod(shape) * dtype.itemsize
    available = body.nbytes - fp.tell()
    if claimed > available:
        raise BadInput(
            f"the NPY header claims shape {shape} of {dtype} ({claimed} bytes) but only "
            f"{available} bytes of data follow; the file is truncated or its header is wrong"
        )
    # numpy.save writes nothing after the data: more bytes mean a header that claims fewer
    # points than the body holds, and np.load would drop the rest of the scan silently.
    row_bytes = dtype.itemsize * (math.prod(shape[1:]) if len(shape) > 1 else 1)
    check_no_trailing_data(body[fp.tell() + claimed :], "NPY file",
                           f"shape {shape} array of {dtype}", row_bytes)
    check_point_count(n, max_points, "the NPY array")

    fp.seek(0)
    try:
        array = np.load(fp, allow_pickle=False)
    except ValueError as exc:  # the header passed the checks above: short or odd data only
        raise BadInput(
            f"the NPY body could not be read ({describe_exception(exc)}); send {_EXPECTED}"
        ) from exc
    if not isinstance(array, np.ndarray):
        raise BadInput(f"the body is not a single NPY array; send {_EXPECTED}")
    if array.dtype.names is not None:
        return _from_structured(array)
    return _from_columns(array, names)


def _from_columns(array: np.ndarray, names: tuple[str, ...] | None) -> Scan:
    """(N, C) numeric array -> Scan; without ``names`` the first four columns are x,y,z,I."""
    layout = names if names is not None else DEFAULT_FIELDS
    column = {name: i for i, name in enumerate(layout) if name != IGNORED_FIELD}
    ix, iy, iz = column["x"], column["y"], column["z"]
    # A view when x, y, z are adjacent; Scan casts to float32 only if the array is not.
    xyz = array[:, ix : ix + 3] if (iy, iz) == (ix + 1, ix + 2) else array[:, [ix, iy, iz]]
    extra = {name: array[:, i] for name, i in column.items() if name not in REQUIRED_FIELDS}
    return Scan(xyz=xyz, intensity=array[:, column["intensity"]], extra=extra)


def _structured_intensity(dtype: np.dtype) -> str:
    """Check a structured dtype has scalar numeric x, y, z, intensity; return the latter's name."""
    names = dtype.names or ()
    intensity_name = pick_intensity(names)
    missing = [name for name in ("x", "y", "z") if name not in names]
    if intensity_name is None:
        missing.append("intensity")
    if missing or intensity_name is None:
        raise BadInput(
            f"the structured NPY array lacks field(s) {', '.join(missing)} (it has "
            f"{', '.join(names) or 'none'}); send a structured array with fields x, y, z, "
            "intensity"
        )
    for name in ("x", "y", "z", intensity_name):
        sub = dtype[name]
        if sub.shape != () or sub.kind not in _NUMERIC_KINDS:
            raise BadInput(
                f"NPY field {name!r} has dtype {sub}; x, y, z and intensity must be scalar "
                "numbers (float32 preferred)"
            )
    for name in names:
        # The other fields travel with the points (``ring`` is read by the routing and the
        # projection): numbers only, as PLY and PCD can hold (a string ``ring`` was a 500).
        if dtype[name].base.kind not in _NUMERIC_KINDS + "b":
            raise BadInput(
                f"NPY field {quoted(name)} has dtype {dtype[name]}; every field must hold "
                "numbers (drop text, date or raw-byte fields before sending the scan)"
            )
    return intensity_name


def _from_structured(array: np.ndarray) -> Scan:
    """Structured (N,) array with x, y, z and an intensity alias -> Scan."""
    names = array.dtype.names or ()
    intensity_name = _structured_intensity(array.dtype)
    used = {"x", "y", "z", intensity_name}
    extra = {name: native(array[name]) for name in names if name not in used}
    return Scan(
        xyz=stack_xyz(array["x"], array["y"], array["z"]),
        intensity=array[intensity_name],
        extra=extra,
    )


def encode(scan: Scan) -> bytes:
    """Scan -> ``.npy`` bytes.

    Without extras: an (N, 4) float32 array x, y, z, intensity. With extras: a structured (N,)
    array with float32 x, y, z, intensity plus every extra field in its own dtype, so names
    and types survive a round trip.

    Raises:
        InvalidParameter: an extra field holds Python objects (NPY is written without pickles).
    """
    n = len(scan)
    array: np.ndarray
    if not scan.extra:
        array = np.empty((n, 4), dtype="<f4")
        array[:, :3] = scan.xyz
        array[:, 3] = scan.intensity
    else:
        descr: list[tuple[str, np.dtype, tuple[int, ...]]] = [
            (name, np.dtype("<f4"), ()) for name in REQUIRED_FIELDS
        ]
        for name, values in scan.extra.items():
            arr = np.asarray(values)
            if arr.dtype.hasobject:
                raise InvalidParameter(
                    f"extra field {name!r} holds Python objects, which NPY output cannot store "
                    "without pickling; convert it to a numeric array"
                )
            if name in REQUIRED_FIELDS:
                raise InvalidParameter(f"extra field {name!r} clashes with a scan column")
            descr.append((name, arr.dtype, arr.shape[1:]))
        array = np.empty(n, dtype=np.dtype(descr))
        array["x"], array["y"], array["z"] = scan.xyz[:, 0], scan.xyz[:, 1], scan.xyz[:, 2]
        array["intensity"] = scan.intensity
        for name, values in scan.extra.items():
            array[name] = values
    out = io.BytesIO()
    np.save(out, array, allow_pickle=False)
    return out.getvalue()
