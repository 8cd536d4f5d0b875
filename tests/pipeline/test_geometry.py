"""Geometry of a scan: ranges, beam vectors, normals, α and the range-image check."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter
from app.pipeline.geometry import (
    beam_directions,
    columns_sweep_one_turn,
    cos_incidence,
    estimate_normals,
    geometric_alpha,
    grid_is_plausible,
    grid_shifts,
    organised_normals,
    projected_normals,
    ranges,
    ring_projection,
    stagger_shifts,
    take_rows,
    unorganised_normals,
)
from app.pipeline.geometry.organised import _smallest_eigenvector
from app.profiles import NormalParams
from app.scan import Grid, Scan
from tests.conftest import DATA_DIR, RELLIS_OS1_LABELS, RELLIS_OS1_SCAN, require
from tests.simulator import (
    GRASS,
    OUSTER_LIKE_GAIN,
    TREE,
    Plane,
    SimulatedScan,
    default_scene,
    simulate,
    unorganised,
)

OS2 = DATA_DIR / "ouster-sdk" / "OS-2-128-U1_v2.3.0_1024x10_frame1259_xyz_sig65535.bin"
OS2_RAW = DATA_DIR / "ouster-sdk" / "OS-2-128-U1_v2.3.0_1024x10_frame1259_raw.npz"
RELLIS_GRID = Grid(64, 2048, "column-major")
#: The OS1-64 stagger of the RELLIS scan, roughly (degrees, 4-beam pattern).
STAGGER = np.tile([-2.1, -0.9, 0.4, 2.5], 16)
METHODS = ("smooth", "pca", "cross")


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Unsigned angle between rows of a and b, degrees."""
    cos = np.abs(np.sum(a.astype(np.float64) * b, axis=-1))
    return np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))


def images(sim: SimulatedScan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    g = sim.grid
    r = ranges(sim.scan.xyz)
    return g.to_image(sim.scan.xyz), g.to_image(r), g.to_image(r > 0)


def load_xyz(path: Path) -> np.ndarray:
    return np.ascontiguousarray(np.fromfile(path, dtype="<f4").reshape(-1, 4)[:, :3])


@pytest.fixture(scope="module")
def clean() -> SimulatedScan:
    return simulate(default_scene())


@pytest.fixture(scope="module")
def noisy() -> SimulatedScan:
    return simulate(default_scene(), noise_range_m=0.015, seed=1)


# ---------------------------------------------------------------------------- basics
def test_ranges_and_beam_directions() -> None:
    xyz = np.array([[3, 4, 0], [0, 0, 0], [0, 0, -2], [1, 2, 2]], dtype=np.float32)
    r = ranges(xyz)
    assert r.dtype == np.float32
    np.testing.assert_allclose(r, [5, 0, 2, 3])
    l = beam_directions(xyz, r)  # noqa: E741
    assert l.dtype == np.float32
    expected = np.array([[0.6, 0.8, 0], [0, 0, 0], [0, 0, -1], [1 / 3, 2 / 3, 2 / 3]])
    np.testing.assert_allclose(l, expected, atol=1e-7)
    with pytest.raises(BadInput):
        ranges(np.zeros((4, 2), np.float32))
    with pytest.raises(BadInput):
        beam_directions(xyz, r[:3])


def test_cos_incidence_and_alpha_exact() -> None:
    n = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 0, 0]], dtype=np.float32)
    l = np.array(  # noqa: E741
        [[0, 0, -1], [0, 0, -1], [np.sqrt(0.5), np.sqrt(0.5), 0], [1, 0, 0]], dtype=np.float32
    )
    np.testing.assert_allclose(cos_incidence(n, l), [1, 1, np.sqrt(0.5), 0], atol=1e-7)
    np.testing.assert_allclose(geometric_alpha(n, l), [0, 0, np.pi / 4, np.pi / 2], atol=1e-3)
    # Rounding above 1 is clipped, never NaN.
    c = cos_incidence(np.array([[0.0, 0.0, 1.0000001]], np.float32), n[:1])
    assert c[0] == 1.0
    with pytest.raises(BadInput):
        cos_incidence(n, l[:2])


def test_geometric_alpha_equals_simulated_alpha(clean: SimulatedScan) -> None:
    hit = clean.hit
    l = beam_directions(clean.scan.xyz, ranges(clean.scan.xyz))  # noqa: E741
    alpha = geometric_alpha(clean.normals, l)
    # float32 arccos near 0 resolves ~5e-4 rad; compare cosines tightly as well.
    np.testing.assert_allclose(alpha[hit], clean.alpha[hit], atol=1e-3)
    np.testing.assert_allclose(np.cos(alpha[hit]), np.cos(clean.alpha[hit]), atol=1e-6)
    # And with estimated normals where they are exact (noise-free plane interiors; the plain
    # cross product is exact there).
    x, r, v = images(clean)
    n_img, ok_img = organised_normals(x, r, v, 0.1, method="cross")
    n, ok = clean.grid.to_flat(n_img), clean.grid.to_flat(ok_img)
    exact = ok & (angle_deg(n, clean.normals) < 0.01)
    assert exact.sum() > 0.8 * ok.sum()
    np.testing.assert_allclose(geometric_alpha(n, l)[exact], clean.alpha[exact], atol=1e-3)


# ---------------------------------------------------------------------------- organised
@pytest.mark.parametrize("method", METHODS)
def test_organised_normals_exact_on_noise_free_planes(clean: SimulatedScan, method: str) -> None:
    x, r, v = images(clean)
    n, ok = organised_normals(x, r, v, 0.1, method=method)  # type: ignore[arg-type]
    assert n.shape == (64, 2048, 3) and n.dtype == np.float32 and ok.shape == (64, 2048)
    err = angle_deg(n, clean.grid.to_image(clean.normals))[ok]
    # Measured: median 0.00° (cross, pca) / 0.03° (smooth: curvature of R on a plane);
    # 90th percentile 0.02° / 0.18°; the rest are creases (wall on the ground).
    assert np.median(err) < 0.05
    assert np.percentile(err, 90) < 0.3
    assert ok.sum() > 0.85 * v.sum()
    assert not ok[~v].any() and np.all(n[~ok] == 0)
    np.testing.assert_allclose(np.linalg.norm(n[ok], axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize(("method", "bound"), [("smooth", 0.8), ("pca", 1.5), ("cross", 5.0)])
def test_organised_normals_under_range_noise(noisy: SimulatedScan, method: str,
                                             bound: float) -> None:
    """σ = 1.5 cm range noise. Measured medians: smooth 0.56°, pca 1.23°, cross 4.13°."""
    x, r, v = images(noisy)
    n, ok = organised_normals(x, r, v, 0.1, method=method)  # type: ignore[arg-type]
    err = angle_deg(n, noisy.grid.to_image(noisy.normals))[ok]
    assert np.median(err) < bound


def test_default_method_beats_plain_cross_product(noisy: SimulatedScan) -> None:
    x, r, v = images(noisy)
    truth = noisy.grid.to_image(noisy.normals)
    n_s, ok_s = organised_normals(x, r, v, 0.1)
    n_c, ok_c = organised_normals(x, r, v, 0.1, method="cross")
    assert np.median(angle_deg(n_s, truth)[ok_s]) < 0.3 * np.median(angle_deg(n_c, truth)[ok_c])


def test_staggered_scan_is_destaggered() -> None:
    s = simulate(default_scene(), noise_range_m=0.015, seed=2, beam_azimuth_deg=STAGGER)
    x, r, v = images(s)
    truth = s.grid.to_image(s.normals)
    shifts = stagger_shifts(x, v)
    expected = np.round(STAGGER * 2048 / 360).astype(int)
    np.testing.assert_array_equal(shifts - shifts[0], expected - expected[0])
    n, ok = organised_normals(x, r, v, 0.1)
    wall = ok & (s.grid.to_image(s.labels) == TREE)
    # Measured 1.4° on the wall (0.7° overall); without destaggering the vertical tangent
    # runs ~2° sideways and the wall error is several times larger.
    assert np.median(angle_deg(n, truth)[wall]) < 2.0
    n0, ok0 = organised_normals(x, r, v, 0.1, column_shifts=np.zeros(64, np.int64))
    wall0 = ok0 & (s.grid.to_image(s.labels) == TREE)
    assert np.median(angle_deg(n0, truth)[wall0]) > 2 * np.median(angle_deg(n, truth)[wall])


def test_unstaggered_scan_needs_no_shift(clean: SimulatedScan) -> None:
    x, _, v = images(clean)
    assert not stagger_shifts(x, v).any()


@pytest.mark.parametrize("method", METHODS)
def test_normals_face_the_sensor(noisy: SimulatedScan, method: str) -> None:
    x, r, v = images(noisy)
    n, ok = organised_normals(x, r, v, 0.1, method=method)  # type: ignore[arg-type]
    assert np.all(np.sum(n * x, axis=-1)[ok] <= 0)


@pytest.mark.parametrize("method", METHODS)
def test_depth_edges_are_not_straddled(method: str) -> None:
    """A wall floating 0.7 m above the ground: seen from the sensor, its lower and side
    borders are depth edges against the ground 8+ m behind. Every ok normal there is the
    normal of its own surface; without the gate (jump 1.0) the edges are blends."""
    scene = [
        Plane((0.0, 0.0, 1.0), -1.7, 0.25, GRASS),
        Plane((1.0, 0.0, 0.0), 12.0, 0.45, TREE, ((11.0, 13.0), (-6.0, 6.0), (-1.0, 3.0))),
    ]
    s = simulate(scene)
    x, r, v = images(s)
    truth = s.grid.to_image(s.normals)
    lab = s.grid.to_image(s.labels)
    edge = np.zeros_like(v)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            nb = np.roll(np.roll(lab, -dc, axis=1), -dr, axis=0)
            edge |= (nb != lab) & (nb != 0) & (lab != 0)
    assert edge.sum() > 300
    n, ok = organised_normals(x, r, v, 0.1, method=method)  # type: ignore[arg-type]
    err = angle_deg(n, truth)
    assert (ok & edge).sum() > 0.5 * edge.sum()
    assert err[ok].max() < 0.5  # measured 0.34° (smooth), 0.02° (pca, cross)
    n1, ok1 = organised_normals(x, r, v, 1.0, method=method)  # type: ignore[arg-type]
    assert angle_deg(n1, truth)[ok1 & edge].max() > 45


def test_columns_wrap_around_in_azimuth(clean: SimulatedScan) -> None:
    """The wall spans azimuth 0, i.e. columns 0 and 2047. With columns 1-2 missing, column 0
    has a horizontal neighbour only across the seam."""
    x, r, v = images(clean)
    v = v.copy()
    v[:, 1:3] = False
    truth = clean.grid.to_image(clean.normals)
    wall = clean.grid.to_image(clean.labels)[:, 0] == TREE
    # Rows of the wall away from its top and from the crease where it meets the ground.
    inner = np.flatnonzero(wall & np.roll(wall, 2) & np.roll(wall, -2) & v[:, 0] & v[:, 2047])
    assert inner.size > 10
    for method in METHODS:
        n, ok = organised_normals(x, r, v, 0.1, wrap=True, method=method)  # type: ignore[arg-type]
        assert ok[inner, 0].all(), method
        assert angle_deg(n[inner, 0], truth[inner, 0]).max() < 0.5
        _, ok2 = organised_normals(x, r, v, 0.1, wrap=False, method=method)  # type: ignore[arg-type]
        assert not ok2[:, 0].any(), method


def test_rolled_image_gives_rolled_normals(noisy: SimulatedScan) -> None:
    x, r, v = images(noisy)
    n, ok = organised_normals(x, r, v, 0.1)
    k = 700
    nr, okr = organised_normals(
        np.roll(x, k, axis=1), np.roll(r, k, axis=1), np.roll(v, k, axis=1), 0.1
    )
    np.testing.assert_array_equal(okr, np.roll(ok, k, axis=1))
    np.testing.assert_allclose(nr, np.roll(n, k, axis=1), atol=1e-5)


def test_invalid_and_non_finite_points_get_no_normal(noisy: SimulatedScan) -> None:
    x, r, v = images(noisy)
    x = x.copy()
    r = r.copy()
    x[~v] = np.nan  # no-return points carrying NaN instead of zeros
    r[~v] = np.nan
    for method in METHODS:
        n, ok = organised_normals(x, r, v, 0.1, method=method)  # type: ignore[arg-type]
        assert np.isfinite(n).all()
        assert not ok[~v].any()
        assert ok.sum() > 0.8 * v.sum()


def test_organised_normals_reject_bad_input() -> None:
    x = np.zeros((4, 8, 3), np.float32)
    r = np.zeros((4, 8), np.float32)
    v = np.zeros((4, 8), bool)
    with pytest.raises(BadInput):
        organised_normals(x[..., :2], r, v, 0.1)
    with pytest.raises(BadInput):
        organised_normals(x, r[:3], v, 0.1)
    with pytest.raises(InvalidParameter):
        organised_normals(x, r, v, 0.0)
    with pytest.raises(InvalidParameter):
        organised_normals(x, r, v, 1.5)
    with pytest.raises(InvalidParameter):
        organised_normals(x, r, v, 0.1, method="magic")  # type: ignore[arg-type]
    with pytest.raises(BadInput):
        organised_normals(x, r, v, 0.1, column_shifts=np.zeros(3, np.int64))
    n, ok = organised_normals(x, r, v, 0.1)  # all invalid: no normal, no error
    assert not ok.any() and not n.any()


def test_smallest_eigenvector_matches_eigh() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(2000, 3, 3))
    # Plane-like covariances: one small eigenvalue, like a noisy surface patch.
    w = np.stack([rng.uniform(1e-3, 1e-2, 2000), rng.uniform(1e-3, 1e-2, 2000),
                  rng.uniform(1e-7, 1e-5, 2000)], axis=1)
    q, _ = np.linalg.qr(a)
    cov = np.einsum("nij,nj,nkj->nik", q, w, q)
    c = cov.astype(np.float32)
    vec, ok = _smallest_eigenvector(c[:, 0, 0], c[:, 1, 1], c[:, 2, 2], c[:, 0, 1], c[:, 0, 2],
                                    c[:, 1, 2])
    assert ok.all()
    vec = vec.T / np.linalg.norm(vec.T, axis=1, keepdims=True)
    ref = np.linalg.eigh(cov)[1][:, :, 0]
    assert angle_deg(vec, ref).max() < 0.05
    # Collinear points: degenerate.
    z = np.zeros(1, np.float32)
    _, ok = _smallest_eigenvector(z + 1, z, z, z, z, z)
    assert not ok.any()


# ---------------------------------------------------------------------------- unorganised
def test_unorganised_normals_agree_with_truth(clean: SimulatedScan) -> None:
    u = unorganised(clean)
    r = ranges(u.scan.xyz)
    n, ok = unorganised_normals(u.scan.xyz, r > 0, 0.5, 16)
    assert n.dtype == np.float32 and ok.all()
    err = angle_deg(n, u.normals)
    assert np.median(err) < 0.01 and np.percentile(err, 90) < 0.1  # measured 0.000 / 0.000
    assert np.all(np.sum(n * u.scan.xyz, axis=1) <= 0)
    # The flat ground has exactly vertical normals: not mistaken for open3d's default.
    ground = u.labels == GRASS
    assert np.mean(np.abs(n[ground, 2]) == 1.0) > 0.5


def test_unorganised_normals_under_noise(noisy: SimulatedScan) -> None:
    u = unorganised(noisy)
    n, ok = unorganised_normals(u.scan.xyz, ranges(u.scan.xyz) > 0, 0.5, 16)
    # Measured median 5.8° at σ = 1 cm: 16 nearest neighbours are a few cm of one scan line.
    assert np.median(angle_deg(n, u.normals)[ok]) < 10.0
    assert np.all(np.sum(n * u.scan.xyz, axis=1)[ok] <= 0)


def test_unorganised_isolated_and_invalid_points_are_not_ok() -> None:
    rng = np.random.default_rng(1)
    patch = np.c_[rng.uniform(-1, 1, (200, 2)) + np.array([10.0, 0.0]), np.full(200, -1.7)]
    lonely = np.array([[30.0, 30.0, 5.0], [-40.0, 10.0, 2.0], [-40.2, 10.0, 2.0]])
    nan_pt = np.array([[np.nan, 0.0, 0.0]])
    xyz = np.vstack([patch, lonely, nan_pt, [[10.0, 0.0, -1.7]]]).astype(np.float32)
    valid = np.ones(len(xyz), bool)
    valid[-1] = False  # inside the patch, but not a valid return
    n, ok = unorganised_normals(xyz, valid, 0.5, 16)
    assert ok[:200].all()
    np.testing.assert_allclose(n[:200], [[0, 0, 1]] * 200, atol=1e-6)  # up, towards the sensor
    assert not ok[200:].any()  # 1 and 2 neighbours, NaN, invalid
    assert np.all(n[200:] == 0)


def test_unorganised_rejects_bad_parameters() -> None:
    xyz = np.zeros((3, 3), np.float32)
    v = np.ones(3, bool)
    with pytest.raises(InvalidParameter):
        unorganised_normals(xyz, v, 0.0, 16)
    with pytest.raises(InvalidParameter):
        unorganised_normals(xyz, v, 0.5, 2)
    with pytest.raises(BadInput):
        unorganised_normals(xyz, v[:2], 0.5, 16)
    n, ok = unorganised_normals(xyz, np.zeros(3, bool), 0.5, 16)
    assert not ok.any() and not n.any()


# ---------------------------------------------------------------------------- dispatch
def test_estimate_normals_dispatches_and_keeps_scan_order(noisy: SimulatedScan) -> None:
    scan = noisy.scan
    assert scan.grid is not None
    r = ranges(scan.xyz)
    v = r > 0
    params = NormalParams()
    n, ok = estimate_normals(scan, r, v, params)
    assert n.shape == (len(scan), 3) and ok.shape == (len(scan),)
    x_img, r_img, v_img = images(noisy)
    n_img, ok_img = organised_normals(x_img, r_img, v_img, params.max_range_jump)
    np.testing.assert_array_equal(n, scan.grid.to_flat(n_img))
    np.testing.assert_array_equal(ok, scan.grid.to_flat(ok_img))
    # Without a grid, but with beams: the projected range image, in the scan's own order.
    order = np.random.default_rng(5).permutation(len(scan))
    flat = Scan(scan.xyz[order], scan.intensity[order], None)
    nu, oku = estimate_normals(flat, r[order], v[order], params)
    res = projected_normals(flat.xyz, r[order], v[order], params.max_range_jump)
    assert res is not None
    np.testing.assert_array_equal(nu, res[0])
    np.testing.assert_array_equal(oku, res[1])
    nd, okd = unorganised_normals(flat.xyz, v[order], params.radius_m, params.max_nn)
    both = oku & okd & (noisy.labels[order] == GRASS)
    truth = noisy.normals[order]
    assert np.median(angle_deg(nu, truth)[both]) < np.median(angle_deg(nd, truth)[both])
    # No beams to be found (elevations scattered): open3d's KD-tree.
    cloud = Scan(*_scattered_cloud(), None)
    rc = ranges(cloud.xyz)
    nc, okc = estimate_normals(cloud, rc, rc > 0, params)
    no, oko = unorganised_normals(cloud.xyz, rc > 0, params.radius_m, params.max_nn)
    np.testing.assert_array_equal(nc, no)
    np.testing.assert_array_equal(okc, oko)


def test_invalid_points_coordinates_are_never_read(noisy: SimulatedScan) -> None:
    """Whatever sits in the invalid points (NaN, 1e30, garbage), the normals are the same:
    callers need not zero them first."""
    params = NormalParams(max_range_jump=0.1)
    u = unorganised(noisy)
    cloud, _ = _scattered_cloud()
    for xyz in (noisy.scan.xyz, u.scan.xyz, cloud):
        grid = noisy.scan.grid if xyz is noisy.scan.xyz else None
        r = ranges(xyz)
        valid = (r > 0) & (np.arange(len(r)) % 5 != 0)
        clean = np.where(valid[:, None], xyz, np.float32(0)).astype(np.float32)
        dirty = xyz.copy()
        dirty[~valid] = np.float32(1e30)
        dirty[np.flatnonzero(~valid)[::3]] = np.nan
        rs = np.where(valid, r, np.float32(0))
        n0, ok0 = estimate_normals(Scan(clean, np.zeros(len(r), np.float32), grid), rs, valid,
                                   params)
        n1, ok1 = estimate_normals(Scan(dirty, np.zeros(len(r), np.float32), grid), rs, valid,
                                   params)
        np.testing.assert_array_equal(ok0, ok1)
        np.testing.assert_array_equal(n0, n1)
        assert ok0.sum() > 0.5 * valid.sum()
        l0, l1 = beam_directions(clean, rs), beam_directions(dirty, rs)
        np.testing.assert_array_equal(l0, l1)
        assert not l1[~valid].any()


def test_take_rows_equals_fancy_indexing() -> None:
    g = np.random.default_rng(3)
    for dtype, k in ((np.float32, 3), (np.float64, 6), (np.uint8, 1)):
        values = (g.random((1000, k)) * 100).astype(dtype)
        idx = g.integers(0, 1000, 333)
        out = take_rows(values, idx)
        assert out.dtype == values.dtype and out.shape == (333, k)
        np.testing.assert_array_equal(out, values[idx])
    np.testing.assert_array_equal(take_rows(values[:, ::-1], idx), values[:, ::-1][idx])
    assert take_rows(values, np.empty(0, np.intp)).shape == (0, 1)
    with pytest.raises(BadInput):
        take_rows(np.zeros(5), [1])


def _scattered_cloud() -> tuple[np.ndarray, np.ndarray]:
    """Points uniformly on the ground around the sensor (continuous elevations, no beams)."""
    g = np.random.default_rng(2)
    xy = g.uniform(-20, 20, (20000, 2))
    xyz = np.c_[xy, np.full(20000, -1.7)].astype(np.float32)
    return xyz, np.ones(20000, np.float32)


# ---------------------------------------------------------------------------- ring projection
#: VLP-32C beam elevations (degrees, top first) and per-beam azimuth offsets (±1.4°, ±4.2°).
VLP_ELEVATION = (15.0, 10.33, 7.0, 4.67, 3.33, 2.33, 1.67, 1.33, 1.0, 0.67, 0.33, 0.0, -0.33,
                 -0.67, -1.0, -1.33, -1.67, -2.0, -2.33, -2.67, -3.0, -3.33, -3.67, -4.0, -4.67,
                 -5.33, -6.15, -7.25, -8.84, -11.31, -15.64, -25.0)
VLP_AZIMUTH = np.tile([-1.4, 4.2, -1.4, 1.4, -4.2, 1.4, -1.4, 4.2], 4)


def vlp_like(noise: float = 0.01, seed: int = 3, **kw: object) -> SimulatedScan:
    """A VLP-32C-like sweep of the default scene: 32 uneven beams, 1800 columns, staggered."""
    return simulate(default_scene(), rows=32, cols=1800, elevation_deg=VLP_ELEVATION,
                    beam_azimuth_deg=VLP_AZIMUTH, noise_range_m=noise, seed=seed, **kw)


@pytest.fixture(scope="module")
def vlp() -> SimulatedScan:
    return vlp_like()


def test_ring_projection_recovers_the_simulated_image(vlp: SimulatedScan) -> None:
    grid = vlp.grid
    rows_true = grid.to_flat(np.repeat(np.arange(32)[:, None], 1800, axis=1))
    cols_true = grid.to_flat(np.repeat(np.arange(1800)[None, :], 32, axis=0))
    u = unorganised(vlp, seed=1)
    idx = unorganised_index(vlp, seed=1)
    r = ranges(u.scan.xyz)
    proj = ring_projection(u.scan.xyz, r, r > 0)
    assert proj is not None
    assert (proj.rows, proj.cols) == (32, 1800)
    assert proj.shared.size == 0 and proj.points.size == len(u.scan)
    np.testing.assert_allclose(np.degrees(proj.elevations), VLP_ELEVATION, atol=1e-4)
    row, col = np.divmod(proj.cells, proj.cols)
    np.testing.assert_array_equal(row, rows_true[idx[proj.points]])
    # Columns: the simulated column up to one constant per beam (azimuth origin and the
    # beam's azimuth offset, whole columns here); azimuth decreases with the column index.
    key = (col + cols_true[idx[proj.points]]) % proj.cols
    for b in range(32):
        assert np.unique(key[row == b]).size == 1
    # The sensor's own ring field gives the same projection (ring ids in any order).
    ring = (7 * rows_true[idx] + 3) % 32
    proj2 = ring_projection(u.scan.xyz, r, r > 0, ring=ring)
    assert proj2 is not None
    np.testing.assert_array_equal(proj2.cells, proj.cells)
    np.testing.assert_array_equal(proj2.points, proj.points)


def unorganised_index(sim: SimulatedScan, seed: int) -> np.ndarray:
    """The original point index of each point of ``unorganised(sim, seed=seed)``."""
    return np.random.default_rng(seed).permutation(np.flatnonzero(sim.hit))


def test_ring_projection_tracks_a_drifting_firing_phase() -> None:
    """Firings off a fixed azimuth grid (a phase that wobbles by ±0.3 column around 0.45,
    crossing the rounding boundary) still get one column each."""
    rows, cols = 16, 1024
    el = np.deg2rad(np.linspace(2.0, -15.0, rows))
    k = np.arange(cols)
    az = 2 * np.pi * (k + 0.45 + 0.3 * np.sin(2 * np.pi * k / cols)) / (cols * 1.004)
    az = np.mod(az, 2 * np.pi) - np.pi
    r = 8.0 + 2.0 * np.cos(az)[None, :] + 0.1 * np.arange(rows)[:, None]
    xyz = np.stack([r * np.cos(el)[:, None] * np.cos(az), r * np.cos(el)[:, None] * np.sin(az),
                    r * np.sin(el)[:, None] * np.ones(cols)], axis=-1).reshape(-1, 3)
    xyz = xyz.astype(np.float32)
    rng_ = ranges(xyz)
    proj = ring_projection(xyz, rng_, rng_ > 0)
    assert proj is not None and proj.cols == 1028  # 1024 * 1.004 firings per turn
    assert proj.shared.size == 0
    # Plain rounding of the azimuth would have put pairs of firings into one column.
    plain = np.rint((np.arctan2(xyz[:, 1], xyz[:, 0]) + np.pi) / (2 * np.pi) * 1028) % 1028
    assert all(np.unique(line).size < cols for line in plain.reshape(rows, cols))
    row, col = np.divmod(proj.cells, proj.cols)
    beam = proj.points // cols
    np.testing.assert_array_equal(row, beam)
    firing = proj.points % cols
    # Consecutive firings of a beam sit in consecutive columns (one seam wrap at most).
    order = np.lexsort((firing, beam))
    step = np.diff(col[order])[np.diff(beam[order]) == 0] % cols
    assert np.all(step == 1)


def test_ring_projection_refuses_clouds_without_beams() -> None:
    xyz, _ = _scattered_cloud()
    r = ranges(xyz)
    assert ring_projection(xyz, r, r > 0) is None
    # Every direction seen twice (two sweeps, or dual returns everywhere): half the returns
    # would share a cell.
    u = unorganised(vlp_like(noise=0.0))
    both = np.vstack([u.scan.xyz, u.scan.xyz * np.float32(1.3)])
    rb = ranges(both)
    assert ring_projection(both, rb, rb > 0) is None
    assert ring_projection(u.scan.xyz, ranges(u.scan.xyz), ranges(u.scan.xyz) > 0) is not None
    # Too few points, or none valid.
    assert ring_projection(xyz[:100], r[:100], r[:100] > 0) is None
    assert ring_projection(xyz, r, np.zeros(len(r), bool)) is None
    with pytest.raises(BadInput):
        ring_projection(u.scan.xyz, ranges(u.scan.xyz), ranges(u.scan.xyz) > 0, ring=[1, 2])


def test_vertical_gates_follow_the_beam_spacing(vlp: SimulatedScan) -> None:
    u = unorganised(vlp)
    r = ranges(u.scan.xyz)
    proj = ring_projection(u.scan.xyz, r, r > 0)
    assert proj is not None
    j = proj.vertical_jumps(0.1)
    gaps = np.abs(np.diff(VLP_ELEVATION))
    step = 360.0 / 1800
    expected_down = np.clip(0.1 * np.r_[gaps, gaps[-1]] / step, 0.1, 0.9)
    expected_up = np.clip(0.1 * np.r_[gaps[0], gaps] / step, 0.1, 0.9)
    np.testing.assert_allclose(j[1], expected_down, rtol=1e-4)
    np.testing.assert_allclose(j[0], expected_up, rtol=1e-4)
    assert j.dtype == np.float32 and j.shape == (2, 32)
    assert j.min() == pytest.approx(0.165, rel=1e-3)  # 0.33° apart: 1.65 column steps
    assert j.max() == pytest.approx(0.9)  # 9.4° apart: capped so empty cells never pass


@pytest.mark.parametrize(("noise", "max_median"), [(0.0, 0.2), (0.01, 1.0), (0.03, 2.0)])
def test_projected_normals_against_truth_and_open3d(noise: float, max_median: float) -> None:
    """Measured median error (smooth / open3d 0.8 m, 16 nn): 0.08° / 0.00° noise-free,
    0.42° / 2.9° at 1 cm, 1.0° / 5.0° at 3 cm; 93-95 % of the points get a normal."""
    u = unorganised(vlp_like(noise=noise))
    r = ranges(u.scan.xyz)
    res = projected_normals(u.scan.xyz, r, r > 0, 0.1)
    assert res is not None
    n, ok = res
    assert n.dtype == np.float32 and ok.mean() > 0.9
    err = angle_deg(n, u.normals)
    assert np.median(err[ok]) < max_median
    assert np.all(np.sum(n * u.scan.xyz, axis=1)[ok] <= 0)  # towards the sensor
    assert not n[~ok].any()
    if noise > 0:
        no, oko = unorganised_normals(u.scan.xyz, r > 0, 0.8, 16)
        both = ok & oko
        assert np.median(err[both]) < 0.5 * np.median(angle_deg(no, u.normals)[both])


def test_projected_normals_methods_and_parameters(vlp: SimulatedScan) -> None:
    u = unorganised(vlp)
    r = ranges(u.scan.xyz)
    v = r > 0
    for method in METHODS:
        res = projected_normals(u.scan.xyz, r, v, 0.1, method=method)  # type: ignore[arg-type]
        assert res is not None and np.median(angle_deg(res[0], u.normals)[res[1]]) < 5.0
    with pytest.raises(InvalidParameter):
        projected_normals(u.scan.xyz, r, v, 0.0)
    with pytest.raises(InvalidParameter):
        projected_normals(u.scan.xyz, r, v, 0.1, method="magic")  # type: ignore[arg-type]
    xyz, _ = _scattered_cloud()
    assert projected_normals(xyz, ranges(xyz), ranges(xyz) > 0, 0.1) is None
    # Invalid points get no normal and are not placed.
    v2 = v.copy()
    v2[::7] = False
    n2, ok2 = projected_normals(u.scan.xyz, r, v2, 0.1)  # type: ignore[misc]
    assert not ok2[~v2].any() and not n2[~v2].any()


def test_shared_cells_take_the_owners_normal(vlp: SimulatedScan) -> None:
    """A sweep a little over 360°: returns that see a cell again share the owner's normal
    when they are on the same surface, and get none across a depth jump."""
    u = unorganised(vlp)
    xyz = u.scan.xyz
    az = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    again = np.flatnonzero((az > 10.0) & (az < 12.0))
    extra = xyz[again] * np.float32(1.001)  # the same surface, 1 mm per metre further
    far = xyz[again[:5]] * np.float32(1.5)  # something else behind it
    allx = np.vstack([xyz, extra, far]).astype(np.float32)
    ra = ranges(allx)
    proj = ring_projection(allx, ra, ra > 0)
    assert proj is not None
    assert proj.shared.size == again.size + 5
    n, ok = projected_normals(allx, ra, ra > 0, 0.1, projection=proj)  # type: ignore[misc]
    m = len(xyz)
    np.testing.assert_array_equal(n[m : m + again.size], n[again])
    np.testing.assert_array_equal(ok[m : m + again.size], ok[again])
    assert not ok[m + again.size :].any()


@pytest.mark.data
def test_real_vlp_scan_projects_onto_its_32_beams(rellis_vlp: tuple) -> None:
    """RELLIS VLP-32C: 32 beams at the VLP-32C elevations, 1809 firings in the sweep, 102
    returns seen twice at the seam of the sweep; flat ground far more level than open3d's."""
    scan_path, _ = rellis_vlp
    xyz = load_xyz(scan_path)
    r = ranges(xyz)
    valid = (r >= 0.5) & (r <= 200)
    proj = ring_projection(xyz, r, valid)
    assert proj is not None
    assert proj.rows == 32 and 1790 <= proj.cols <= 1830
    np.testing.assert_allclose(np.degrees(proj.elevations), VLP_ELEVATION, atol=0.02)
    assert proj.shared.size < 0.01 * valid.sum()
    n, ok = estimate_normals(Scan(xyz, np.zeros(len(xyz), np.float32)), r, valid,
                             NormalParams(max_range_jump=0.1))
    assert ok[valid].mean() > 0.8  # measured 0.845 (open3d 0.8 m / 16: 0.98)
    assert np.all(np.sum(n * xyz, axis=1)[ok] <= 0)
    # Flat ground beyond 6 m below the sensor: |n_z| near 1 for most of it.
    ground = ok & (r > 6) & (xyz[:, 2] < -1.5) & (np.abs(xyz[:, 2] + 1.9) < 0.3)
    tilt = np.degrees(np.arccos(np.clip(np.abs(n[ground, 2]), 0, 1)))
    no, oko = unorganised_normals(xyz, valid, 0.8, 16)
    tilt_o3d = np.degrees(np.arccos(np.clip(np.abs(no[ground & oko, 2]), 0, 1)))
    assert np.median(tilt) < np.median(tilt_o3d)


# ---------------------------------------------------------------------------- grid check
def test_grid_is_plausible_on_simulated_scans(clean: SimulatedScan) -> None:
    xyz = clean.scan.xyz
    assert grid_is_plausible(xyz, RELLIS_GRID)
    stag = simulate(default_scene(), beam_azimuth_deg=STAGGER, noise_range_m=0.03)
    assert grid_is_plausible(stag.scan.xyz, RELLIS_GRID)
    assert not grid_is_plausible(xyz, Grid(64, 2048, "beam-major"))
    assert not grid_is_plausible(xyz, Grid(128, 1024, "column-major"))  # rows repeat
    assert not grid_is_plausible(xyz, Grid(64, 1024, "column-major"))  # wrong size
    shuffled = xyz[np.random.default_rng(0).permutation(len(xyz))]
    assert not grid_is_plausible(shuffled, RELLIS_GRID)
    assert not grid_is_plausible(np.zeros_like(xyz), RELLIS_GRID)
    with_nan = xyz.copy()
    with_nan[~clean.hit] = np.nan
    assert grid_is_plausible(with_nan, RELLIS_GRID)


def _columns_out_of_order(xyz: np.ndarray, grid: Grid) -> dict[str, tuple[np.ndarray, Grid]]:
    """The same scan with its columns permuted, in shuffled 64-column blocks, and twice side
    by side (as one scan of twice the columns)."""
    rng = np.random.default_rng(0)
    img = grid.to_image(xyz)
    blocks = img.reshape(grid.rows, -1, 64, 3)
    two = Grid(grid.rows, 2 * grid.cols, grid.order)
    return {
        "permuted": (grid.to_flat(img[:, rng.permutation(grid.cols)]), grid),
        "blocks": (grid.to_flat(blocks[:, rng.permutation(blocks.shape[1])].reshape(img.shape)),
                   grid),
        "side by side": (two.to_flat(np.concatenate([img, img], axis=1)), two),
    }


def test_columns_out_of_order_form_no_range_image(clean: SimulatedScan) -> None:
    """Rows of one beam each, but columns that do not sweep one turn: not an image."""
    stag = simulate(default_scene(), beam_azimuth_deg=STAGGER, noise_range_m=0.03)
    for scan in (clean, stag):
        xyz = scan.scan.xyz
        img = RELLIS_GRID.to_image(xyz)
        assert columns_sweep_one_turn(xyz, RELLIS_GRID)
        # Starting the turn at another column is still one turn.
        rolled = RELLIS_GRID.to_flat(np.roll(img, 700, axis=1))
        assert grid_is_plausible(rolled, RELLIS_GRID)
        for name, (bad, grid) in _columns_out_of_order(xyz, RELLIS_GRID).items():
            assert not columns_sweep_one_turn(bad, grid), name
            assert not grid_is_plausible(bad, grid), name


@pytest.mark.data
def test_grid_is_plausible_on_the_real_rellis_scan(rellis_os1: tuple) -> None:
    xyz = load_xyz(RELLIS_OS1_SCAN)
    assert grid_is_plausible(xyz, RELLIS_GRID)
    assert not grid_is_plausible(xyz, Grid(64, 2048, "beam-major"))
    assert not grid_is_plausible(xyz, Grid(128, 1024, "column-major"))
    assert not grid_is_plausible(xyz[np.random.default_rng(0).permutation(len(xyz))], RELLIS_GRID)
    for name, (bad, grid) in _columns_out_of_order(xyz, RELLIS_GRID).items():
        assert not grid_is_plausible(bad, grid), name


@pytest.mark.data
def test_grid_is_plausible_on_a_staggered_os2_frame() -> None:
    require(OS2)
    xyz = load_xyz(OS2)
    assert len(xyz) == RELLIS_GRID.size  # same count as RELLIS: size alone cannot tell
    assert grid_is_plausible(xyz, Grid(128, 1024, "beam-major"))
    assert not grid_is_plausible(xyz, RELLIS_GRID)
    assert not grid_is_plausible(xyz, Grid(128, 1024, "column-major"))


@pytest.mark.data
def test_stagger_of_the_os2_frame_matches_its_beam_table() -> None:
    require(OS2, OS2_RAW)
    xyz = load_xyz(OS2)
    grid = Grid(128, 1024, "beam-major")
    shifts = stagger_shifts(grid.to_image(xyz), grid.to_image(ranges(xyz) > 0))
    beam_az = np.load(OS2_RAW)["beam_azimuth_angles"]
    expected = np.round(-beam_az * 1024 / 360).astype(int)
    np.testing.assert_array_equal(shifts - shifts[0], expected - expected[0])


@pytest.mark.data
def test_real_rellis_concrete_normals_are_vertical(rellis_os1: tuple) -> None:
    """Flat concrete (label 23): median angle to vertical measured 1.9° (smooth), 2.1° (pca),
    2.5° (cross), 9.3° (open3d, 0.5 m / 16 neighbours)."""
    xyz = load_xyz(RELLIS_OS1_SCAN)
    labels = np.fromfile(RELLIS_OS1_LABELS, dtype="<u4") & 0xFFFF
    r = ranges(xyz)
    n, ok = estimate_normals(Scan(xyz, np.zeros(len(xyz), np.float32), RELLIS_GRID), r, r > 0,
                             NormalParams())
    assert ok.sum() > 0.8 * (r > 0).sum()
    concrete = ok & (labels == 23)
    tilt = np.degrees(np.arccos(np.abs(n[concrete, 2])))
    assert np.median(tilt) < 3.0
    assert np.all(np.sum(n * xyz, axis=1)[ok] <= 0)


@pytest.mark.parametrize(
    ("rows", "cols", "elevation"),
    [(32, 1024, (-16.0, -4.0)), (16, 512, (-16.0, -4.0)), (4, 40000, (-12.0, -10.5))],
)
def test_other_grid_sizes(rows: int, cols: int, elevation: tuple[float, float]) -> None:
    """Coarser scans (narrower smoothing) and rows wider than a processing band."""
    s = simulate(default_scene(), rows=rows, cols=cols, elevation_deg=elevation)
    x, r, v = images(s)
    n, ok = organised_normals(x, r, v, 0.3)
    truth = s.grid.to_image(s.normals)
    assert ok.sum() > 0.5 * v.sum()
    assert np.median(angle_deg(n, truth)[ok]) < 0.3  # measured 0.03-0.11°


def test_stagger_is_measured_on_each_scan() -> None:
    """Two sensors' staggers on one grid: each scan gets its own (no shifts kept between
    scans, so no scan can change another's, see test_segmenter)."""
    stagger = np.tile([-1.0, 0.0, 1.0, 0.5], 16)  # degrees per beam, like an OS1-64
    a = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, beam_azimuth_deg=stagger)
    b = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN,
                 beam_azimuth_deg=-2 * stagger)
    grid = Grid(64, 1024, "column-major")
    va = np.linalg.norm(a.scan.xyz, axis=1) > 0
    s1 = grid_shifts(grid, a.scan.xyz, va)
    # a 2° spread of beam azimuths at 0.35° per column: shifts 5.7 columns apart, period 4
    np.testing.assert_array_equal(s1, np.tile(s1[:4], 16))
    assert abs(abs(int(s1[2]) - int(s1[0])) - 2.0 / (360 / 1024)) <= 1
    vb = np.linalg.norm(b.scan.xyz, axis=1) > 0
    s3 = grid_shifts(grid, b.scan.xyz, vb)
    assert not np.array_equal(s3, s1)
    np.testing.assert_array_equal(grid_shifts(grid, a.scan.xyz, va), s1)
