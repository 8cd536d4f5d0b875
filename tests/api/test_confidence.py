"""Per-point confidence of the fused classifier over HTTP: the npy ``confidence`` field and
``min_confidence=`` (issue 11)."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.api.routes.segment import FEATURES_DTYPE
from app.fitting.fused_train import FusedConfig
from app.fitting.refit import refit_fused
from app.main import create_app
from app.pipeline.segmenter import PROFILE_FILE
from app.profiles import SensorProfile
from app.store import ModelStore
from tests.api.helpers import OUSTER, assert_error, kitti_bytes, make_settings
from tests.simulator import SimulatedScan

TINY = FusedConfig(hidden=(8,), epochs=3, max_rows_per_class=3000, min_class_rows=20)


@pytest.fixture
def fused_client(store_dir: Path, sim_fit: SimulatedScan) -> Iterator[TestClient]:
    """The fixture store with an active version 2 of the Ouster profile serving a fused model
    fitted on the simulated scene."""
    store = ModelStore(store_dir)
    base = store.verify(OUSTER, 1)
    fitted = refit_fused(base, [(sim_fit.scan, sim_fit.labels)], cfg=TINY, classifier="fused")
    assert SensorProfile.model_validate_json(fitted.files[PROFILE_FILE]).classifier == "fused"
    store.publish(OUSTER, fitted.files, activate=True)
    with TestClient(create_app(make_settings(store_dir))) as c:
        yield c


def _npy(client: TestClient, body: bytes, **params: object) -> np.ndarray:
    resp = client.post("/segment", params={"sensor": OUSTER, **params}, content=body,
                       headers={"Content-Type": "application/octet-stream",
                                "Accept": "application/x-npy"})
    assert resp.status_code == 200, resp.text
    rec = np.load(io.BytesIO(resp.content), allow_pickle=False)
    assert rec.dtype == FEATURES_DTYPE
    return rec


def test_npy_carries_the_confidence_and_min_confidence_zeroes_the_unsure(
    fused_client: TestClient, sim: SimulatedScan
) -> None:
    body = kitti_bytes(sim.scan)
    rec = _npy(fused_client, body)
    labelled = rec["label"] != 0
    conf = rec["confidence"]
    assert labelled.sum() > 1000
    assert np.all(np.isfinite(conf[labelled]))
    assert np.all((conf[labelled] > 0) & (conf[labelled] <= 1))
    thr = float(np.median(conf[labelled]))
    cut = _npy(fused_client, body, min_confidence=thr)
    unsure = labelled & (conf < np.float32(thr))
    assert unsure.sum() > 100
    assert np.all(cut["label"][unsure] == 0)
    np.testing.assert_array_equal(cut["label"][~unsure], rec["label"][~unsure])
    # the octet-stream answer applies the same threshold
    resp = fused_client.post("/segment", params={"sensor": OUSTER, "min_confidence": thr},
                             content=body, headers={"Content-Type": "application/octet-stream"})
    assert resp.status_code == 200
    np.testing.assert_array_equal(np.frombuffer(resp.content, dtype="<u4"), cut["label"])


@pytest.mark.parametrize("value", ["-0.1", "1.5", "nan", "high"])
def test_bad_min_confidence_is_422(fused_client: TestClient, sim: SimulatedScan,
                                   value: str) -> None:
    resp = fused_client.post("/segment", params={"sensor": OUSTER, "min_confidence": value},
                             content=kitti_bytes(sim.scan),
                             headers={"Content-Type": "application/octet-stream"})
    assert_error(resp, 422)


def test_mode_path_has_no_confidence(client: TestClient, sim: SimulatedScan) -> None:
    rec = _npy(client, kitti_bytes(sim.scan))
    assert np.all(np.isnan(rec["confidence"]))
