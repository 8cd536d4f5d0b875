"""Per-scan statistics of a fit kept on disk, so a killed fit restarted with the same
arguments picks up where it stopped.

Entries are keyed by what determines them: the scan's and labels' content, the fit plan (the
profile, its calibration, the feature and model settings, the folds) and, for scores, the
models that scored them. Each entry is one ``.npz`` (numpy arrays only, read with
``allow_pickle=False``), written to a temporary name and renamed, so a kill never leaves a
torn entry: an entry is there whole or not at all.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np


def cache_key(*parts: str) -> str:
    """sha256 hex of the parts (each a string; order matters)."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode())
        h.update(b"\0")
    return h.hexdigest()


def json_array(obj: Any) -> np.ndarray:
    """A JSON-able object as a uint8 array (to store beside numeric arrays)."""
    return np.frombuffer(json.dumps(obj, sort_keys=True).encode(), dtype=np.uint8)


def array_json(a: np.ndarray) -> Any:
    return json.loads(bytes(np.asarray(a, dtype=np.uint8)).decode())


class FitCache:
    """A folder of per-scan entries (``<root>/<key[:2]>/<key>.npz``).

    ``hits`` / ``writes`` count this process's reuses and new entries (the fit's summary).
    """

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.hits = 0
        self.writes = 0

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / f"{key}.npz"

    def get(self, key: str) -> dict[str, np.ndarray] | None:
        """The arrays of an entry, or None when there is none (or it cannot be read: it is
        then recomputed and rewritten)."""
        path = self._path(key)
        if not path.is_file():
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError):
            return None
        self.hits += 1
        return arrays

    def put(self, key: str, arrays: dict[str, np.ndarray]) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **arrays)  # type: ignore[arg-type]
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        self.writes += 1
