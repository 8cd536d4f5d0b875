"""Rings recovered from a laser-major point order (app.sensors.velodyne.rings_from_order)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from app.sensors.velodyne import ORDER_MIN_RING_POINTS, rings_from_order
from tests.conftest import DATA_DIR, RELLIS_VLP_SCAN, require

KITTI = [DATA_DIR / "semantickitti" / "seq00" / f"00000{i}.bin" for i in range(3)]
NUSCENES = DATA_DIR / "nuscenes" / "nuscenes_demo_LIDAR_TOP_1532402927647951.pcd.bin"


def _xyz(path: Path, width: int = 4) -> npt.NDArray[np.float32]:
    return np.ascontiguousarray(np.fromfile(path, dtype="<f4").reshape(-1, width)[:, :3])


def _elevation(xyz: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
    x = xyz.astype(np.float64)
    return np.degrees(np.arcsin(x[:, 2] / np.linalg.norm(x, axis=1)))


def laser_major(
    beams: int = 16, cols: int = 900, cut_deg: float = 0.0, clockwise: bool = False,
    seed: int = 0,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.intp]]:
    """A synthetic sweep stored laser by laser, top laser first: ((M, 3) float32 metres,
    (M,) true ring, 0 = lowest). Every laser starts at ``cut_deg`` and turns once; ranges
    5-40 m; 3 % of the returns dropped (no return)."""
    g = np.random.default_rng(seed)
    el = np.radians(np.linspace(10.0, -15.0, beams))  # top first
    az = np.radians(cut_deg) + np.arange(cols) * (2 * np.pi / cols)
    if clockwise:
        az = -az
    pts, ring = [], []
    for b in range(beams):
        keep = g.random(cols) > 0.03
        r = g.uniform(5.0, 40.0, cols)[keep]
        a = az[keep]
        pts.append(np.stack([r * np.cos(el[b]) * np.cos(a), r * np.cos(el[b]) * np.sin(a),
                             r * np.sin(el[b]) * np.ones_like(a)], axis=1))
        ring.append(np.full(a.size, beams - 1 - b))
    return np.concatenate(pts).astype(np.float32), np.concatenate(ring)


@pytest.mark.parametrize("cut", [0.0, 37.5, 180.0, -179.9])
@pytest.mark.parametrize("clockwise", [False, True])
def test_synthetic_laser_major_sweeps_give_their_true_rings(cut: float, clockwise: bool) -> None:
    xyz, truth = laser_major(cut_deg=cut, clockwise=clockwise)
    got = rings_from_order(xyz, 16)
    assert got is not None and got.dtype == np.int16
    np.testing.assert_array_equal(got, truth)


def test_bottom_up_storage_is_numbered_by_elevation_too() -> None:
    xyz, truth = laser_major()
    flipped = np.concatenate([np.flatnonzero(truth == b) for b in range(16)])  # lowest first
    got = rings_from_order(xyz[flipped], 16)
    assert got is not None
    np.testing.assert_array_equal(got, truth[flipped])


def test_points_without_a_return_are_skipped_and_marked() -> None:
    xyz, truth = laser_major()
    holes = xyz.copy()
    holes[::50] = 0.0
    holes[7::50] = np.nan
    got = rings_from_order(holes, 16)
    assert got is not None
    gone = np.zeros(len(xyz), bool)
    gone[::50] = gone[7::50] = True
    assert np.all(got[gone] == -1)
    np.testing.assert_array_equal(got[~gone], truth[~gone])


def test_other_orders_and_counts_are_refused() -> None:
    xyz, truth = laser_major()
    g = np.random.default_rng(1)
    assert rings_from_order(xyz[g.permutation(len(xyz))], 16) is None  # shuffled
    firing = np.argsort(np.arctan2(xyz[:, 1], xyz[:, 0]), kind="stable")
    assert rings_from_order(xyz[firing], 16) is None  # firing (column) order
    assert rings_from_order(xyz, 15) is None and rings_from_order(xyz, 32) is None
    # a laser seen twice (two sweeps of it) is not one laser per turn
    twice = np.concatenate([xyz[truth == 15], xyz])
    assert rings_from_order(twice, 17) is None
    # too few returns for so many rings, bad shapes and counts
    assert rings_from_order(xyz[: 16 * ORDER_MIN_RING_POINTS - 1], 16) is None
    assert rings_from_order(xyz[:, :2], 16) is None
    assert rings_from_order(xyz, 0) is None


@pytest.mark.data
@pytest.mark.parametrize("path", KITTI, ids=lambda p: p.stem)
def test_semantickitti_scans_give_64_rings_of_monotone_elevation(path: Path) -> None:
    require(path)
    xyz = _xyz(path)
    ring = rings_from_order(xyz, 64)
    assert ring is not None and ring.min() == 0 and ring.max() == 63
    # laser-major: each ring one contiguous run, top laser stored first
    assert np.all(np.diff(ring.astype(np.int64)) <= 0)
    counts = np.bincount(ring, minlength=64)
    assert counts.min() > 1000  # measured 1126-1129 (the bottom laser)
    el = _elevation(xyz)
    far = np.linalg.norm(xyz, axis=1) > 4.0
    med = np.array([np.median(el[(ring == k) & far]) for k in range(64)])
    assert np.all(np.diff(med) > 0.2)  # measured gaps 0.23-0.67°
    assert -24.5 < med[0] < -23 and 2 < med[-1] < 3
    # the lasers change where the azimuth crosses the forward direction (the cut), with a
    # drop in elevation there, not at the +-180° wrap
    b = np.flatnonzero(np.diff(ring) != 0)
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    assert np.median(np.abs(az[b + 1])) < 1.0
    assert np.median(el[b + 1] - el[b]) < -0.2


@pytest.mark.data
@pytest.mark.parametrize("path", KITTI[:1], ids=lambda p: p.stem)
def test_a_shuffled_semantickitti_scan_is_refused(path: Path) -> None:
    require(path)
    xyz = _xyz(path)
    assert rings_from_order(xyz[np.random.default_rng(0).permutation(len(xyz))], 64) is None
    assert rings_from_order(xyz, 32) is None and rings_from_order(xyz, 128) is None


@pytest.mark.data
def test_firing_order_velodyne_scans_are_refused() -> None:
    """The RELLIS VLP-32C and the nuScenes HDL-32E store each firing's lasers together: about
    one azimuth wrap in the whole scan."""
    require(RELLIS_VLP_SCAN, NUSCENES)
    vlp = _xyz(RELLIS_VLP_SCAN)
    az = np.arctan2(vlp[:, 1], vlp[:, 0])
    step = np.diff(az)
    assert abs(int(np.count_nonzero(step < -np.pi)) - int(np.count_nonzero(step > np.pi))) <= 1
    assert rings_from_order(vlp, 32) is None
    rows = np.fromfile(NUSCENES, dtype="<f4").reshape(-1, 5)
    hdl32 = np.ascontiguousarray(rows[:, :3])
    assert np.count_nonzero(np.diff(rows[:, 4]) != 0) > len(rows) // 2  # its ring field
    assert rings_from_order(hdl32, 32) is None
