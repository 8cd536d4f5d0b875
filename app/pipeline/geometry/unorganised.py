"""Normals of unorganised clouds without beams: open3d's KD-tree on bounded work.

Points closer than 1 mm are merged into one search site (duplicates made open3d's KD-tree
quadratic), and clouds of more than :data:`MAX_NORMAL_SITES` sites are merged on a coarser
grid (:func:`normal_sites`); every point takes its site's normal.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter
from app.pipeline.geometry.points import F32, Bool, Index, _check_points, _check_same_length

#: Points closer than this (metres, per axis: one cell of a grid) are one site of the KD-tree
#: search. Exact and near duplicates make open3d's KD-tree quadratic: it cannot split a leaf
#: of identical points, so every query scans all of them (measured: 80,000 copies of one
#: point took 17.6 s). 1 mm is far below any LiDAR's range noise, so a real cloud keeps
#: every point as its own site and its normals are unchanged.
SITE_CELL_M = 1e-3
#: At most this many sites go into the KD-tree: beyond it the sites are merged on a coarser
#: grid (its cell grown until they fit) and every point takes its site's normal. The
#: search then costs at most ~0.3-0.6 s of one core whatever the cloud (open3d, 16 nearest,
#: measured on 65,536 random sites in a 100 m cube); a 2M-point cloud without beams no
#: longer takes 14 s (13.6 s measured before).
MAX_NORMAL_SITES = 65_536
#: Grid coordinates are packed into one int64 key (21 bits per axis).
_AXIS_BITS = 21


def _site_keys(pts: npt.NDArray[np.float64], low: npt.NDArray[np.float64],
               cell: float) -> npt.NDArray[np.int64]:
    """(M,) int64 key of the grid cell of each point of ``pts`` ((M, 3) float64 metres) on a
    grid of edge ``cell`` metres anchored at ``low`` ((3,) the cloud's minimum; the caller
    makes ``cell`` large enough for the extent to fit ``_AXIS_BITS`` bits per axis)."""
    key = np.zeros(len(pts), dtype=np.int64)
    inv = 1.0 / cell
    for axis in range(3):
        q = np.floor((pts[:, axis] - low[axis]) * inv).astype(np.int64)
        np.minimum(q, (1 << _AXIS_BITS) - 1, out=q)
        key <<= _AXIS_BITS
        key |= q
    return key


def _count_distinct(key: npt.NDArray[np.int64]) -> int:
    """Number of distinct values of ``key`` (a plain sort: ~40 ms for 2M int64)."""
    if key.size == 0:
        return 0
    srt = np.sort(key)
    return int(np.count_nonzero(srt[1:] != srt[:-1])) + 1


def normal_sites(
    pts: npt.NDArray[np.float64], radius_m: float, max_sites: int = MAX_NORMAL_SITES
) -> tuple[npt.NDArray[np.float64], Index | None]:
    """The points the KD-tree search runs on: ``pts`` with (near) duplicates merged, on a
    coarser grid when there are more than ``max_sites`` of them.

    Args:
        pts: (M, 3) float64 metres, finite. radius_m: the normals' search radius (metres).
        max_sites: bound on the number of sites.
    Returns:
        sites: (K, 3) float64 metres, K <= max_sites, the centroid of the points of each
        grid cell; of_point: (M,) intp site of each point, or None when every point is its
        own site (then ``sites`` is ``pts`` itself, in its order).
    """
    if len(pts) == 0:
        return pts, None
    low = np.array([pts[:, a].min() for a in range(3)])
    extent = float(max(pts[:, a].max() - low[a] for a in range(3)))
    # The cell must let the extent fit the key's bits (coordinates of 1e30 m are finite).
    cell = max(SITE_CELL_M, extent / float((1 << _AXIS_BITS) - 2))
    key = _site_keys(pts, low, cell)
    count = _count_distinct(key)
    if count == len(pts) and count <= max_sites:
        return pts, None  # nothing to merge: the cloud exactly as given
    if count > max_sites:
        cell = max(cell, radius_m / 8.0)
        while count > max_sites:
            # A surface's cell count falls like 1/cell², a volume's like 1/cell³: the square
            # root reaches the bound in one or two counts (sorts, not merges).
            cell *= max(2.0, float(np.sqrt(count / max_sites)))
            key = _site_keys(pts, low, cell)
            count = _count_distinct(key)
    # Sort-based unique (np.unique without return_inverse takes a hash path that measured
    # 10x slower on 2M int64 keys).
    _, inverse = np.unique(key, return_inverse=True)
    of_point = inverse.astype(np.intp, copy=False).ravel()
    weight = np.bincount(of_point, minlength=count).astype(np.float64)
    sites = np.empty((count, 3), dtype=np.float64)
    for axis in range(3):
        sites[:, axis] = np.bincount(of_point, weights=pts[:, axis], minlength=count) / weight
    return sites, of_point


def unorganised_normals(
    xyz: F32, valid: Bool, radius_m: float, max_nn: int, max_sites: int = MAX_NORMAL_SITES
) -> tuple[F32, Bool]:
    """Normals of an unorganised cloud by open3d (hybrid radius / k-nearest search, PCA), on
    bounded work whatever the cloud.

    The search runs on *sites* (:func:`normal_sites`): points closer than 1 mm are one site
    (duplicates made open3d's KD-tree quadratic), and a cloud of more than ``max_sites``
    sites is merged on a coarser grid; every point takes its site's normal. A cloud without
    such points is searched point by point exactly as before.

    open3d's ``estimate_covariances`` runs the KD-tree search; ``estimate_normals`` then reuses
    those covariances (no second search). A site with fewer than 3 neighbours inside
    ``radius_m`` (itself included) gets an identity covariance from open3d (and the normal
    (0, 0, 1)); such points are reported not ok. A real neighbourhood never has an exactly
    identity covariance (its variance would have to be exactly 1 m² on every axis with no
    correlation). Orientation uses open3d's ``orient_normals_towards_camera_location``
    (measured cheaper than a numpy sign flip).

    Args:
        xyz: (N, 3) float32 metres. valid: (N,) bool, points to use (others are ignored and
            get no normal). radius_m: search radius, metres. max_nn: at most this many
            neighbours. max_sites: bound on the points searched (see above).
    Returns:
        normals: (N, 3) float32 unit, oriented towards the sensor at the origin (n · l <= 0);
        zeros where not ok. ok: (N,) bool.
    """
    _check_points(xyz)
    _check_same_length(xyz.shape[0], valid=valid)
    if not (np.isfinite(radius_m) and radius_m > 0):
        raise InvalidParameter(f"radius_m must be a positive number of metres, got {radius_m}")
    if int(max_nn) != max_nn or max_nn < 3:
        raise InvalidParameter(f"max_nn must be an integer >= 3, got {max_nn}")
    n_pts = xyz.shape[0]
    normals = np.zeros((n_pts, 3), dtype=np.float32)
    ok = np.zeros(n_pts, dtype=np.bool_)
    use = np.flatnonzero(valid & np.isfinite(xyz).all(axis=1))
    if use.size == 0:
        return normals, ok
    # Imported here: open3d costs ~1.1 s and ~80 MB at import, and organised scans never
    # need it (call ``import open3d`` at start-up to pay that before the first request).
    import open3d as o3d

    sites, of_point = normal_sites(xyz[use].astype(np.float64), float(radius_m), max_sites)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(sites))
    param = o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius_m), max_nn=int(max_nn))
    cloud.estimate_covariances(param)
    cov = np.asarray(cloud.covariances).reshape(-1, 9)
    isolated = np.all(cov == np.eye(3).ravel(), axis=1)
    cloud.estimate_normals(param)
    # Measured on the RELLIS scan (78k points): 0.18 ms here against 1.2-1.9 ms for a numpy
    # sign flip of the float64 normals (the call is multi-threaded C++).
    cloud.orient_normals_towards_camera_location(np.zeros(3))
    n = np.asarray(cloud.normals).astype(np.float32)
    good = ~isolated & (np.einsum("ij,ij->i", n, n) > 0)
    if of_point is None:
        normals[use[good]] = n[good]
        ok[use[good]] = True
        return normals, ok
    # Points of a merged site share its normal (oriented towards the sensor from the site).
    good_pt = good[of_point]
    normals[use[good_pt]] = n[of_point[good_pt]]
    ok[use[good_pt]] = True
    return normals, ok

