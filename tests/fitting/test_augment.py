"""Coarse copies: a labelled scan as a sensor with k times coarser sampling sees it, in the
training sample and in the held-out scores (``coarser_sampling``)."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import InvalidParameter
from app.fitting.augment import coarse_params, coarse_points, coarse_scan
from app.fitting.fused_stream import FusedPlan, fit_fused_streaming
from app.fitting.fused_train import FusedConfig
from app.fitting.labelled import BLOCKS, coarse_copies, geometric_segmenter, groupings, prepare
from app.fitting.scans import uploaded_items
from app.pipeline.features import FeatureParams
from app.profiles import builtin_profiles
from app.scan import Grid, Scan
from tests.conftest import DATA_DIR, require
from tests.simulator import OUSTER_LIKE_GAIN, Plane, default_scene, simulate, unorganised

OUSTER = builtin_profiles()["ouster-os1-64"]
KITTI0 = DATA_DIR / "semantickitti" / "seq00" / "000000.bin"
TINY = FusedConfig(hidden=(8,), epochs=2, max_rows_per_class=800, min_class_rows=20)


@pytest.mark.parametrize("order", ["column-major", "beam-major"])
def test_coarse_points_are_every_kth_beam_in_the_grid_order(order: str) -> None:
    grid = Grid(6, 4, order)  # type: ignore[arg-type]
    image = grid.to_image(np.arange(24))
    idx = coarse_points(Scan(np.zeros((24, 3), np.float32), np.zeros(24, np.float32), grid), 2)
    assert idx is not None
    # Rows 0, 2, 4 of the image, flattened as a 3 x 4 grid of the same order.
    np.testing.assert_array_equal(Grid(3, 4, order).to_image(idx),  # type: ignore[arg-type]
                                  image[::2])


def test_a_coarse_copy_is_the_scan_of_a_sensor_with_every_kth_beam() -> None:
    elev = np.linspace(16.6, -16.6, 64)  # degrees, top beam first
    full = simulate(default_scene(), cols=512, elevation_deg=elev, gain=OUSTER_LIKE_GAIN)
    sparse = simulate(default_scene(), rows=32, cols=512, elevation_deg=elev[::2],
                      gain=OUSTER_LIKE_GAIN)
    copy = coarse_scan(full.scan, 2)
    assert copy is not None
    scan, idx = copy
    assert scan.grid == Grid(32, 512, "column-major")
    np.testing.assert_array_equal(scan.xyz, sparse.scan.xyz)
    np.testing.assert_array_equal(scan.intensity, sparse.scan.intensity)
    np.testing.assert_array_equal(full.labels[idx], sparse.labels)


def test_a_copy_samples_an_object_as_the_scan_would_at_k_times_its_range() -> None:
    """A 1 m x 1.8 m board (over the ground) at 6 m in the copy (every 2nd beam, 2x wider
    cells) gets about the cells the full scan gives the same board at 12 m (measured: 120
    and 121): the point of the copies."""
    def board(x: float) -> Plane:
        return Plane((1.0, 0.0, 0.0), x, 0.3, 17, ((x - 0.01, x + 0.01), (-0.5, 0.5),
                                                    (-1.0, 0.8)))

    params = FeatureParams()
    seg = geometric_segmenter(OUSTER)
    cells = {}
    for name, x, factor in (("near copy", 6.0, 2), ("far scan", 12.0, 1)):
        sim = simulate([default_scene()[0], board(x)], cols=2048, gain=OUSTER_LIKE_GAIN)
        (d,) = prepare(OUSTER, [(sim.scan, sim.labels)], [name])
        g = coarse_copies(d, seg, (factor,))[0] if factor > 1 else d
        assert g.feature_params(params).target_cols == 512 // factor
        pf = groupings(g, FusedConfig())[0]
        cells[name] = int((g.labels[pf.points] == 17).sum())
    assert cells["far scan"] > 20
    assert abs(cells["near copy"] - cells["far scan"]) <= 0.25 * cells["far scan"], cells


def test_bad_factors_and_scans_without_enough_beams() -> None:
    sim = simulate(default_scene(), cols=256, gain=OUSTER_LIKE_GAIN)
    assert coarse_scan(sim.scan.with_grid(None), 2) is None  # no grid: no rows to keep
    assert coarse_scan(sim.scan, 40) is None  # 64 beams: fewer than 2 x 40
    with pytest.raises(InvalidParameter):
        coarse_points(sim.scan, 1)
    for bad in ((1,), (3, 2), (2, 2), (9,)):
        with pytest.raises(InvalidParameter, match="coarse_copies"):
            FusedConfig(coarse_copies=bad)
    assert coarse_params(FeatureParams(target_cols=512), 3).target_cols == 170
    assert coarse_params(FeatureParams(target_cols=1024), 2).target_cols == 512


@pytest.mark.parametrize("own_ring", [False, True])
def test_an_unorganised_copy_keeps_every_kth_beam(own_ring: bool) -> None:
    """A Velodyne-like scan (32 beams, no-return points dropped, shuffled): its copy is the
    same sensor's scan with every 2nd beam, whether the beams come from the elevation
    histogram or from the scan's own ring field (then renumbered for the copy)."""
    velodyne = builtin_profiles()["velodyne-vlp32c"]
    elev = np.linspace(10.0, -20.0, 32)
    full = simulate(default_scene(), rows=32, cols=1024, elevation_deg=elev,
                    gain=OUSTER_LIKE_GAIN)
    if own_ring:  # the ROS driver's numbering: 0 = lowest beam
        full.scan.extra["ring"] = (31 - full.grid.to_flat(
            np.repeat(np.arange(32)[:, None], 1024, axis=1))).astype(np.uint16)
    flat = unorganised(full, seed=4)
    (d,) = prepare(velodyne, [(flat.scan, flat.labels)], ["flat"])
    assert d.features.grid is None
    (copy,) = coarse_copies(d, geometric_segmenter(velodyne), (2,))
    assert copy.coarse == 2 and copy.features.grid is None
    assert copy.feature_params(FeatureParams(target_cols=1024)).target_cols == 512
    # The kept beams are rows 0, 2, 4, ... (the top beam first), in the scan's order.
    p = flat.scan.xyz
    beam_of = np.round((10.0 - np.degrees(np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))))
                       / (30.0 / 31)).astype(int)
    assert set(np.unique(beam_of)) == set(range(32))
    keep = beam_of % 2 == 0
    np.testing.assert_array_equal(copy.scan.xyz, p[keep])
    np.testing.assert_array_equal(copy.labels, flat.labels[keep])
    if own_ring:
        np.testing.assert_array_equal(np.sort(np.unique(copy.scan.extra["ring"])),
                                      np.arange(16))


def test_copies_join_the_training_sample_and_held_out_parts_are_scored_coarse() -> None:
    sim = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, noise_range_m=0.01,
                   seed=3)
    items = uploaded_items([(sim.scan, sim.labels)], ["sim"])
    fits = {c: fit_fused_streaming(FusedPlan(OUSTER, None, FusedConfig(
        hidden=(8,), epochs=2, max_rows_per_class=10**6, min_class_rows=20, coarse_copies=c),
        BLOCKS), items) for c in ((), (2,))}
    rows = {c: int(f.stats.sample.y.size) for c, f in fits.items()}
    # Every labelled point is a training row once (in one of its scan's groupings), so the
    # copy (every 2nd beam) adds about half the scan's rows.
    assert 0.45 * rows[()] < rows[(2,)] - rows[()] < 0.55 * rows[()], rows
    # Labelled points are the scan's own, whatever the copies.
    assert fits[(2,)].stats.labelled == fits[()].stats.labelled
    for fit in fits.values():
        coarse = fit.validation["coarser_sampling"]
        assert set(coarse) == {"computed_on", "2x", "3x"}
        for k in ("2x", "3x"):
            # The held-out parts of the copies: every 2nd (3rd) beam of each block's points.
            n = coarse[k]["paper_protocol"]["points"]
            full = fit.validation["fused_smoothed"]["paper_protocol"]["points"]
            assert 0.2 * full < n < 0.7 * full
    # An unorganised scan keeps every k-th of the beams its projection finds: copies and
    # coarse scores too.
    hit = sim.hit  # no-return points dropped, as in a Velodyne file: no grid to find
    flat = uploaded_items([(Scan(sim.scan.xyz[hit], sim.scan.intensity[hit]), sim.labels[hit])],
                          ["flat"])
    fit = fit_fused_streaming(FusedPlan(OUSTER, None, TINY, BLOCKS), flat, final=False)
    v = fit.validation
    assert v["coarser_sampling"]["2x"]["paper_protocol"]["points"] == pytest.approx(
        v["fused_smoothed"]["paper_protocol"]["points"] / 2, rel=0.15)


def test_a_kitti_copy_keeps_every_2nd_laser_of_the_rings_from_its_order() -> None:
    """SemanticKITTI frames are laser-major: the HDL-64E profile recovers their 64 rings from
    the order. The copy holds the returns of every 2nd laser (from the top), and those rings,
    renumbered, stay the rows of its projection (the order of a copy no longer gives them)."""
    require(KITTI0)
    rows = np.fromfile(KITTI0, dtype="<f4").reshape(-1, 4)
    scan = Scan(np.ascontiguousarray(rows[:, :3]), np.ascontiguousarray(rows[:, 3]))
    hdl = builtin_profiles()["velodyne-hdl64e"]
    (d,) = prepare(hdl, [(scan, np.zeros(len(scan), np.uint32))], ["kitti"])
    ring = d.features.ring
    assert ring is not None and np.unique(ring[d.features.valid]).size == 64
    (copy,) = coarse_copies(d, geometric_segmenter(hdl), (2,))
    # The driver's numbering: 0 = lowest laser, so the top one is 63: keep 63, 61, ..., 1.
    keep = d.features.valid & (ring % 2 == 1)
    np.testing.assert_array_equal(copy.scan.xyz, scan.xyz[keep])
    assert copy.features.ring is not None
    np.testing.assert_array_equal(copy.features.ring, (63 - ring[keep]) // 2)
    pf = groupings(copy, FusedConfig(params=FeatureParams(target_cols=1024)))[0]
    assert pf.neighbourhood.lay.h == 32  # type: ignore[attr-defined]
