"""Scan and label codecs, and the registry that picks one by media type or file extension.

Formats: ``kitti`` (``.bin``, ``application/octet-stream``: headerless float32 rows),
``npy`` (``.npy``, ``application/x-npy``), ``ply`` (``.ply``, ``application/x-ply``, binary or
ascii), ``pcd`` (``.pcd``, ``application/x-pcd``). Every decoder returns an
:class:`app.scan.Scan` and raises only :mod:`app.errors` exceptions: malformed data is
``BadInput``, a wrong parameter ``InvalidParameter``, too many points ``PayloadTooLarge``, an
unknown type or extension ``UnsupportedMediaType``.

Only the client's faults are domain errors. Each decoder turns the library exceptions that
mean "this file is malformed" into ``BadInput`` where it calls the library, and only those (each
call site lists them). Anything else — a decoder bug, a MemoryError — is
:class:`DecoderFailure`, an internal error (HTTP 500 with the request id only, counted as
``lidarseg_errors_total{kind="decoder_failure"}``), never a 400 that blames the client.

Non-finite coordinates and intensities (NaN, inf, 1e30) are data, decoded as they are; the
pipeline gives such points label 0.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

from app.errors import BadInput, InvalidParameter, LidarSegError, UnsupportedMediaType
from app.formats import kitti, npy, pcd, ply
from app.formats._common import (
    DEFAULT_FIELDS,
    INTENSITY_ALIASES,
    KNOWN_FIELDS,
    as_byte_view,
    quoted,
    read_file,
)
from app.formats.labels import (
    LABEL_EXTENSION,
    LABEL_MEDIA_TYPE,
    decode_labels,
    encode_labels,
    read_labels,
    semantic_ids,
    write_labels,
)
from app.scan import Scan

__all__ = [
    "DEFAULT_FIELDS",
    "EXTENSIONS",
    "INTENSITY_ALIASES",
    "KNOWN_FIELDS",
    "LABEL_EXTENSION",
    "LABEL_MEDIA_TYPE",
    "MEDIA_TYPES",
    "MEDIA_TYPE_ALIASES",
    "DecoderFailure",
    "decode_labels",
    "decode_scan",
    "encode_labels",
    "encode_scan",
    "format_for_media_type",
    "format_for_path",
    "media_type_for_format",
    "media_type_for_path",
    "read_labels",
    "read_scan",
    "semantic_ids",
    "write_labels",
    "write_scan",
]

#: Canonical media types -> format name.
MEDIA_TYPES: dict[str, str] = {
    "application/octet-stream": "kitti",
    "application/x-npy": "npy",
    "application/x-ply": "ply",
    "application/x-pcd": "pcd",
}
#: Other spellings clients send for the same formats (accepted, never produced).
MEDIA_TYPE_ALIASES: dict[str, str] = {
    "application/npy": "npy",
    "application/x-numpy": "npy",
    "application/ply": "ply",
    "application/pcd": "pcd",
}
#: File extensions (lower case, with the dot) -> format name.
EXTENSIONS: dict[str, str] = {".bin": "kitti", ".npy": "npy", ".ply": "ply", ".pcd": "pcd"}

_FORMAT_MEDIA_TYPE: dict[str, str] = {fmt: mt for mt, fmt in MEDIA_TYPES.items()}
_DECODERS: dict[str, Callable[..., Scan]] = {
    "kitti": kitti.decode,
    "npy": npy.decode,
    "ply": ply.decode,
    "pcd": pcd.decode,
}


def format_for_media_type(media_type: str) -> str:
    """Format name for a Content-Type value (parameters such as ``; charset=`` ignored).

    Raises:
        UnsupportedMediaType: unknown type; the message lists the supported ones.
    """
    essence = (media_type or "").split(";", 1)[0].strip().lower()
    fmt = MEDIA_TYPES.get(essence) or MEDIA_TYPE_ALIASES.get(essence)
    if fmt is None:
        what = f"unsupported content type {quoted(essence)}" if essence else "no content type given"
        raise UnsupportedMediaType(f"{what}; send the scan as one of {', '.join(MEDIA_TYPES)}")
    return fmt


def format_for_path(path: str | os.PathLike[str]) -> str:
    """Format name for a file path, by its (case-insensitive) extension.

    Raises:
        UnsupportedMediaType: unknown extension; the message lists the supported ones.
    """
    suffix = Path(path).suffix.lower()
    fmt = EXTENSIONS.get(suffix)
    if fmt is None:
        raise UnsupportedMediaType(
            f"cannot tell the scan format of {Path(path).name!r} from its extension; use one "
            f"of {', '.join(EXTENSIONS)}"
        )
    return fmt


def media_type_for_format(fmt: str) -> str:
    """Canonical media type of a format name (``"ply"`` -> ``application/x-ply``)."""
    try:
        return _FORMAT_MEDIA_TYPE[fmt]
    except KeyError:
        raise UnsupportedMediaType(
            f"unknown scan format {fmt!r}; use one of {', '.join(_FORMAT_MEDIA_TYPE)}"
        ) from None


def media_type_for_path(path: str | os.PathLike[str]) -> str:
    """Canonical media type for a file path (``scan.ply`` -> ``application/x-ply``).

    Raises:
        UnsupportedMediaType: unknown extension.
    """
    return _FORMAT_MEDIA_TYPE[format_for_path(path)]


class DecoderFailure(RuntimeError):
    """A decoder failed for a reason that is not the body's fault (a bug, memory exhausted).

    Not a domain error: the HTTP layer answers 500 with the request id only and logs the
    cause (``__cause__``); ``error_kind`` is the ``kind`` label of the error counter.
    """

    error_kind = "decoder_failure"

    def __init__(self, fmt: str) -> None:
        super().__init__(f"the {fmt} decoder failed")
        self.fmt = fmt

    def __reduce__(self) -> tuple[type[DecoderFailure], tuple[str]]:
        # Rebuilt from the format, not the message (a pipeline slot may pickle it).
        return DecoderFailure, (self.fmt,)


def _decode(
    body: bytes | bytearray | memoryview,
    fmt: str,
    fields: Sequence[str] | None,
    max_points: int | None,
) -> Scan:
    view = as_byte_view(body)
    try:
        return _DECODERS[fmt](view, fields=fields, max_points=max_points)
    except LidarSegError:
        raise
    except Exception as exc:
        # Every library exception that means "malformed file" became BadInput at its call
        # site; what is left is ours (or the machine's), so it must not be blamed on the client.
        raise DecoderFailure(fmt) from exc


def decode_scan(
    body: bytes | bytearray | memoryview,
    media_type: str,
    *,
    fields: Sequence[str] | None = None,
    max_points: int | None = None,
) -> Scan:
    """Decode one scan from bytes.

    Args:
        body: the whole request body or file content.
        media_type: Content-Type (see :data:`MEDIA_TYPES`; parameters are ignored).
        fields: row layout for headerless data (KITTI rows, plain NPY arrays), e.g.
            ``("x", "y", "z", "intensity", "ring")`` or ``"x,y,z,intensity,_"``; must include
            x, y, z, intensity. Self-describing formats (PLY, PCD, structured NPY) ignore it.
        max_points: refuse scans with more points (checked before decoding when possible).

    Returns:
        Scan: ``xyz`` (N, 3) float32 metres, ``intensity`` (N,) float32 in the file's units,
        ``extra`` other named per-point fields, ``grid`` for organised PCD. KITTI decoding is
        zero-copy: the arrays are views of ``body`` (read-only when ``body`` is ``bytes``).

    Raises:
        UnsupportedMediaType, BadInput, InvalidParameter, PayloadTooLarge.
    """
    return _decode(body, format_for_media_type(media_type), fields, max_points)


def read_scan(
    path: str | os.PathLike[str],
    *,
    fields: Sequence[str] | None = None,
    max_points: int | None = None,
) -> Scan:
    """Read one scan file, its format chosen by extension (see :func:`decode_scan`).

    Raises:
        BadInput: the file is missing, unreadable or malformed.
        UnsupportedMediaType: unknown extension.
        InvalidParameter, PayloadTooLarge: as :func:`decode_scan`.
    """
    p = Path(path)
    if not p.exists():
        raise BadInput(f"no such file: {p}")
    fmt = format_for_path(p)
    return _decode(read_file(p, "scan file"), fmt, fields, max_points)


def _encode(scan: Scan, fmt: str, ascii: bool) -> bytes:
    if ascii and fmt != "ply":
        raise InvalidParameter(
            f"ascii output is only available for PLY, not {fmt}; use application/x-ply or a "
            ".ply path, or drop ascii"
        )
    if fmt == "kitti":
        return kitti.encode(scan)
    if fmt == "npy":
        return npy.encode(scan)
    if fmt == "ply":
        return ply.encode(scan, ascii=ascii)
    return pcd.encode(scan)


def encode_scan(scan: Scan, media_type: str, *, ascii: bool = False) -> bytes:
    """Encode a scan for ``media_type``.

    KITTI writes float32 x, y, z, intensity rows only (``extra`` is dropped); NPY, PLY and PCD
    also write every extra field. PCD keeps a beam-major grid (WIDTH x HEIGHT); no other format
    stores the grid. ``ascii=True`` is only valid for PLY.

    Raises:
        UnsupportedMediaType: unknown type.
        InvalidParameter: ``ascii`` for a non-PLY type, or an extra field the format cannot
            store.
    """
    return _encode(scan, format_for_media_type(media_type), ascii)


def write_scan(path: str | os.PathLike[str], scan: Scan, *, ascii: bool = False) -> None:
    """Write a scan file, its format chosen by extension (see :func:`encode_scan`).

    Raises:
        UnsupportedMediaType: unknown extension.
        InvalidParameter: as :func:`encode_scan`, or the path cannot be written.
    """
    p = Path(path)
    body = _encode(scan, format_for_path(p), ascii)
    try:
        p.write_bytes(body)
    except OSError as exc:
        raise InvalidParameter(f"cannot write scan to {p}: {exc.strerror or exc}") from exc
