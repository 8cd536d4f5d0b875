"""Limits on the sensor documents users upload: Ouster metadata JSON, Velodyne calibration YAML.

Both parsers recurse once per level of nesting: a 4 kB body of 2,000 nested ``[`` ends in
Python's RecursionError (an internal error) and 5,000 of them in YAML take PyYAML ~2 s first.
Real documents nest a few levels (the Ouster metadata 4, the ROS driver's YAML 3), so the
flow brackets are counted before parsing and anything deeper than :data:`MAX_NESTING` is
refused in one sentence; :func:`parse_guard` turns a RecursionError that gets past the count
(e.g. YAML block sequences ``- - - ...``) into the same refusal.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np

from app.errors import InvalidParameter

#: Deepest nesting of brackets accepted in an uploaded sensor document.
MAX_NESTING = 32

_OPEN = np.frombuffer(b"[{", dtype=np.uint8)
_CLOSE = np.frombuffer(b"]}", dtype=np.uint8)


def nesting_depth(text: str | bytes) -> int:
    """Deepest nesting of ``[``/``{`` in ``text`` (brackets inside strings count too: an
    upper bound of the document's depth)."""
    raw = text.encode("utf-8", "replace") if isinstance(text, str) else text
    b = np.frombuffer(raw, dtype=np.uint8)
    if b.size == 0:
        return 0
    step = np.isin(b, _OPEN).astype(np.int32) - np.isin(b, _CLOSE).astype(np.int32)
    return int(np.cumsum(step).max(initial=0))


def _too_deep(what: str) -> InvalidParameter:
    return InvalidParameter(
        f"the {what} nests more than {MAX_NESTING} levels deep; send the file as the sensor "
        "or its driver wrote it"
    )


def check_nesting(text: str | bytes, what: str) -> None:
    """InvalidParameter when ``text`` (the ``what``, e.g. "Ouster metadata") nests deeper than
    :data:`MAX_NESTING`."""
    if nesting_depth(text) > MAX_NESTING:
        raise _too_deep(what)


@contextmanager
def parse_guard(what: str) -> Iterator[None]:
    """Parse ``what`` inside this block: a RecursionError becomes InvalidParameter."""
    try:
        yield
    except RecursionError:
        raise _too_deep(what) from None
