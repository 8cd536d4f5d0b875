"""SemanticKITTI ``.label`` files: N little-endian uint32, one per point, in scan order.

The low 16 bits are the semantic id (RELLIS-3D ids), the high 16 bits the instance id.
Decoding keeps the raw values; :func:`semantic_ids` strips the instance.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.formats._common import as_byte_view, read_file

LabelArray = npt.NDArray[np.uint32]
#: The file extension and media type of label files and label responses.
LABEL_EXTENSION = ".label"
LABEL_MEDIA_TYPE = "application/octet-stream"
_U32 = np.dtype("<u4")


def decode_labels(
    body: bytes | bytearray | memoryview, *, n_points: int | None = None
) -> LabelArray:
    """Label bytes -> (N,) uint32 raw SemanticKITTI values (a view of ``body``, no copy).

    Args:
        body: N little-endian uint32.
        n_points: when given, the number of points of the scan these labels belong to.

    Raises:
        BadInput: empty body, or a size that is not a multiple of 4 bytes.
        InvalidParameter: N differs from ``n_points``.
    """
    view = as_byte_view(body)
    if view.nbytes == 0:
        raise BadInput("the label body is empty; send one little-endian uint32 per point")
    if view.nbytes % _U32.itemsize:
        raise BadInput(
            f"the label body is {view.nbytes} bytes, not a multiple of 4; send one "
            "little-endian uint32 per point (the last label is truncated)"
        )
    n = view.nbytes // _U32.itemsize
    if n_points is not None and n != n_points:
        raise InvalidParameter(
            f"got {n} labels for a scan of {n_points} points; send exactly one label per "
            "point, in the scan's point order"
        )
    labels = np.frombuffer(view, dtype=_U32)
    return labels.astype(np.uint32, copy=False)


def read_labels(path: str | os.PathLike[str], *, n_points: int | None = None) -> LabelArray:
    """Read a ``.label`` file -> (N,) uint32 (see :func:`decode_labels`).

    Raises:
        BadInput: the file is missing, unreadable or malformed.
        InvalidParameter: N differs from ``n_points``.
    """
    return decode_labels(read_file(path, "label file"), n_points=n_points)


def _as_label_array(labels: npt.ArrayLike) -> LabelArray:
    """Validate labels ((N,) non-negative integers < 2**32) -> (N,) little-endian uint32."""
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise InvalidParameter(f"labels must be a 1-D array (N,), got shape {arr.shape}")
    if arr.dtype.kind not in "biu":
        raise InvalidParameter(
            f"labels must be integers, got dtype {arr.dtype}; convert them with astype(uint32)"
        )
    if arr.size and arr.dtype.kind == "i" and int(arr.min()) < 0:
        raise InvalidParameter("labels must be non-negative (uint32)")
    if arr.size and arr.dtype.itemsize > 4 and int(arr.max()) > 0xFFFFFFFF:
        raise InvalidParameter("labels must fit in 32 bits (uint32)")
    return arr.astype(_U32, copy=False)


def encode_labels(labels: npt.ArrayLike) -> bytes:
    """(N,) integer labels -> N little-endian uint32 (4 N bytes).

    Raises:
        InvalidParameter: not 1-D, not integers, negative or wider than 32 bits.
    """
    return _as_label_array(labels).tobytes()


def write_labels(path: str | os.PathLike[str], labels: npt.ArrayLike) -> None:
    """Write (N,) labels as a ``.label`` file (see :func:`encode_labels`).

    Raises:
        InvalidParameter: bad labels, or the path cannot be written.
    """
    body = encode_labels(labels)
    p = Path(path)
    try:
        p.write_bytes(body)
    except OSError as exc:
        raise InvalidParameter(f"cannot write labels to {p}: {exc.strerror or exc}") from exc


def semantic_ids(labels: npt.ArrayLike) -> LabelArray:
    """(N,) raw labels -> (N,) uint32 semantic ids (``labels & 0xFFFF``, instance dropped).

    Raises:
        InvalidParameter: not 1-D non-negative integers.
    """
    return (_as_label_array(labels) & np.uint32(0xFFFF)).astype(np.uint32)
