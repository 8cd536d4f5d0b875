"""Limits on the sensor documents users upload: Ouster metadata JSON, Velodyne calibration YAML.

Both parsers recurse once per level of nesting: a 4 kB body of 2,000 nested ``[`` ends in
Python's RecursionError (an internal error) and 5,000 of them in YAML take PyYAML ~2 s first.
Real documents nest a few levels (the Ouster metadata 4, the ROS driver's YAML 3), so the
flow brackets are counted before parsing and anything deeper than :data:`MAX_NESTING` is
refused in one sentence; :func:`parse_guard` turns a RecursionError that gets past the count
(e.g. YAML block sequences ``- - - ...``) into the same refusal. :func:`check_strings` refuses
strings no sensor writes (over :data:`MAX_STRING_CHARS`, or with control characters) before
a native parser sees them.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from app.errors import InvalidParameter

#: Deepest nesting of brackets accepted in an uploaded sensor document.
MAX_NESTING = 32
#: Longest string (key or value) accepted in a parsed sensor document: the real Ouster
#: metadata files in ../shared/data hold none over 101 characters.
MAX_STRING_CHARS = 1024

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


def check_strings(doc: Any, what: str, max_chars: int = MAX_STRING_CHARS) -> None:
    """InvalidParameter when a key or string value of the parsed ``doc`` (the ``what``) is
    longer than ``max_chars`` or holds a control character: no sensor writes either, and the
    native parsers they reach were never meant for them (ouster-sdk crashes the process on a
    30,000-character ``prod_line``). ``doc`` nests at most :data:`MAX_NESTING` levels
    (:func:`check_nesting` first)."""
    stack: list[tuple[Any, str]] = [(doc, "")]
    while stack:
        node, path = stack.pop()
        if isinstance(node, dict):
            for key, value in node.items():
                at = f"{path}.{key}" if path else str(key)
                _check_string(str(key), at, what, max_chars)
                stack.append((value, at))
        elif isinstance(node, list):
            stack.extend((v, f"{path}[{i}]") for i, v in enumerate(node))
        elif isinstance(node, str):
            _check_string(node, path, what, max_chars)


def _check_string(text: str, path: str, what: str, max_chars: int) -> None:
    shown = path if len(path) <= 60 else path[:57] + "..."
    if len(text) > max_chars:
        raise InvalidParameter(
            f"the {what} holds a string of {len(text)} characters at {shown!a}; a sensor's "
            f"document has none over {max_chars}: send the file as the sensor wrote it"
        )
    if any(ord(c) < 32 or ord(c) == 127 for c in text):
        raise InvalidParameter(
            f"the {what} holds a control character at {shown!a}; send the file as the "
            "sensor wrote it"
        )


@contextmanager
def parse_guard(what: str) -> Iterator[None]:
    """Parse ``what`` inside this block: a RecursionError becomes InvalidParameter."""
    try:
        yield
    except RecursionError:
        raise _too_deep(what) from None
