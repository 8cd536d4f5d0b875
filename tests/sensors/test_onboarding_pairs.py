"""Registering a sensor with labelled paired scans: Q(r) fitted on them instead of the default.

The real RELLIS-3D pair: the OS1-64 scan 000001 with its labels (the reference sensor of
``velodyne-vlp32c``) and the VLP-32C scan vel000104 with labels transferred through
``vel2os1.yaml``, registering a VLP-32C from VeloView's calibration YAML. Over HTTP (multipart)
and the CLI (``--pair``); bad pairs are refused with one sentence and the store unchanged.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.cli import main
from app.fitting.build_store import TRANSFER_MAX_DISTANCE_M
from app.fitting.qr import QFitter
from app.fitting.refit import fit_q
from app.fitting.transfer import load_rigid_transform, transfer_labels
from app.formats import read_labels, read_scan, semantic_ids
from app.profiles import QModel, SensorProfile
from app.store import ModelStore
from tests.api.helpers import TOKEN
from tests.conftest import (
    DATA_DIR,
    RELLIS_OS1_LABELS,
    RELLIS_OS1_SCAN,
    RELLIS_VEL2OS1,
    RELLIS_VLP_SCAN,
    require,
)

VLP32C_YAML = DATA_DIR / "velodyne-calibration" / "VeloView-VLP-32C.yaml"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "velodyne-vlp32c"


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The four files of the real pair (the VLP-32C labels transferred, written as .label)."""
    require(RELLIS_OS1_SCAN, RELLIS_OS1_LABELS, RELLIS_VLP_SCAN, RELLIS_VEL2OS1, VLP32C_YAML)
    os_scan = read_scan(RELLIS_OS1_SCAN)
    os_labels = read_labels(RELLIS_OS1_LABELS, n_points=len(os_scan))
    vel_scan = read_scan(RELLIS_VLP_SCAN)
    rotation, translation = load_rigid_transform(RELLIS_VEL2OS1)
    vel_labels = transfer_labels(os_scan.xyz, semantic_ids(os_labels), vel_scan.xyz, rotation,
                                 translation, max_distance_m=TRANSFER_MAX_DISTANCE_M)
    out = tmp_path_factory.mktemp("pair") / "vel000104.label"
    vel_labels.astype("<u4").tofile(out)
    return {"ref_scan": RELLIS_OS1_SCAN, "ref_labels": RELLIS_OS1_LABELS,
            "new_scan": RELLIS_VLP_SCAN, "new_labels": out}


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".lock":
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


def _expected_q(store: Path, name: str, pair: dict[str, Path]) -> QModel:
    """fit_q on the pair, for the profile as registered and its reference's active version."""
    st = ModelStore(store)
    new = SensorProfile.model_validate_json(st.verify(name, 1)["profile.json"])
    assert new.reference_profile is not None
    ref_files = st.verify(new.reference_profile, st.active_version(new.reference_profile))
    reference = SensorProfile.model_validate_json(ref_files["profile.json"])
    ref_scan, new_scan = read_scan(pair["ref_scan"]), read_scan(pair["new_scan"])
    sets = [(ref_scan, read_labels(pair["ref_labels"], n_points=len(ref_scan)),
             new_scan, read_labels(pair["new_labels"], n_points=len(new_scan)))]
    return fit_q(reference, new, sets, QFitter()).q_


def _stored_q(store: Path, name: str) -> QModel:
    return QModel.model_validate_json(ModelStore(store).verify(name, 1)["q.json"])


def _form(name: str, pair: dict[str, Path], **override: bytes) -> list[tuple[str, Any]]:
    """The multipart parts of a registration with the pair (``override``: part -> bytes)."""
    meta = json.dumps({"name": name, "from": BASE,
                       "velodyne_calibration": VLP32C_YAML.read_text()}).encode()
    parts = {"ouster_scan": pair["ref_scan"], "ouster_labels": pair["ref_labels"],
             "velodyne_scan": pair["new_scan"], "velodyne_labels": pair["new_labels"]}
    files: list[tuple[str, Any]] = [("metadata", ("metadata.json", meta, "application/json"))]
    for part, path in parts.items():
        body = override.get(part, path.read_bytes())
        files.append((part, (path.name, body, "application/octet-stream")))
    return files


def test_http_registration_fits_q_on_the_pair(client: TestClient, store: Path,
                                              pair: dict[str, Path]) -> None:
    resp = client.post("/profiles", files=_form("vlp32c-paired", pair), headers=AUTH)
    assert resp.status_code == 201, resp.text
    doc = resp.json()
    intensity = doc["report"]["intensity"]
    assert intensity["source"] == "paired scans" and intensity["pairs"] == 1
    assert isinstance(intensity["fit"], dict) and intensity["fit"]  # the QFitter's report_
    assert doc["report"]["fitted"] and not any(
        "intensity" in s for s in doc["report"]["not_fitted"])
    q = _stored_q(store, "vlp32c-paired")
    assert q == _expected_q(store, "vlp32c-paired", pair)
    assert intensity["q"] == q.model_dump(mode="json")
    # The shipped velodyne-vlp32c Q(r), the Velodyne default, was fitted on this same pair by
    # the store build, so the two polynomials coincide here: the report says which was used.
    base_q = QModel.model_validate_json(
        ModelStore(store).verify(BASE, ModelStore(store).active_version(BASE))["q.json"])
    # JSON registration is unchanged: the default conversion.
    body = {"name": "vlp32c-default", "from": BASE,
            "velodyne_calibration": VLP32C_YAML.read_text()}
    resp = client.post("/profiles", json=body, headers=AUTH)
    assert resp.status_code == 201 and resp.json()["report"]["intensity"]["source"] == "default"
    assert _stored_q(store, "vlp32c-default") == base_q


def test_cli_registration_with_pair(capsys: pytest.CaptureFixture[str], store: Path,
                                    pair: dict[str, Path]) -> None:
    code = main(["profiles", "create", "vlp32c-cli", "--from", BASE, "--velodyne-calibration",
                 str(VLP32C_YAML), "--pair", str(pair["ref_scan"]), str(pair["ref_labels"]),
                 str(pair["new_scan"]), str(pair["new_labels"]), "--store", str(store)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "fitted on the pairs" in err
    assert json.loads(out)["report"]["intensity"]["source"] == "paired scans"
    assert _stored_q(store, "vlp32c-cli") == _expected_q(store, "vlp32c-cli", pair)


def test_bad_pairs_are_refused_and_the_store_is_unchanged(
    capsys: pytest.CaptureFixture[str], client: TestClient, store: Path,
    pair: dict[str, Path], tmp_path: Path,
) -> None:
    before = _digest(store)
    labels = np.fromfile(pair["new_labels"], dtype="<u4")
    short = labels[:-5].tobytes()
    # Every reference return "grass", every new one "tree": no class both scans see.
    n_ref = RELLIS_OS1_SCAN.stat().st_size // 16
    grass = np.full(n_ref, 3, "<u4").tobytes()
    tree = np.full(labels.size, 4, "<u4").tobytes()
    for override, needle in (({"velodyne_labels": short}, "labels"),
                             ({"ouster_labels": grass, "velodyne_labels": tree}, "paired scans")):
        resp = client.post("/profiles", files=_form("bad-pair", pair, **override), headers=AUTH)
        assert resp.status_code == 422, resp.text
        assert set(resp.json()) == {"error"} and needle in resp.json()["error"]
    # A multipart registration without its metadata part first.
    resp = client.post("/profiles", files=_form("bad-pair", pair)[1:], headers=AUTH)
    assert resp.status_code == 422 and "metadata" in resp.json()["error"]
    assert client.get("/profiles/bad-pair").status_code == 404
    for name, body in (("short.label", short), ("tree.label", tree)):
        (tmp_path / name).write_bytes(body)
    (tmp_path / "grass.label").write_bytes(grass)
    for ref_labels, new_labels in ((pair["ref_labels"], tmp_path / "short.label"),
                                   (tmp_path / "grass.label", tmp_path / "tree.label")):
        code = main(["profiles", "create", "bad-pair", "--from", BASE, "--velodyne-calibration",
                     str(VLP32C_YAML), "--pair", str(pair["ref_scan"]), str(ref_labels),
                     str(pair["new_scan"]), str(new_labels), "--store", str(store)])
        _, err = capsys.readouterr()
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and lines[0].startswith("lidarseg: error:"), err
    assert _digest(store) == before
