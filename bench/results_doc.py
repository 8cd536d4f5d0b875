"""Reading the benchmark's result document (shared by ``bench.run`` and ``bench.overload``)."""

from __future__ import annotations

from typing import Any


def lookup(doc: dict[str, Any], path: str) -> Any:
    """The value at dotted ``path`` (e.g. ``"http.os1_default.p50"``) of ``doc``, None if any
    key is missing."""
    cur: Any = doc
    for key in path.split("."):
        if not isinstance(cur, dict) or key not in cur:
            return None
        cur = cur[key]
    return cur
