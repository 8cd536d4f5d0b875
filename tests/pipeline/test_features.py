"""Fused-classifier features on simulated scans: exact physics where physics gives it."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter
from app.pipeline.alpha import GeometricAlpha
from app.pipeline.features import (
    FEATURE_NAMES,
    PROJECTION_PHASES,
    FeatureParams,
    PointFeatures,
    beam_rows,
    column_stride,
    compute_features,
    phases,
)
from app.pipeline.segmenter import ScanFeatures, Segmenter
from app.profiles import builtin_profiles
from tests.simulator import (
    GRASS,
    GROUND_Z,
    OUSTER_LIKE_GAIN,
    PERSON,
    TREE,
    SimulatedScan,
    default_scene,
    simulate,
    unorganised,
)

PROFILE = builtin_profiles()["ouster-os1-64"]
VELODYNE = builtin_profiles()["velodyne-vlp32c"]


def _physics(sim: SimulatedScan, profile: object = PROFILE) -> ScanFeatures:
    return Segmenter(profile, GeometricAlpha(), None).features(sim.scan)  # type: ignore[arg-type]


@pytest.fixture(scope="module")
def sim() -> SimulatedScan:
    return simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN)


@pytest.fixture(scope="module")
def phys(sim: SimulatedScan) -> ScanFeatures:
    return _physics(sim)


@pytest.fixture(scope="module")
def feats(sim: SimulatedScan, phys: ScanFeatures) -> PointFeatures:
    return compute_features(sim.scan.xyz, phys, phys.grid, FeatureParams(), FEATURE_NAMES)


def col(pf: PointFeatures, name: str) -> np.ndarray:
    return pf.matrix[:, pf.names.index(name)]


def truth(pf: PointFeatures, sim: SimulatedScan) -> np.ndarray:
    return sim.labels[pf.points]


def test_every_row_is_a_distinct_valid_point(feats: PointFeatures, phys: ScanFeatures) -> None:
    pts = feats.points
    assert feats.matrix.shape == (pts.size, len(FEATURE_NAMES))
    assert feats.matrix.dtype == np.float32 and np.isfinite(feats.matrix).all()
    assert np.unique(pts).size == pts.size
    assert phys.valid[pts].all()
    # 1024 columns at the default 512-column target: one primary point per 2 columns
    assert column_stride(1024, 512) == 2
    assert pts.size == pytest.approx(phys.valid.sum() / 2, rel=0.05)


def test_height_above_ground_of_the_ground_plane_is_zero(
    feats: PointFeatures, sim: SimulatedScan
) -> None:
    ground = truth(feats, sim) == GRASS
    assert ground.sum() > 1000
    # a flat plane: every point is the lowest of its cell (float32 rounding only)
    assert np.max(col(feats, "height_fine")[ground]) < 0.02
    np.testing.assert_allclose(col(feats, "height_above_sensor_ground")[ground], 0.0, atol=1e-4)


def test_height_above_sensor_ground_is_the_height_above_the_ground(
    feats: PointFeatures, sim: SimulatedScan
) -> None:
    wall = truth(feats, sim) == TREE
    z = sim.scan.xyz[feats.points, 2]
    np.testing.assert_allclose(col(feats, "height_above_sensor_ground")[wall],
                               z[wall] - GROUND_Z, atol=1e-4)
    # the wall stands on the ground: its top is 7.7 m above it
    assert col(feats, "height_coarse")[wall].max() == pytest.approx(np.sqrt(7.7), abs=0.05)


def test_verticality_of_wall_and_ground(feats: PointFeatures, sim: SimulatedScan) -> None:
    lab = truth(feats, sim)
    ok = col(feats, "normal_ok") == 1
    assert np.median(col(feats, "normal_z")[(lab == TREE) & ok]) < 0.02
    assert np.median(col(feats, "normal_z")[(lab == GRASS) & ok]) > 0.999


def test_planes_have_no_scatter_and_the_wall_is_planar(
    feats: PointFeatures, sim: SimulatedScan
) -> None:
    lab = truth(feats, sim)
    full = col(feats, "win_fill") == 1  # interior points: the whole 5 x 3 window on the plane
    wall = (lab == TREE) & full
    assert wall.sum() > 500
    assert np.percentile(col(feats, "scattering")[wall], 95) < 1e-3
    # 5 beams tall (0.53° apart) x 3 cells wide (2 columns of 0.35° each) at 15 m: a patch
    assert np.median(col(feats, "planarity")[wall]) > 0.3
    np.testing.assert_allclose(
        col(feats, "linearity") + col(feats, "planarity") + col(feats, "scattering"),
        np.where(feats.matrix[:, FEATURE_NAMES.index("win_fill")] * 15 >= 3, 1.0, 0.0),
        atol=1e-3,
    )
    assert np.median(col(feats, "win_normal_coherence")[wall]) > 0.999


def test_range_noise_raises_scatter() -> None:
    noisy = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, noise_range_m=0.05)
    ph = _physics(noisy)
    pf = compute_features(noisy.scan.xyz, ph, ph.grid, FeatureParams(), FEATURE_NAMES)
    wall = (noisy.labels[pf.points] == TREE) & (col(pf, "win_fill") == 1)
    assert np.median(col(pf, "scattering")[wall]) > 0.01
    assert np.median(col(pf, "win_z_std")[wall]) > 0


def test_windows_do_not_cross_depth_edges(feats: PointFeatures, sim: SimulatedScan) -> None:
    """The person stands 7 m in front of the wall: no person window holds a wall point."""
    nbh = feats.neighbourhood
    chans = np.zeros((2, nbh.cells.shape[0]), dtype=np.float32)
    lab_cells = np.zeros(nbh.cells.shape[0], dtype=np.uint32)
    ok = nbh.cells < nbh.n_points
    lab_cells[ok] = sim.labels[nbh.cells[ok]]
    chans[0] = (lab_cells == TREE) & (nbh.rc > 0)
    chans[1] = (lab_cells == PERSON) & (nbh.rc > 0)
    nbh.fill_padding(chans)
    sums = nbh.window_sums(chans)
    person_rows = feats.rows[sim.labels[feats.points] == PERSON]
    assert person_rows.size > 20
    # (its feet touch the ground, which is at the same range: ground points may join)
    np.testing.assert_array_equal(sums[0, person_rows], 0.0)
    assert sums[1, person_rows].min() >= 3
    # the edge cuts the window: the silhouette's points see fewer neighbours
    fill = col(feats, "win_fill")[sim.labels[feats.points] == PERSON]
    assert fill.min() < fill.max() <= 1.0


def test_log_rho_is_the_papers_calibration_with_geometric_alpha(
    feats: PointFeatures, sim: SimulatedScan
) -> None:
    """Noise-free physics: ρ̂ = I R² / cos α = gain ρ (cos α from the estimated normal)."""
    defined = (col(feats, "rho_defined") == 1) & (col(feats, "win_fill") == 1)
    lab = truth(feats, sim)
    for cls in (GRASS, TREE):
        m = defined & (lab == cls)
        expected = np.log(OUSTER_LIKE_GAIN * sim.rho[feats.points][m])
        # ln(1 + I R²) - ln cos α; the +1 is negligible against ~1e4 counts m²
        assert np.median(np.abs(col(feats, "log_rho")[m] - expected)) < 0.01
    near = col(feats, "sqrt_range") ** 2 <= 6.0
    np.testing.assert_array_equal(col(feats, "rho_defined")[near], 0.0)
    np.testing.assert_array_equal(col(feats, "log_rho")[near], col(feats, "log_irr")[near])


def test_every_valid_point_gets_its_cells_label_back(
    feats: PointFeatures, sim: SimulatedScan, phys: ScanFeatures
) -> None:
    """Cell labels = their primary's truth: secondary points across a depth edge take the
    neighbouring cell whose range matches theirs, so almost every point gets its own truth."""
    row_truth = sim.labels[feats.points]
    out = feats.labels_from_rows(row_truth)
    assert out.shape == (len(sim.scan),) and out.dtype == np.uint32
    assert np.all(out[phys.valid] != 0)
    assert np.all(out[~phys.valid] == 0)
    agree = np.mean(out[phys.valid] == sim.labels[phys.valid])
    assert agree > 0.998


def test_unorganised_features_agree_with_the_organised_ones(sim: SimulatedScan) -> None:
    un = unorganised(sim)
    ph_o = _physics(sim)
    ph_u = _physics(un, VELODYNE.model_copy(update={"reference_profile": None}))
    assert ph_u.grid is None
    params = FeatureParams(target_cols=1024, unorganised="knn")  # every point is a row
    po = compute_features(sim.scan.xyz, ph_o, ph_o.grid, params, FEATURE_NAMES)
    pu = compute_features(un.scan.xyz, ph_u, None, params, FEATURE_NAMES)
    assert pu.points.size == ph_u.valid.sum()
    # point-wise features are the same numbers; match points by their coordinates
    key_o = {tuple(p): i for i, p in enumerate(sim.scan.xyz[po.points])}
    idx = np.array([key_o.get(tuple(p), -1) for p in un.scan.xyz[pu.points]])
    both = idx >= 0
    assert both.mean() > 0.95
    for name in ("log_irr", "sqrt_range", "height_fine", "height_above_sensor_ground"):
        np.testing.assert_allclose(col(pu, name)[both], col(po, name)[idx[both]], atol=1e-5)
    ground = un.labels[pu.points] == GRASS
    assert np.median(col(pu, "normal_z")[ground]) > 0.99
    labels = pu.labels_from_rows(un.labels[pu.points])
    np.testing.assert_array_equal(labels[ph_u.valid], un.labels[ph_u.valid])


def test_projection_finds_the_beams_and_labels_every_point(sim: SimulatedScan) -> None:
    """An unorganised scan projected into beams x azimuth bins behaves like a range image."""
    un = unorganised(sim)
    ph = _physics(un, VELODYNE.model_copy(update={"reference_profile": None}))
    r = ph.rng[ph.valid]
    elev = np.degrees(np.arcsin(un.scan.xyz[ph.valid, 2] / r)).astype(np.float32)
    rows, n_rows = beam_rows(elev)
    # the simulated sensor's 64 beams, 0.53° apart: every well-sampled beam is one row
    truth_rows = np.round((16.6 - elev) / (33.2 / 63)).astype(int)
    sizes = np.bincount(truth_rows)
    assert 62 <= n_rows <= 64
    found = [np.unique(rows[truth_rows == t]) for t in np.flatnonzero(sizes >= 100)]
    assert all(f.size == 1 for f in found)
    assert np.all(np.diff([int(f[0]) for f in found]) > 0)  # top-down, one row per beam
    pf = compute_features(un.scan.xyz, ph, None, FeatureParams(target_cols=512),
                          FEATURE_NAMES)
    assert 0.4 * ph.valid.sum() < pf.points.size < 0.6 * ph.valid.sum()  # 2 points per bin
    wall = (un.labels[pf.points] == TREE) & (col(pf, "win_fill") == 1)
    assert wall.sum() > 200
    assert np.median(col(pf, "normal_z")[wall]) < 0.02
    assert np.percentile(col(pf, "scattering")[wall], 95) < 1e-3
    out = pf.labels_from_rows(un.labels[pf.points])
    assert np.all(out[ph.valid] != 0) and np.all(out[~ph.valid] == 0)
    assert np.mean(out[ph.valid] == un.labels[ph.valid]) > 0.995


def test_phases_cover_every_column_grouping(sim: SimulatedScan, phys: ScanFeatures) -> None:
    params = FeatureParams()
    assert list(phases(phys.grid, params)) == [0, 1]
    assert list(phases(None, params)) == list(range(PROJECTION_PHASES))
    assert list(phases(None, FeatureParams(unorganised="knn"))) == [0]
    p0 = compute_features(sim.scan.xyz, phys, phys.grid, params, phase=0)
    p1 = compute_features(sim.scan.xyz, phys, phys.grid, params, phase=1)
    # the two groupings' primary points are (almost) disjoint and together cover the scan
    assert np.intersect1d(p0.points, p1.points).size < 0.01 * p0.points.size
    assert np.union1d(p0.points, p1.points).size == pytest.approx(phys.valid.sum(), rel=0.01)
    with pytest.raises(InvalidParameter):
        compute_features(sim.scan.xyz, phys, phys.grid, params, phase=2)


def test_bad_names_and_parameters_are_refused(
    sim: SimulatedScan, phys: ScanFeatures
) -> None:
    with pytest.raises(InvalidParameter):
        compute_features(sim.scan.xyz, phys, phys.grid, names=["log_irr", "nonsense"])
    with pytest.raises(InvalidParameter):
        compute_features(sim.scan.xyz, phys, phys.grid, names=["log_irr", "log_irr"])
    with pytest.raises(InvalidParameter):
        FeatureParams(max_range_jump=1.5)
    with pytest.raises(InvalidParameter):
        FeatureParams.from_dict({"half_rows": 1, "bogus": 2})
    p = FeatureParams(half_rows=1, knn=8)
    assert FeatureParams.from_dict(p.to_dict()) == p
    with pytest.raises(BadInput):
        compute_features(sim.scan.xyz[:10], phys, phys.grid)
