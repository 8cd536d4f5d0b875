"""Layouts from the sensors' own files: Ouster metadata (ouster-sdk) and Velodyne driver YAML."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.errors import InvalidParameter
from app.sensors.ouster import layout_from_metadata
from app.sensors.velodyne import layout_from_calibration
from tests.conftest import DATA_DIR, require

RECORDINGS = DATA_DIR / "ouster-sdk" / "recordings"
MALFORMED = DATA_DIR / "ouster-sdk" / "metadata-malformed"
VELODYNE = DATA_DIR / "velodyne-calibration"

#: (metadata, beams, columns, intensity channel) as the data README lists them.
OUSTER_META = [
    ("OS-0-32-U1_v2.2.0_1024x10.json", 32, 1024, "SIGNAL"),
    ("OS-0-128-U1_v2.3.0_1024x10.json", 128, 1024, "REFLECTIVITY"),  # low data rate
    ("OS-1-32-G_v2.1.1_1024x10.json", 32, 1024, "SIGNAL"),
    ("OS-1-128_v2.3.0_1024x10.json", 128, 1024, "REFLECTIVITY"),  # low data rate
    ("OS-2-32-U0_v2.0.0_1024x10.json", 32, 1024, "SIGNAL"),
    ("OS-2-128-U1_v2.3.0_1024x10.json", 128, 1024, "SIGNAL"),
]
#: ouster-sdk 1.0.1 itself accepts these two (it fills the missing data_format with defaults
#: that are a real sensor's): accepting them is consistent with the sensor's own tooling.
SDK_ACCEPTS = {"incomplete_data_format_legacy.json", "incomplete_data_format_nonlegacy.json"}


@pytest.mark.parametrize(("name", "beams", "cols", "channel"), OUSTER_META)
def test_ouster_metadata_layout(name: str, beams: int, cols: int, channel: str) -> None:
    require(RECORDINGS / name)
    lay = layout_from_metadata((RECORDINGS / name).read_text())
    assert (lay.beams, lay.columns, lay.intensity_channel) == (beams, cols, channel)
    assert len(lay.pixel_shift_by_row) == beams and lay.family == "ouster"
    raw = json.loads((RECORDINGS / name).read_text())
    # Same angles whatever the form the metadata is given in (text or parsed object).
    assert layout_from_metadata(raw).elevations_deg == lay.elevations_deg
    el = lay.row_elevations()
    assert el[0] > el[-1] and el[0] - el[-1] > 20


def test_malformed_ouster_metadata_is_refused_with_one_sentence() -> None:
    require(MALFORMED)
    files = sorted(MALFORMED.glob("*.json"))
    assert len(files) == 8
    refused = []
    for f in files:
        try:
            layout_from_metadata(f.read_text())
        except InvalidParameter as exc:
            msg = str(exc)
            assert "\n" not in msg and 10 < len(msg) < 400, msg
            refused.append(f.name)
    assert set(refused) == {f.name for f in files} - SDK_ACCEPTS
    # ouster-sdk accepts the all-zero one; its beam angles are no calibration: we refuse it.
    assert "complete_but_all_zeros_legacy.json" in refused


@pytest.mark.parametrize("text", ["", "{", "[1, 2]", "not json", '{"beam_intrinsics": 1}'])
def test_broken_ouster_metadata(text: str) -> None:
    with pytest.raises(InvalidParameter):
        layout_from_metadata(text)


def test_truncated_ouster_metadata() -> None:
    require(RECORDINGS)
    text = (RECORDINGS / "OS-1-128_v2.3.0_1024x10.json").read_text()
    with pytest.raises(InvalidParameter, match="not valid JSON"):
        layout_from_metadata(text[: len(text) // 2])


@pytest.mark.parametrize(("name", "lasers", "model"), [
    ("VLP16db.yaml", 16, "Velodyne VLP-16"), ("32db.yaml", 32, "Velodyne HDL-32E"),
    ("VeloView-VLP-32C.yaml", 32, "Velodyne VLP-32C"), ("64e_utexas.yaml", 64, "Velodyne HDL-64E"),
    ("VLS128.yaml", 128, "Velodyne VLS-128"),
])
def test_velodyne_calibration_layout(name: str, lasers: int, model: str) -> None:
    require(VELODYNE / name)
    lay = layout_from_calibration((VELODYNE / name).read_bytes())
    assert (lay.beams, lay.model) == (lasers, model)
    el = lay.row_elevations()
    assert list(el) == list(lay.elevations_deg)  # row order: top beam first


def _three_lasers(path: Path) -> str:
    import yaml

    doc = yaml.safe_load(path.read_text())
    doc["lasers"] = doc["lasers"][:3]
    doc["num_lasers"] = 3
    return yaml.safe_dump(doc)


def test_bad_velodyne_calibrations() -> None:
    require(VELODYNE)
    good = (VELODYNE / "32db.yaml").read_text()
    for bad, match in [
        (_three_lasers(VELODYNE / "32db.yaml"), "3 lasers"),
        (good.replace("num_lasers: 32", "num_lasers: 31"), "num_lasers"),
        ("lasers: [1, 2", "not valid YAML"),
        ("a: b", "no 'lasers' list"),
        (good.replace("laser_id: 5,", "laser_id: 4,", 1), "twice"),
    ]:
        with pytest.raises(InvalidParameter, match=match):
            layout_from_calibration(bad)
