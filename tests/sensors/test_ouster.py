"""Ouster metadata whose numbers are no real sensor's is refused in one sentence.

ouster-sdk parses these and accepted them (an audit registered each with 201): pixel shifts of
1e9 or -5000 columns, a ``lidar_mode`` of 2048 columns over a 1024-column data format, beams
0.001° apart. The shared recordings' metadata, the OSF's and the
bag's keep registering the same layouts.
"""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.cli import main
from app.errors import InvalidParameter
from app.sensors.layout import MIN_BEAM_SEPARATION_DEG
from app.sensors.ouster import layout_from_metadata
from tests.api.helpers import TOKEN
from tests.conftest import DATA_DIR, REPO, require
from tests.sensors.conftest import refusal_line

RECORDINGS = DATA_DIR / "ouster-sdk" / "recordings"
#: Legacy metadata (top-level ``lidar_mode`` and ``data_format``), 128 beams, 1024 columns.
OS1_128 = RECORDINGS / "OS-1-128_v2.3.0_1024x10.json"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _meta() -> dict[str, Any]:
    require(OS1_128)
    doc: dict[str, Any] = json.loads(OS1_128.read_text())
    return doc


def _one_sentence(doc: dict[str, Any]) -> str:
    with pytest.raises(InvalidParameter) as info:
        layout_from_metadata(json.dumps(doc))
    msg = str(info.value)
    assert "\n" not in msg and 10 < len(msg) < 300, msg
    return msg


@pytest.mark.parametrize("shift", [10**9, -5000, 1024, -1024, 4096])
def test_pixel_shifts_must_be_within_a_frame(shift: int) -> None:
    doc = _meta()
    doc["data_format"]["pixel_shift_by_row"][3] = shift
    msg = _one_sentence(doc)
    assert "pixel_shift_by_row" in msg and "1024" in msg


def test_pixel_shifts_within_a_frame_pass() -> None:
    doc = _meta()
    doc["data_format"]["pixel_shift_by_row"][3] = -1023
    assert layout_from_metadata(doc).pixel_shift_by_row[3] == -1023


@pytest.mark.parametrize("mode", ["2048x10", "512x20", "4096x5"])
def test_lidar_mode_must_agree_with_the_columns(mode: str) -> None:
    doc = _meta()
    doc["lidar_mode"] = mode
    msg = _one_sentence(doc)
    assert mode in msg and "1024" in msg


def test_lidar_mode_alone_gives_the_columns() -> None:
    """Without columns_per_frame ouster-sdk takes the mode's: nothing to disagree with."""
    doc = _meta()
    doc["lidar_mode"] = "2048x10"
    del doc["data_format"]["columns_per_frame"]
    lay = layout_from_metadata(doc)
    assert (lay.columns, lay.lidar_mode) == (2048, "2048x10")


def test_lidar_mode_the_sdk_does_not_know_is_not_compared() -> None:
    doc = _meta()
    doc["lidar_mode"] = "not-a-mode"
    assert layout_from_metadata(doc).columns == 1024


@pytest.mark.parametrize("top", [90.0, 90.5, 1e300])
def test_elevations_must_be_inside_plus_minus_90(top: float) -> None:
    doc = _meta()
    doc["beam_altitude_angles"][0] = top  # still decreasing from the top beam
    assert "between -90 and 90" in _one_sentence(doc)


def test_beams_closer_than_any_real_sensor_are_refused() -> None:
    doc = _meta()
    alt = doc["beam_altitude_angles"]
    alt[1] = alt[0] - 0.001  # still strictly decreasing, distinct to 4 decimals
    msg = _one_sentence(doc)
    assert "apart" in msg and f"{MIN_BEAM_SEPARATION_DEG:g}" in msg


def test_a_long_prod_line_is_refused_before_ouster_sdk_crashes_on_it() -> None:
    """ouster-sdk's SensorInfo ends the process with SIGSEGV on a 30,000-character prod_line
    (measured): run in a child, so that without the check this test fails instead of pytest."""
    require(OS1_128)
    code = (
        "import json, sys\n"
        "from app.errors import InvalidParameter\n"
        "from app.sensors.ouster import layout_from_metadata\n"
        f"doc = json.loads(open({str(OS1_128)!r}).read())\n"
        "doc['prod_line'] = 'A' * 30000\n"
        "try:\n"
        "    layout_from_metadata(json.dumps(doc))\n"
        "except InvalidParameter as exc:\n"
        "    print(exc)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPO, timeout=120)
    assert done.returncode == 0, (done.returncode, done.stderr[-500:])
    assert "prod_line has 30000 characters; a product line has at most 80" in done.stdout


def test_a_prod_line_too_long_for_a_model_name_is_one_sentence() -> None:
    doc = _meta()
    doc["prod_line"] = "OS-1-128" + "X" * 200
    assert "prod_line has 208 characters" in _one_sentence(doc)


@pytest.mark.parametrize("line", ["OS-1-128<script>alert(1)</script>", "OS-1-128\"'><img>"])
def test_markup_in_the_prod_line_is_refused(line: str) -> None:
    """It becomes the profile's model name; a registration with it was a 201 (audit)."""
    doc = _meta()
    doc["prod_line"] = line
    assert "is no product line (letters, digits" in _one_sentence(doc)


@pytest.mark.parametrize("where", ["prod_line", "image_rev"])
def test_control_characters_in_a_string_are_refused(where: str) -> None:
    doc = _meta()
    doc[where] = "OS-1-128\r\nX-Evil: 1"
    assert f"control character at '{where}'" in _one_sentence(doc)


def test_a_string_longer_than_any_sensor_writes_is_refused() -> None:
    doc = _meta()
    doc["image_rev"] = "v" * 5000
    assert "string of 5000 characters at 'image_rev'" in _one_sentence(doc)


@pytest.mark.parametrize("name", sorted(p.name for p in RECORDINGS.glob("*.json")) or ["none"])
def test_real_metadata_registers_as_before(name: str) -> None:
    """Every shared metadata passes; its closest beams are far above the minimum (OS2-128:
    0.14°, the closest of them)."""
    require(RECORDINGS / name)
    lay = layout_from_metadata((RECORDINGS / name).read_text())
    el = lay.row_elevations()
    assert float(np.min(-np.diff(el))) >= 10 * MIN_BEAM_SEPARATION_DEG
    assert lay.columns is not None
    assert max(abs(s) for s in lay.pixel_shift_by_row) < lay.columns


def test_http_refuses_a_mode_disagreeing_with_the_columns(client: TestClient) -> None:
    doc = _meta()
    bad = copy.deepcopy(doc)
    bad["lidar_mode"] = "2048x10"
    body = {"name": "os1-128-bad", "from": "ouster-os1-64", "ouster_metadata": bad}
    resp = client.post("/profiles", json=body, headers=AUTH)
    assert resp.status_code == 422, resp.text
    assert set(resp.json()) == {"error"} and "2048x10" in resp.json()["error"]
    assert client.get("/profiles/os1-128-bad").status_code == 404
    body["ouster_metadata"] = doc
    assert client.post("/profiles", json=body, headers=AUTH).status_code == 201


def test_cli_refuses_a_pixel_shift_beyond_the_frame(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, store: Path
) -> None:
    doc = _meta()
    doc["data_format"]["pixel_shift_by_row"][0] = 10**9
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    code = main(["profiles", "create", "shifted", "--from", "ouster-os1-64",
                 "--ouster-metadata", str(bad), "--store", str(store)])
    assert "pixel_shift_by_row" in refusal_line(capsys) and code == 2
