"""Shared checks of the hostile-input, fault and security tests.

Every refusal must be the right status with one actionable sentence (no traceback, no path),
must leave the server healthy and must leave the model store byte for byte as it was.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import httpx
import numpy as np
from fastapi.testclient import TestClient

from app.store import ModelStore
from tests.api.helpers import OUSTER, VELODYNE, assert_error

OCTET = "application/octet-stream"
#: Two sentences glued together ("... failed. Try ...") betray an unedited library message.
_SECOND_SENTENCE = re.compile(r"[.!?] [A-Z]")


def store_digest(root: Path) -> str:
    """sha256 over every path (files and folders) and file content under ``root``.

    Only ``.lock`` files are left out: writers create them and flock them, but they carry no
    data. A new empty folder (a stray ``.tmp-*``) changes the digest as much as a new version.
    """
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.name == ".lock":
            continue
        h.update(str(p.relative_to(root)).encode() + (b"/" if p.is_dir() else b""))
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


def assert_sentence(resp: httpx.Response, status: int, *, contains: str | None = None) -> str:
    """``status`` with a body of exactly ``{"error": one sentence}``; returns the sentence.

    On top of :func:`tests.api.helpers.assert_error` (one line, no traceback, no internal path,
    10-400 characters): no second sentence and no other key, except the ``candidates`` of a
    routing refusal (422, SPEC: ``{"error", "candidates"}``; see :func:`assert_candidates`).
    """
    msg = assert_error(resp, status, contains=contains)
    body = resp.json()
    if status == 422 and "candidates" in body:
        assert set(body) == {"error", "candidates"}, resp.text
        assert_candidates(body["candidates"])
    else:
        assert set(body) == {"error"}, resp.text
    assert not _SECOND_SENTENCE.search(msg), f"more than one sentence: {msg!r}"
    return msg


def assert_candidates(candidates: object) -> None:
    """A routing refusal's ``candidates``: one entry per profile considered, each naming the
    profile, what it expects and what of the scan did not match it."""
    assert isinstance(candidates, list) and candidates, candidates
    for cand in candidates:
        assert isinstance(cand, dict) and set(cand) == {"sensor", "expects", "mismatch"}, cand
        assert isinstance(cand["sensor"], str) and cand["sensor"], cand
        expects = cand["expects"]
        assert isinstance(expects, str) and ("beams" in expects
                                             or "unknown beam layout" in expects), cand
        # A refusal: every profile considered failed on something, and says what.
        assert isinstance(cand["mismatch"], str) and cand["mismatch"], cand


def assert_healthy(http: TestClient | httpx.Client) -> None:
    """Liveness and readiness both still answer 200 and both profiles still serve."""
    assert http.get("/healthz").status_code == 200
    ready = http.get("/readyz")
    assert ready.status_code == 200, ready.text
    profiles = ready.json()["profiles"]
    assert all(profiles[name]["serving"] is not None for name in (OUSTER, VELODYNE)), profiles


def assert_store_intact(store: Path, digest: str) -> None:
    """The store has the digest it had before, and every version still verifies."""
    assert store_digest(store) == digest, "the model store changed"
    ms = ModelStore(store)
    for name in ms.profiles():
        for version in ms.versions(name):
            ms.verify(name, version)


def rows(xyz: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """(N, 4) little-endian float32 KITTI rows from (N, 3) xyz and (N,) intensity."""
    out = np.empty((xyz.shape[0], 4), dtype="<f4")
    out[:, :3] = xyz
    out[:, 3] = intensity
    return out


def labels_of(resp: httpx.Response) -> np.ndarray:
    """(N,) uint32 labels of a default (octet-stream) /segment response."""
    assert resp.status_code == 200, resp.text
    return np.frombuffer(resp.content, dtype="<u4")
