"""Rings (a scan's ``ring`` field or rings recovered from the point order) as the rows of the
projected normals and of the fused features' projection."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from app.pipeline.alpha import GeometricAlpha
from app.pipeline.features import (
    FeatureParams,
    ProjectedNeighbourhood,
    compute_features,
    make_neighbourhood,
)
from app.pipeline.geometry import (
    ORDER_MAX_SHARED_FRACTION,
    projected_normals,
    ranges,
    ring_projection,
)
from app.pipeline.segmenter import Segmenter
from app.profiles import builtin_profiles
from app.scan import Scan
from app.sensors.velodyne import rings_from_order
from tests.conftest import DATA_DIR, require
from tests.sensors.test_rings_from_order import laser_major

KITTI0 = DATA_DIR / "semantickitti" / "seq00" / "000000.bin"


def _kitti(path: Path) -> Scan:
    rows = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return Scan(np.ascontiguousarray(rows[:, :3]), np.ascontiguousarray(rows[:, 3]))


def _rows_of_points(nbh: ProjectedNeighbourhood) -> npt.NDArray[np.intp]:
    """(N,) image row (0 = top beam) of every point in a cell, -1 for the others."""
    cell = nbh.lay.cell_of
    return np.where(cell >= 0, cell // nbh.lay.wp - nbh.lay.pr, -1)


def test_projection_rows_follow_the_ring_field() -> None:
    xyz, truth = laser_major(beams=16, cols=900)
    rng = ranges(xyz)
    valid = rng > 0
    nbh = ProjectedNeighbourhood(xyz, rng, valid, FeatureParams(), ring=truth)
    assert nbh.lay.h == 16
    np.testing.assert_array_equal(_rows_of_points(nbh), 15 - truth)
    # any numbering of the rings gives the same rows (ranked by elevation)
    renamed = ProjectedNeighbourhood(xyz, rng, valid, FeatureParams(), ring=(truth * 7 + 3))
    np.testing.assert_array_equal(renamed.cells, nbh.cells)


def test_unusable_ring_ids_fall_back_to_the_elevation_histogram() -> None:
    xyz, truth = laser_major(beams=16, cols=900)
    rng = ranges(xyz)
    valid = rng > 0
    plain = ProjectedNeighbourhood(xyz, rng, valid, FeatureParams())
    for bad in (truth - 1.0, truth + 0.5):  # negative ids, non-integers
        got = ProjectedNeighbourhood(xyz, rng, valid, FeatureParams(), ring=bad)
        np.testing.assert_array_equal(got.cells, plain.cells)
        np.testing.assert_array_equal(got.rc, plain.rc)
    same = make_neighbourhood(xyz, rng, valid, None, FeatureParams(), ring=None)
    np.testing.assert_array_equal(same.cells, plain.cells)


@pytest.mark.data
def test_kitti_rings_give_64_rows_to_normals_and_features() -> None:
    require(KITTI0)
    scan = _kitti(KITTI0)
    rng = ranges(scan.xyz)
    valid = (rng > 0.9) & (rng < 120)
    ring = rings_from_order(scan.xyz, 64)
    assert ring is not None
    # normals: the histogram finds no beams; with the rings, one sweep of 64 beams (7.5 % of
    # the returns share a cell: uneven azimuth steps, allowed for rings from the order)
    assert ring_projection(scan.xyz, rng, valid) is None
    proj = ring_projection(scan.xyz, rng, valid, ring, ORDER_MAX_SHARED_FRACTION)
    assert proj is not None and proj.rows == 64
    assert np.all(np.diff(proj.elevations) < 0)
    # features: 64 rows from the rings (91-93 from the elevation histogram)
    nbh = ProjectedNeighbourhood(scan.xyz, rng, valid, FeatureParams(), ring=ring)
    assert nbh.lay.h == 64
    rows = _rows_of_points(nbh)
    np.testing.assert_array_equal(rows[valid], 63 - ring[valid])
    assert ProjectedNeighbourhood(scan.xyz, rng, valid, FeatureParams()).lay.h != 64


@pytest.mark.data
def test_the_hdl64e_segmenter_uses_the_rings_of_a_kitti_scan() -> None:
    require(KITTI0)
    scan = _kitti(KITTI0)
    prof = builtin_profiles()["velodyne-hdl64e"]
    assert prof.rings_from_order and not prof.normals_from_order_rings
    feats = Segmenter(prof, GeometricAlpha(), None).features(scan, geometric_alpha=True)
    assert feats.ring is not None and int(feats.ring.max()) == 63
    assert "rings" in feats.timing_ms
    pf = compute_features(scan.xyz, feats, None, FeatureParams())
    assert pf.neighbourhood.lay.h == 64  # type: ignore[attr-defined]
    # the normals stay the KD-tree's (measured: 99.6 % of the valid returns get one) unless
    # the profile projects them onto the rings too (96.8 %)
    kd_share = feats.normal_ok[feats.valid].mean()
    assert kd_share > 0.99
    proj = prof.model_copy(update={"normals_from_order_rings": True})
    fp = Segmenter(proj, GeometricAlpha(), None).features(scan, geometric_alpha=True)
    assert 0.95 < fp.normal_ok[fp.valid].mean() < kd_share
    rng = ranges(scan.xyz)
    valid = (rng > prof.min_range_m) & (rng < prof.max_range_m)
    want = projected_normals(scan.xyz, rng, valid, prof.normals.max_range_jump,
                             ring=feats.ring, max_shared=ORDER_MAX_SHARED_FRACTION)
    assert want is not None
    np.testing.assert_array_equal(fp.normal_ok, want[1] & fp.valid)
    # a scan's own ring field wins over the order
    own = feats.ring.astype(np.float32)
    scan2 = Scan(scan.xyz, scan.intensity, None, {"ring": own})
    f2 = Segmenter(prof, GeometricAlpha(), None).features(scan2, geometric_alpha=True)
    assert f2.ring is not None and "rings" not in f2.timing_ms
    # without the flag, nothing changes
    off = prof.model_copy(update={"rings_from_order": False})
    f3 = Segmenter(off, GeometricAlpha(), None).features(scan, geometric_alpha=True)
    assert f3.ring is None


def test_a_profile_without_the_flag_ignores_a_laser_major_order() -> None:
    xyz, _ = laser_major(beams=32, cols=1800)
    scan = Scan(xyz, np.full(len(xyz), 10.0, np.float32))
    vlp = builtin_profiles()["velodyne-vlp32c"]
    assert not vlp.rings_from_order
    assert Segmenter(vlp, GeometricAlpha(), None).features(scan, geometric_alpha=True).ring is None
