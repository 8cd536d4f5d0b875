"""KITTI-style ``.bin`` scans: headerless rows of little-endian float32.

The default row is x, y, z, intensity (16 bytes); ``fields`` names other layouts, e.g.
``x,y,z,intensity,ring`` for a nuScenes sweep or ``x,y,z,intensity,_`` to skip a column.
Decoding is zero-copy: the returned arrays are (read-only when the body is ``bytes``) views of
the body, so a 2 MiB OS1-64 scan decodes in microseconds.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from app.errors import BadInput
from app.formats._common import (
    IGNORED_FIELD,
    REQUIRED_FIELDS,
    check_point_count,
    parse_fields,
)
from app.scan import Scan

_FLOAT = np.dtype("<f4")


def decode(
    body: memoryview,
    *,
    fields: Sequence[str] | None = None,
    max_points: int | None = None,
) -> Scan:
    """Rows of float32 -> Scan, without copying.

    Args:
        body: flat bytes, N rows of ``len(fields)`` little-endian float32.
        fields: column names of a row (default x, y, z, intensity); ``_`` skips a column.
        max_points: refuse more points than this (checked from the size, before decoding).

    Returns:
        Scan whose ``xyz`` (N, 3) float32 metres and ``intensity`` (N,) float32 are views of
        ``body`` when x, y, z are adjacent columns in that order (the usual case); other named
        columns go to ``extra`` as (N,) float32 views.

    Raises:
        InvalidParameter: bad ``fields``.
        BadInput: empty body or a size that is not a whole number of rows.
        PayloadTooLarge: more than ``max_points`` rows.
    """
    names = parse_fields(fields)
    row_bytes = _FLOAT.itemsize * len(names)
    n_bytes = body.nbytes
    layout = ",".join(names)
    if len(layout) > 80:  # echoed in the messages below: one sentence, not a page
        layout = layout[:77] + "..."
    if n_bytes == 0:
        raise BadInput(
            f"the scan has no points: the body is empty; send little-endian float32 rows of "
            f"{layout}"
        )
    if n_bytes % row_bytes:
        raise BadInput(
            f"the body is {n_bytes} bytes, not a whole number of {row_bytes}-byte rows "
            f"({len(names)} float32 fields {layout}): the last row is truncated "
            f"({n_bytes % row_bytes} bytes left over); send complete rows or fix fields="
        )
    n = n_bytes // row_bytes
    check_point_count(n, max_points, "the body")

    rows = np.frombuffer(body, dtype=_FLOAT).reshape(n, len(names))
    column = {name: i for i, name in enumerate(names) if name != IGNORED_FIELD}
    ix, iy, iz = column["x"], column["y"], column["z"]
    # Adjacent x, y, z: a strided view (zero-copy). Otherwise (e.g. y,x,z) a (N, 3) view is
    # impossible, so they are gathered.
    xyz = rows[:, ix : ix + 3] if (iy, iz) == (ix + 1, ix + 2) else rows[:, [ix, iy, iz]]
    intensity = rows[:, column["intensity"]]
    extra = {name: rows[:, i] for name, i in column.items() if name not in REQUIRED_FIELDS}
    return Scan(xyz=xyz, intensity=intensity, extra=extra)


def encode(scan: Scan) -> bytes:
    """Scan -> N rows of little-endian float32 x, y, z, intensity (16 N bytes).

    ``scan.extra`` is not written: a ``.bin`` carries exactly the four KITTI columns.
    """
    rows = np.empty((len(scan), 4), dtype=_FLOAT)
    rows[:, :3] = scan.xyz
    rows[:, 3] = scan.intensity
    return rows.tobytes()
