"""Sensor profile data: the ego box (validation, parsing, which points it holds)."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from app.profiles import EgoBox, SensorProfile, builtin_profiles
from tests.conftest import DATA_DIR, require


def test_ego_box_parses_and_validates() -> None:
    box = EgoBox.parse(" 0.5, 2 ,-1,1, -0.5,0.5")
    assert box == EgoBox(x=(0.5, 2.0), y=(-1.0, 1.0), z=(-0.5, 0.5))
    for bad in ("1,2,3", "1,2,3,4,5,x", "2,1,0,1,0,1", "0,1,0,1,0,0", "0,inf,0,1,0,1",
                "0,nan,0,1,0,1", ""):
        with pytest.raises(ValueError):
            EgoBox.parse(bad)
    with pytest.raises(ValidationError):
        EgoBox(x=(1.0, 0.0), y=(0.0, 1.0), z=(0.0, 1.0))


def test_ego_box_contains_exactly_the_points_inside() -> None:
    box = EgoBox(x=(0.5, 2.0), y=(-1.0, 1.0), z=(-0.5, 0.5))
    g = np.random.default_rng(0)
    xyz = g.uniform(-3, 3, size=(20000, 3)).astype(np.float32)
    xyz[:50] = np.nan
    xyz[50:60] = [1.0, 0.0, 0.0]  # inside
    xyz[60:70] = [2.0, 1.0, 0.5]  # on the corner: inside (closed box)
    rng = np.linalg.norm(xyz, axis=1).astype(np.float32)
    got = box.contains(xyz, rng)
    with np.errstate(invalid="ignore"):
        want = np.flatnonzero((xyz[:, 0] >= 0.5) & (xyz[:, 0] <= 2.0) & (xyz[:, 1] >= -1)
                              & (xyz[:, 1] <= 1) & (xyz[:, 2] >= -0.5) & (xyz[:, 2] <= 0.5))
    np.testing.assert_array_equal(got, want)
    assert {50, 65} <= set(got.tolist()) and not set(range(50)) & set(got.tolist())
    # a point without a return (the origin, R = 0) is never inside, even in a box around it
    around = EgoBox(x=(-1.0, 1.0), y=(-1.0, 1.0), z=(-1.0, 1.0))
    pts = np.array([[0, 0, 0], [0.5, 0, 0], [3, 0, 0]], np.float32)
    assert around.contains(pts, np.linalg.norm(pts, axis=1).astype(np.float32)).tolist() == [1]


def test_builtin_profiles_carry_their_vehicle_box_and_round_trip() -> None:
    for prof in builtin_profiles().values():
        assert prof.ego_box is not None
        again = SensorProfile.model_validate_json(prof.model_dump_json())
        assert again == prof
    # a profile.json without the field (older versions) has no box
    d = builtin_profiles()["ouster-os1-64"].model_dump()
    del d["ego_box"]
    assert SensorProfile.model_validate(d).ego_box is None


@pytest.mark.data
def test_the_hdl64e_box_holds_the_kitti_cars_own_returns_and_nothing_labelled() -> None:
    frames = [DATA_DIR / "semantickitti" / "seq00" / f"00000{i}" for i in range(3)]
    require(*(f.with_suffix(".bin") for f in frames), *(f.with_suffix(".label") for f in frames))
    box = builtin_profiles()["velodyne-hdl64e"].ego_box
    assert box is not None
    for f, expected in zip(frames, (32, 37, 37), strict=True):
        xyz = np.fromfile(f.with_suffix(".bin"), "<f4").reshape(-1, 4)[:, :3].copy()
        labels = np.fromfile(f.with_suffix(".label"), "<u4") & 0xFFFF
        rng = np.linalg.norm(xyz, axis=1).astype(np.float32)
        inside = box.contains(xyz, rng)
        # exactly the returns within 2.5 m (the roof under the sensor), none of them labelled
        assert inside.size == expected == int((rng < 2.5).sum())
        assert not labels[inside].any()
