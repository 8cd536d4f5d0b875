"""Pieces every scan codec shares: field-name rules, body views, point-count checks.

Nothing here knows a file format; the per-format modules (``kitti``, ``npy``, ``ply``, ``pcd``)
build on these so that every format answers the same mistakes with the same sentence.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np

from app.errors import BadInput, InvalidParameter, PayloadTooLarge
from app.scan import Scan

#: Columns every scan must carry, in the default KITTI row order.
REQUIRED_FIELDS: tuple[str, ...] = ("x", "y", "z", "intensity")
DEFAULT_FIELDS: tuple[str, ...] = REQUIRED_FIELDS
#: A ``fields=`` entry naming a column to skip (padding, unused channels).
IGNORED_FIELD = "_"
#: Names a ``fields=`` row layout may use (``_`` = ignored column).
KNOWN_FIELDS: frozenset[str] = frozenset(
    {
        "x",
        "y",
        "z",
        "intensity",
        "ring",
        "time",
        "t",
        "timestamp",
        "reflectivity",
        "ambient",
        "range",
        "label",
        IGNORED_FIELD,
    }
)
#: Property names self-describing formats (PLY, PCD, structured NPY) may use for intensity,
#: highest priority first: CloudCompare writes ``scalar_intensity``, some tools ``reflectance``.
INTENSITY_ALIASES: tuple[str, ...] = ("intensity", "scalar_intensity", "reflectance")


def as_byte_view(body: bytes | bytearray | memoryview) -> memoryview:
    """A flat, C-contiguous, unsigned-byte view of ``body`` (no copy unless it is strided).

    Raises:
        TypeError: ``body`` is not a bytes-like object (a programming error, not bad input).
    """
    if isinstance(body, str):
        raise TypeError("scan and label bodies must be bytes-like, not str")
    view = memoryview(body)
    if not view.c_contiguous:
        # Only a strided memoryview lands here; a copy is the only way to get flat bytes.
        view = memoryview(view.tobytes())
    if view.format != "B" or view.ndim != 1:
        view = view.cast("B")
    return view


def parse_fields(fields: Sequence[str] | str | None) -> tuple[str, ...]:
    """Validate a row layout (``fields=x,y,z,intensity,ring``) and return its names.

    Names are case-insensitive and may be given as one comma-separated string. ``_`` marks a
    column to ignore and may repeat; every other name must be in :data:`KNOWN_FIELDS`, appear
    once, and x, y, z and intensity must all be present.

    Raises:
        InvalidParameter: empty, unknown, duplicate or missing names.
    """
    if fields is None:
        return DEFAULT_FIELDS
    raw = fields.split(",") if isinstance(fields, str) else list(fields)
    names = tuple(str(name).strip().lower() for name in raw)
    if not names or all(not name for name in names):
        raise InvalidParameter(
            "fields is empty; name every float32 column of a row, e.g. x,y,z,intensity"
        )
    seen: set[str] = set()
    for name in names:
        if name not in KNOWN_FIELDS:
            known = ", ".join(sorted(KNOWN_FIELDS - {IGNORED_FIELD}))
            raise InvalidParameter(
                f"unknown field {quoted(name)} in fields; use one of {known}, or '_' for a column "
                "to ignore"
            )
        if name != IGNORED_FIELD and name in seen:
            raise InvalidParameter(
                f"field {quoted(name)} appears more than once in fields; name each column once "
                "(use '_' for columns to ignore)"
            )
        seen.add(name)
    missing = [name for name in REQUIRED_FIELDS if name not in seen]
    if missing:
        raise InvalidParameter(
            f"fields must include x, y, z and intensity; missing {', '.join(missing)}"
        )
    return names


def check_point_count(n: int, max_points: int | None, what: str) -> None:
    """Refuse negative, zero and over-limit point counts (``what`` names the source).

    Raises:
        BadInput: ``n`` < 0 (a corrupt header) or ``n`` == 0 (the scan has no points).
        PayloadTooLarge: ``n`` > ``max_points``.
    """
    if n < 0:
        raise BadInput(f"{what} claims a negative number of points ({n}); the file is corrupt")
    if n == 0:
        raise BadInput(f"the scan has no points ({what} holds 0 points); send at least one point")
    if max_points is not None and n > max_points:
        raise PayloadTooLarge(
            f"the scan has {n} points, more than the limit of {max_points}; send a smaller scan"
        )


def check_no_trailing_data(rest: memoryview | bytes, what: str, declared: str,
                           row_bytes: int) -> None:
    """Refuse bytes after the data a header declares, unless they are whitespace shorter than
    one row (a final newline some writers add): a header that claims fewer points than the
    body holds would otherwise lose the rest of the scan without a word, and rows whose bytes
    happen to be blanks (float32 0x20202020 is 1.4e-19) are rows all the same. ``what``: the
    format ("binary PLY"); ``declared``: what the header claims ("30000 vertices");
    ``row_bytes``: the size of one point's row."""
    n = len(rest)
    if n >= max(1, min(row_bytes, 4096)) or (n and bytes(rest).strip()):
        raise BadInput(
            f"the {what} holds {n} bytes after the {declared} its header declares; "
            "the header's point count is wrong (set it to the number of points in the file)"
        )


def pick_intensity(names: Iterable[str]) -> str | None:
    """The first of :data:`INTENSITY_ALIASES` present in ``names``, or None."""
    present = set(names)
    for alias in INTENSITY_ALIASES:
        if alias in present:
            return alias
    return None


def native(values: np.ndarray) -> np.ndarray:
    """``values`` as a C-contiguous array in native byte order (a copy only when needed)."""
    dtype = values.dtype
    if not dtype.isnative:
        dtype = dtype.newbyteorder("=")
    return np.ascontiguousarray(values, dtype=dtype)


def stack_xyz(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Three (N,) numeric columns -> (N, 3) float32 (metres), one allocation."""
    xyz = np.empty((x.shape[0], 3), dtype=np.float32)
    xyz[:, 0] = x
    xyz[:, 1] = y
    xyz[:, 2] = z
    return xyz


def flat_extras(scan: Scan) -> list[tuple[str, np.ndarray]]:
    """``scan.extra`` as (name, (N,) array) columns, for formats with scalar fields only.

    A multi-column field ``f`` of shape (N, k, ...) becomes ``f__0000`` ... (the naming pypcd4
    uses for PCD fields with COUNT > 1), so it survives a PLY or PCD round trip column-wise.
    """
    columns: list[tuple[str, np.ndarray]] = []
    for name, values in scan.extra.items():
        arr = np.asarray(values)
        if arr.ndim <= 1:
            columns.append((name, arr.reshape(len(scan))))
            continue
        flat = arr.reshape(arr.shape[0], -1)
        columns.extend((f"{name}__{j:04d}", flat[:, j]) for j in range(flat.shape[1]))
    return columns


def quoted(value: object, limit: int = 48) -> str:
    """``repr(value)`` cut to ``limit`` characters, for echoing user input inside a message.

    A 5,000-character sensor name or field name must not turn a one-sentence error into a page.
    """
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 4]}...{text[-1]}"


_SENTENCE_BREAK = re.compile(r"[.!?]\s+(?=[A-Z])")


def as_clause(text: str) -> str:
    """A library's message as one clause to embed in our sentence.

    ``"Failed to decompress data. Expected 160."`` -> ``"Failed to decompress data; expected
    160"``: error bodies are one sentence (SPEC), so inner sentence breaks become semicolons
    and the final full stop goes.
    """
    text = _SENTENCE_BREAK.sub(lambda m: "; ", text.strip())
    text = re.sub(r";\s+([A-Z])(?=[a-z])", lambda m: "; " + m.group(1).lower(), text)
    return text.rstrip(".!? ")


def describe_exception(exc: BaseException) -> str:
    """The first line of a library's error message as a clause for one of our sentences."""
    text = str(exc).strip().splitlines()
    first = as_clause(text[0]) if text else ""
    first = first or type(exc).__name__
    return first if len(first) <= 200 else first[:197] + "..."


#: The largest file the CLI and the client read as one scan or label file (the service takes
#: 64 MiB bodies by default; an ascii PLY of 2M points is ~60 MB).
MAX_FILE_BYTES = 1 << 30


def read_file(path: str | os.PathLike[str], what: str, max_bytes: int = MAX_FILE_BYTES) -> bytes:
    """The bytes of the regular file ``path`` (``what`` names it in messages: "scan file").

    A device (``/dev/zero``: every byte of memory), a FIFO (blocks until a writer comes, maybe
    never), a folder or a file over ``max_bytes`` is refused before it is opened; a file that
    grows past ``max_bytes`` while it is read is refused too.

    Raises:
        BadInput: missing, not a regular file, or unreadable. PayloadTooLarge: too large.
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise BadInput(f"no such file: {p}") from None
    except OSError as exc:
        raise BadInput(f"cannot read {what} {p}: {exc.strerror or exc}") from exc
    if not stat.S_ISREG(st.st_mode):
        kind = ("a folder" if stat.S_ISDIR(st.st_mode)
                else "not a regular file (a device, FIFO or socket)")
        raise BadInput(f"{what} {p} is {kind}; pass a file")
    too_large = PayloadTooLarge(f"{what} {p} is larger than {max_bytes >> 20} MiB, more than one "
                                "scan holds")
    if st.st_size > max_bytes:
        raise too_large
    try:
        with p.open("rb") as f:
            body = f.read(max_bytes + 1)
    except OSError as exc:
        raise BadInput(f"cannot read {what} {p}: {exc.strerror or exc}") from exc
    if len(body) > max_bytes:
        raise too_large
    return body
