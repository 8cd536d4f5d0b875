"""Helpers shared by the API and end-to-end tests: a small model store fitted by the project's own
code, settings, request bodies and the error-body check.

The store: an α network trained briefly on synthetic ``[n, l] -> arccos|n·l|`` rows and exported
to ONNX, a mode table whose modes are the simulator's ρ̂ for each class (ρ̂ = gain · ρ for the
ideal sensor), the built-in profiles, a constant Q(r) for the Velodyne profile, and a report.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from httpx import Response
from pydantic import SecretStr

from app.config import Settings
from app.fitting.alpha_train import AlphaNetRegressor
from app.pipeline.classify import ModeTable
from app.profiles import PAPER_CLASSES, QModel, builtin_profiles
from app.scan import Scan
from app.store import ModelStore
from tests.simulator import OUSTER_LIKE_GAIN

TOKEN = "test-admin-token-0123456789"
OUSTER = "ouster-os1-64"
VELODYNE = "velodyne-vlp32c"
#: Simulator reflectivity per class in :func:`tests.simulator.default_scene`.
SCENE_RHO = {"grass": 0.25, "tree": 0.45, "person": 0.6, "bush": 0.35, "puddle": 0.05}


def train_alpha_onnx() -> bytes:
    """A small α network fitted on 600 synthetic rows (n towards the sensor, l the beam)."""
    gen = np.random.default_rng(7)
    beams = gen.normal(size=(600, 3))
    beams /= np.linalg.norm(beams, axis=1, keepdims=True)
    normals = gen.normal(size=(600, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dots = np.sum(normals * beams, axis=1)
    normals[dots > 0] *= -1.0  # the contract: oriented towards the sensor, n·l <= 0
    x = np.hstack([normals, beams]).astype(np.float32)
    y = np.arccos(np.abs(np.sum(normals * beams, axis=1)))
    net = AlphaNetRegressor(hidden=(16, 16), epochs=30, batch_size=64, seed=0).fit(x, y)
    return net.to_onnx({"training_data": ["synthetic unit vectors (tests/api)"]})


def mode_table() -> ModeTable:
    """Modes at the simulator's ideal ρ̂ = gain · ρ of each class (counts·m²)."""
    names = tuple(PAPER_CLASSES)
    return ModeTable(
        class_ids=tuple(PAPER_CLASSES[n] for n in names),
        names=names,
        modes=tuple(OUSTER_LIKE_GAIN * SCENE_RHO[n] for n in names),
        spreads=tuple(0.05 * OUSTER_LIKE_GAIN for _ in names),
        counts=tuple(100 for _ in names),
    )


def build_store(root: Path) -> Path:
    """Publish version 1 (active) of both built-in profiles under ``root``."""
    store = ModelStore(root)
    profiles = builtin_profiles()
    alpha = train_alpha_onnx()
    modes = json.dumps(mode_table().to_dict()).encode()
    report = json.dumps({"kind": "tests/api fixture", "data": ["synthetic"]}).encode()
    store.publish(
        OUSTER,
        {
            "profile.json": profiles[OUSTER].model_dump_json().encode(),
            "alpha.onnx": alpha,
            "modes.json": modes,
            "report.json": report,
        },
        activate=True,
    )
    q = QModel(coefficients=[2.0], domain=(1.0, 100.0))
    store.publish(
        VELODYNE,
        {
            "profile.json": profiles[VELODYNE].model_dump_json().encode(),
            "alpha.onnx": alpha,
            "modes.json": modes,
            "q.json": q.model_dump_json().encode(),
            "report.json": report,
        },
        activate=True,
    )
    return root


def make_settings(store: Path, **overrides: object) -> Settings:
    """Settings over ``store`` with the test admin token and a fast reload poll.

    The pipeline runs in the threadpool (``pipeline="thread"``): in-process tests can patch
    it, and a TestClient app starts no child processes. The process pipeline, the server's
    default, is tested through real servers (tests/hostile, tests/e2e) and
    tests/api/test_pipeline.py.
    """
    values: dict[str, object] = {
        "store": store,
        "admin_token": SecretStr(TOKEN),
        "reload_interval_s": 0.2,
        "pipeline": "thread",
    }
    values.update(overrides)
    return Settings(**values)  # type: ignore[arg-type]


def kitti_bytes(scan: Scan) -> bytes:
    """(N, 4) little-endian float32 rows x, y, z, intensity."""
    rows = np.hstack([scan.xyz, scan.intensity[:, None]]).astype("<f4")
    return rows.tobytes()


def assert_error(resp: Response, status: int, *, contains: str | None = None) -> str:
    """The response has ``status`` and a one-sentence ``{"error": ...}`` body (no traceback)."""
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith("application/json")
    body = resp.json()
    assert set(body) >= {"error"}
    msg = body["error"]
    assert isinstance(msg, str) and 10 <= len(msg) <= 400, msg
    assert "\n" not in msg and "Traceback" not in msg and 'File "' not in msg, msg
    assert "/work/" not in msg and "site-packages" not in msg and "/tmp" not in msg, msg
    if contains is not None:
        assert contains.lower() in msg.lower(), msg
    return msg
