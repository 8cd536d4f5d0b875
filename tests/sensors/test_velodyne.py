"""Velodyne calibration YAML that no real sensor has is refused in one sentence.

Each document here once registered with 201 (an audit): ``vert_correction: true`` became a
beam at 57.3° (a bool taken as 1 rad), a string was read as a number, beams 0.001° apart made
a layout no scan can match, and ``num_lasers: '32'`` was said to disagree with 32 lasers. The
real tables (``velodyne-calibration/*.yaml``) keep registering, the same layouts as before.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from fastapi.testclient import TestClient

from app.cli import main
from app.errors import InvalidParameter
from app.sensors.layout import MIN_BEAM_SEPARATION_DEG
from app.sensors.velodyne import layout_from_calibration
from tests.api.helpers import TOKEN
from tests.conftest import DATA_DIR, require
from tests.sensors.conftest import refusal_line

VELODYNE = DATA_DIR / "velodyne-calibration"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _doc(name: str = "32db.yaml") -> dict[str, Any]:
    require(VELODYNE / name)
    doc: dict[str, Any] = yaml.safe_load((VELODYNE / name).read_text())
    return doc


def _with(laser: int = 0, doc: dict[str, Any] | None = None, **fields: Any) -> str:
    """The 32db.yaml table with ``fields`` set on laser ``laser`` (the YAML text)."""
    doc = doc or _doc()
    doc["lasers"][laser].update(fields)
    return yaml.safe_dump(doc)


def _one_sentence(text: str) -> str:
    with pytest.raises(InvalidParameter) as info:
        layout_from_calibration(text)
    msg = str(info.value)
    assert "\n" not in msg and 10 < len(msg) < 300, msg
    return msg


@pytest.mark.parametrize(("field", "value"), [
    ("vert_correction", True),  # float(True) == 1.0: a beam at 57.3°
    ("vert_correction", False),
    ("vert_correction", "0.1"),  # a string that float() would read
    ("vert_correction", None),
    ("vert_correction", [0.1]),
    ("rot_correction", True),
    ("rot_correction", "0.05"),
])
def test_corrections_must_be_real_numbers(field: str, value: Any) -> None:
    msg = _one_sentence(_with(5, **{field: value}))
    assert field in msg and "laser 5" in msg and "number" in msg


@pytest.mark.parametrize(("field", "value"), [
    ("vert_correction", float("nan")), ("vert_correction", float("inf")),
    ("rot_correction", float("-inf")), ("rot_correction", float("nan")),
])
def test_corrections_must_be_finite(field: str, value: float) -> None:
    assert "finite" in _one_sentence(_with(3, **{field: value}))


@pytest.mark.parametrize("value", [np.pi / 2, -1.6, 3.0, 100])
def test_elevations_must_be_below_90_degrees(value: float) -> None:
    assert "pi/2" in _one_sentence(_with(7, vert_correction=value))


@pytest.mark.parametrize("value", [np.pi, -4.0, 7])
def test_azimuth_offsets_must_be_within_half_a_turn(value: float) -> None:
    assert "rot_correction" in _one_sentence(_with(2, rot_correction=value))


def test_beams_closer_than_any_real_sensor_are_refused() -> None:
    doc = _doc()
    # Laser 1 put 0.001° above laser 0 (distinct to pydantic's 4 decimals, no real pair).
    v0 = doc["lasers"][0]["vert_correction"]
    doc["lasers"][1]["vert_correction"] = v0 + float(np.radians(0.001))
    msg = _one_sentence(yaml.safe_dump(doc))
    assert "apart" in msg and f"{MIN_BEAM_SEPARATION_DEG:g}" in msg


def test_duplicate_elevations_keep_their_message() -> None:
    doc = _doc()
    doc["lasers"][1]["vert_correction"] = doc["lasers"][0]["vert_correction"]
    assert _one_sentence(yaml.safe_dump(doc)) == (
        "the Velodyne calibration is not a real one: beam elevations must be distinct (one "
        "per beam)")


@pytest.mark.parametrize("value", ["32", 32.0, True, None, [32]])
def test_num_lasers_must_be_an_integer(value: Any) -> None:
    doc = _doc()
    doc["num_lasers"] = value
    msg = _one_sentence(yaml.safe_dump(doc))
    assert "num_lasers must be an integer" in msg and "lists 32 lasers" not in msg


def test_integer_corrections_and_a_missing_rot_correction_are_accepted() -> None:
    """YAML ints are real numbers too (64e_utexas.yaml writes ``rot_correction: 0``); the
    driver takes a missing rot_correction as 0."""
    doc = _doc()
    doc["lasers"][4]["rot_correction"] = 0
    doc["lasers"][5]["rot_correction"] = 0.05  # radians: 2.86°
    del doc["lasers"][6]["rot_correction"]
    lay = layout_from_calibration(yaml.safe_dump(doc))
    offsets = sorted(lay.azimuth_offsets_deg)
    assert offsets[-1] == pytest.approx(2.8648, abs=1e-3) and offsets[:-1] == [0.0] * 31


@pytest.mark.parametrize("name", sorted(p.name for p in VELODYNE.glob("*.yaml")) or ["none"])
def test_real_tables_register_as_before(name: str) -> None:
    """Every real table passes, and the smallest gap between its beams is far above the
    minimum (VLS-128: 0.11°, the smallest of them)."""
    require(VELODYNE / name)
    lay = layout_from_calibration((VELODYNE / name).read_bytes())
    el = lay.row_elevations()
    assert float(np.min(-np.diff(el))) >= 10 * MIN_BEAM_SEPARATION_DEG
    assert np.all(np.abs(el) < 90)


# --- through POST /profiles and `lidarseg profiles create` -------------------------------

def test_http_refuses_a_bool_elevation(client: TestClient) -> None:
    body = {"name": "bool-beam", "from": "velodyne-vlp32c",
            "velodyne_calibration": _with(0, vert_correction=True)}
    resp = client.post("/profiles", json=body, headers=AUTH)
    assert resp.status_code == 422, resp.text
    assert set(resp.json()) == {"error"} and "vert_correction" in resp.json()["error"]
    assert client.get("/profiles/bool-beam").status_code == 404
    body["velodyne_calibration"] = (VELODYNE / "32db.yaml").read_text()
    assert client.post("/profiles", json=body, headers=AUTH).status_code == 201


def test_cli_refuses_a_string_num_lasers(capsys: pytest.CaptureFixture[str], store: Path,
                                          tmp_path: Path) -> None:
    doc = _doc()
    doc["num_lasers"] = "32"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    code = main(["profiles", "create", "str-lasers", "--from", "velodyne-vlp32c",
                 "--velodyne-calibration", str(bad), "--store", str(store)])
    assert "num_lasers must be an integer" in refusal_line(capsys) and code == 2
    code = main(["profiles", "create", "real-32", "--from", "velodyne-vlp32c",
                 "--velodyne-calibration", str(VELODYNE / "32db.yaml"), "--store", str(store)])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert json.loads(out)["layout"]["beams"] == 32
