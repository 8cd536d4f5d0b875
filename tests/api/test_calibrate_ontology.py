"""``/calibrate/{modes,fused}?ontology=``: label files in SemanticKITTI ids (issue 11)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from app.datasets.semantickitti import TO_RELLIS
from app.store import ModelStore
from tests.api.helpers import OUSTER, assert_error, kitti_bytes
from tests.simulator import SimulatedScan

#: RELLIS-3D id -> a SemanticKITTI id that maps onto it (terrain -> grass, vegetation -> tree).
TO_KITTI = {3: 72, 4: 70, 17: 30}


def _parts(sim: SimulatedScan, labels: np.ndarray) -> list[tuple[str, tuple[str, bytes, str]]]:
    octet = "application/octet-stream"
    return [("scan", ("s.bin", kitti_bytes(sim.scan), octet)),
            ("labels", ("s.label", labels.astype("<u4").tobytes(), octet))]


def _as_kitti(labels: np.ndarray) -> np.ndarray:
    """The simulated scene's labels in SemanticKITTI ids (bush and puddle, which SemanticKITTI
    cannot express, become unlabelled)."""
    out = np.zeros_like(labels, dtype=np.uint32)
    for rellis, kitti in TO_KITTI.items():
        assert TO_RELLIS[kitti] == rellis
        out[labels == rellis] = kitti
    return out


def test_fused_refit_from_semantickitti_labels(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan, store_dir: Path
) -> None:
    kitti = _as_kitti(sim_fit.labels)
    resp = client.post("/calibrate/fused", params={"sensor": OUSTER, "ontology": "semantickitti"},
                       files=_parts(sim_fit, kitti), headers=admin)
    assert resp.status_code == 201, resp.text
    rows = resp.json()["report"]["fused_model"]["labelled_points"]
    # learned in RELLIS-3D ids: terrain as grass, vegetation as tree
    assert set(rows) == {"grass", "tree", "person"}
    assert rows["grass"] == int(np.sum(sim_fit.labels[sim_fit.hit] == 3))


def test_labels_in_the_other_ontology_are_refused(
    client: TestClient, admin: dict[str, str], sim_fit: SimulatedScan, store_dir: Path
) -> None:
    before = ModelStore(store_dir).versions(OUSTER)
    # RELLIS-3D ids (bush 19, puddle 31) read as SemanticKITTI, and SemanticKITTI ids read as
    # RELLIS-3D: both 422, naming the ids, nothing published
    for ontology, labels in (("semantickitti", sim_fit.labels),
                             ("rellis", _as_kitti(sim_fit.labels))):
        for route in ("/calibrate/modes", "/calibrate/fused"):
            resp = client.post(route, params={"sensor": OUSTER, "ontology": ontology},
                               files=_parts(sim_fit, labels), headers=admin)
            assert_error(resp, 422, contains="ids")
    resp = client.post("/calibrate/fused", params={"sensor": OUSTER, "ontology": "kitti"},
                       files=_parts(sim_fit, sim_fit.labels), headers=admin)
    assert_error(resp, 422)
    assert ModelStore(store_dir).versions(OUSTER) == before
