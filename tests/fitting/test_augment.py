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
from tests.simulator import OUSTER_LIKE_GAIN, Plane, default_scene, simulate

OUSTER = builtin_profiles()["ouster-os1-64"]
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


def test_unorganised_scans_and_bad_factors() -> None:
    sim = simulate(default_scene(), cols=256, gain=OUSTER_LIKE_GAIN)
    assert coarse_scan(sim.scan.with_grid(None), 2) is None
    flat = Scan(sim.scan.xyz[sim.hit], sim.scan.intensity[sim.hit])
    assert coarse_scan(sim.scan, 40) is None  # 64 beams: fewer than 2 x 40
    with pytest.raises(InvalidParameter):
        coarse_points(sim.scan, 1)
    for bad in ((1,), (3, 2), (2, 2), (9,)):
        with pytest.raises(InvalidParameter, match="coarse_copies"):
            FusedConfig(coarse_copies=bad)
    assert coarse_params(FeatureParams(target_cols=512), 3).target_cols == 170
    (d,) = prepare(OUSTER, [(flat, sim.labels[sim.hit])], ["flat"])
    assert d.features.grid is None
    assert coarse_copies(d, geometric_segmenter(OUSTER), (2,)) == []


def test_copies_join_the_training_sample_and_the_held_out_parts_are_scored_coarse() -> None:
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
    # An unorganised scan has no beams to keep: no copies, no coarse scores.
    hit = sim.hit  # no-return points dropped, as in a Velodyne file: no grid to find
    flat = uploaded_items([(Scan(sim.scan.xyz[hit], sim.scan.intensity[hit]), sim.labels[hit])],
                          ["flat"])
    fit = fit_fused_streaming(FusedPlan(OUSTER, None, TINY, BLOCKS), flat, final=False)
    assert "coarser_sampling" not in fit.validation
