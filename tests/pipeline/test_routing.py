"""Routing among several matching profiles (app/pipeline/routing.py): the closest layout wins.

Before, the first matching profile by name took the scan: a user who onboarded their own
OS1-64 from its metadata (``zz-own``) never got its scans routed there, because the shipped
``ouster-os1-64`` sorts first and matches too; and a profile registered under a name that
sorts first (``aa-own``) took over the RELLIS scans of the shipped one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.config import Settings
from app.pipeline.routing import route
from app.profiles import SensorProfile
from app.scan import Scan
from app.sensors.layout import BeamLayout
from app.service import LidarSegService
from tests.conftest import DATA_DIR, RELLIS_OS1_SCAN, REPO, require

SDK = DATA_DIR / "ouster-sdk"
FRAME = SDK / "OS-1-64_1024x10_fw20_frame189_xyz_sig65535.bin"
FRAME_BEAMS = SDK / "OS-1-64_1024x10_fw20_frame189_raw.npz"


def _scan(path: Path) -> Scan:
    a = np.fromfile(path, "<f4").reshape(-1, 4)
    return Scan(np.ascontiguousarray(a[:, :3]), np.ascontiguousarray(a[:, 3]))


@pytest.fixture(scope="module")
def shipped() -> dict[str, SensorProfile]:
    svc = LidarSegService(Settings(store=REPO / "model_store"))
    svc.start()
    return {n: s.profile for n, s in svc.registry.serving().items()}


@pytest.mark.data
@pytest.mark.parametrize("name", ["aa-own", "zz-own"])
def test_the_closest_layout_takes_the_scan_whatever_the_names(
    shipped: dict[str, SensorProfile], name: str
) -> None:
    """The ouster-sdk OS1-64 frame goes to the profile with its sensor's own beam angles
    (rows within 0.02° median, 0.43° from the shipped layout), the RELLIS scan to the shipped
    OS1-64 profile (0.00°), whichever name sorts first; the reason names the other match."""
    require(FRAME, FRAME_BEAMS, RELLIS_OS1_SCAN)
    beams = np.load(FRAME_BEAMS)
    own = BeamLayout(family="ouster", model="OS-1-64", beams=64, columns=1024,
                     elevations_deg=tuple(beams["beam_altitude_angles"]),
                     azimuth_offsets_deg=tuple(beams["beam_azimuth_angles"]))
    profiles = dict(sorted({**shipped,
                            name: shipped["ouster-os1-64"].model_copy(update={"layout": own})
                            }.items()))
    frame = route(_scan(FRAME), profiles)
    assert frame.profile == name
    assert "also matches ouster-os1-64" in frame.reason
    rellis = route(_scan(RELLIS_OS1_SCAN), profiles)
    assert rellis.profile == "ouster-os1-64"
    assert f"also matches {name}" in rellis.reason


@pytest.mark.data
def test_equally_close_profiles_are_chosen_by_name_not_load_order(
    shipped: dict[str, SensorProfile],
) -> None:
    """Two copies of one profile: the same choice in any mapping order."""
    require(RELLIS_OS1_SCAN)
    scan = _scan(RELLIS_OS1_SCAN)
    copy = {"zz-copy": shipped["ouster-os1-64"], "ouster-os1-64": shipped["ouster-os1-64"]}
    assert route(scan, copy).profile == "ouster-os1-64"
    assert route(scan, dict(reversed(list(copy.items())))).profile == "ouster-os1-64"
