"""Unorganised normals on bounded work: duplicates merged, big clouds on a coarser grid.

Issue 15: 80,000 copies of one point took 17.6 s in open3d's KD-tree (it cannot split a leaf of
identical points). These tests check the *shape* of the work (how many sites the search gets)
and the normals' values; the time is the benchmark's to measure.
"""

from __future__ import annotations

import numpy as np

from app.pipeline.geometry import MAX_NORMAL_SITES, normal_sites, unorganised_normals


def _plane(n: int, seed: int = 0) -> np.ndarray:
    """(n, 3) float32 points of the plane z = -1.7 m, 10-20 m ahead."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform([10.0, -5.0], [20.0, 5.0], (n, 2))
    return np.c_[xy, np.full(n, -1.7)].astype(np.float32)


def test_a_cloud_without_duplicates_is_searched_as_it_is() -> None:
    pts = _plane(2000).astype(np.float64)
    sites, of_point = normal_sites(pts, 0.5)
    assert of_point is None and sites is pts


def test_identical_points_are_one_site_and_get_no_normal() -> None:
    xyz = np.tile(np.array([[10.0, 0.0, 0.0]], np.float32), (80_000, 1))
    sites, of_point = normal_sites(xyz.astype(np.float64), 0.5)
    assert sites.shape == (1, 3) and of_point is not None and not of_point.any()
    n, ok = unorganised_normals(xyz, np.ones(len(xyz), bool), 0.5, 16)
    assert not ok.any() and not n.any()  # one site has no neighbourhood


def test_duplicated_surface_points_share_the_normal_of_their_site() -> None:
    base = _plane(3000)
    xyz = np.vstack([base, base, base + np.float32(1e-4)])  # copies and sub-mm near-copies
    n, ok = unorganised_normals(xyz, np.ones(len(xyz), bool), 0.5, 16)
    _, ok1 = unorganised_normals(base, np.ones(len(base), bool), 0.5, 16)
    assert ok.mean() > 0.99 and ok1.mean() > 0.99
    np.testing.assert_array_equal(n[:3000], n[3000:6000])
    # A near-copy shares its original's site unless a 1 mm cell boundary runs between them.
    np.testing.assert_allclose(n[:3000], n[6000:], atol=1e-5)
    np.testing.assert_allclose(np.abs(n[ok, 2]), 1.0, atol=1e-5)  # the plane's normal, up
    assert np.all(n[ok, 2] > 0)  # towards the sensor above it


def test_a_big_cloud_is_searched_on_at_most_max_sites() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-50, 50, (300_000, 3))
    sites, of_point = normal_sites(pts, 0.5, max_sites=20_000)
    assert of_point is not None and 1 <= len(sites) <= 20_000
    assert of_point.shape == (len(pts),) and of_point.max() == len(sites) - 1
    # Each site is the centroid of its points.
    s = 7
    np.testing.assert_allclose(sites[s], pts[of_point == s].mean(axis=0))
    assert MAX_NORMAL_SITES >= 20_000


def test_a_coarse_grid_still_gives_a_dense_surface_its_normal() -> None:
    xyz = _plane(200_000, seed=4)
    n, ok = unorganised_normals(xyz, np.ones(len(xyz), bool), 0.5, 16, max_sites=5_000)
    assert ok.mean() > 0.95
    np.testing.assert_allclose(n[ok, 2], 1.0, atol=1e-4)


def test_huge_finite_coordinates_fit_the_grid() -> None:
    xyz = np.vstack([_plane(500), [[1e30, 0, 0], [-1e30, 5, 5]]]).astype(np.float32)
    n, ok = unorganised_normals(xyz, np.ones(len(xyz), bool), 0.5, 16)
    assert not ok[-2:].any()
    assert n.dtype == np.float32 and np.isfinite(n).all()
