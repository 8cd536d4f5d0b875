"""Scratch arrays reused from scan to scan, one set per pipeline slot (one per thread at a time).

Every per-scan stage (the organised normals in :mod:`app.pipeline.geometry`, the fused
features and smoothing in :mod:`app.pipeline.features` / :mod:`app.pipeline.fused`) takes its
temporaries that do not escape the call from here: fresh multi-megabyte numpy arrays cost page
faults on every scan (measured ~25 % of the organised normals' time). Users take distinct
buffer names (a nested call in the same thread gets the same set).
"""

from __future__ import annotations

import contextlib
import math
import threading
from collections.abc import Iterator

import numpy as np


class Scratch:
    """Scratch arrays reused from scan to scan for values that do not escape a call: fresh
    large numpy temporaries cost page faults on every scan. Buffers are kept with 25 %
    headroom, so that scans with a few more rows than the last one reuse them too."""

    def __init__(self) -> None:
        self._bufs: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
        """A C-contiguous array of ``shape`` and ``dtype`` (uninitialised)."""
        size = math.prod(shape)
        buf = self._bufs.get(name)
        if buf is None or buf.dtype != np.dtype(dtype) or buf.size < size:
            buf = np.empty(size + size // 4, dtype=dtype)
            self._bufs[name] = buf
        return buf[:size].reshape(shape)


_POOL: list[Scratch] = []
_POOL_LOCK = threading.Lock()
#: Scratch sets kept between calls (bounds memory under concurrency: ~20 MB each for OS1-64).
#: The server sets it to its number of pipeline slots (:func:`set_pool_size`): the sets belong
#: to the slots, so memory does not grow with the number of clients or threads.
_POOL_MAX = 2
_HELD = threading.local()


def set_pool_size(n: int) -> None:
    """Keep at most ``n`` (>= 1) scratch sets between calls: one per pipeline slot (a call
    beyond them still gets a set, which is dropped afterwards)."""
    global _POOL_MAX
    if n < 1:
        raise ValueError("the scratch pool needs at least one set")
    with _POOL_LOCK:
        _POOL_MAX = int(n)
        del _POOL[_POOL_MAX:]


@contextlib.contextmanager
def scratch() -> Iterator[Scratch]:
    """A scratch set for the duration of one call, thread-safe: a thread holds one set at a
    time, and calls nested inside it get the same set (so nested users take distinct
    names), other threads other sets."""
    held: Scratch | None = getattr(_HELD, "ws", None)
    if held is not None:
        yield held
        return
    with _POOL_LOCK:
        ws = _POOL.pop() if _POOL else Scratch()
    _HELD.ws = ws
    try:
        yield ws
    finally:
        _HELD.ws = None
        with _POOL_LOCK:
            if len(_POOL) < _POOL_MAX:
                _POOL.append(ws)
