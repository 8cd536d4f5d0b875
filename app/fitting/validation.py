"""Honest validation on few scans: spatial folds by azimuth sector.

Neighbouring LiDAR points are nearly identical (same surface, same range, same normal), so a
random train/test split of one scan leaks: a test point's twin is in the training set. Folds
here are azimuth sectors around the sensor, and a guard band on both sides of every test
sector is kept out of training, so no training point is adjacent to a test point.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter

Mask = npt.NDArray[np.bool_]


def azimuth_deg(xyz: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(N,) f64 azimuth ``atan2(y, x)`` in degrees, in [0, 360), of (N, 3) points."""
    p = np.asarray(xyz, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise BadInput(f"points must have shape (N, 3), got {p.shape}")
    az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
    az = np.mod(az, 360.0)
    return np.where(az >= 360.0, 0.0, az)  # mod can round -1e-17 up to exactly 360


def azimuth_sector_folds(
    xyz: npt.ArrayLike,
    n_folds: int = 4,
    guard_deg: float = 2.0,
    start_deg: float = 0.0,
    sector_deg: float | None = None,
) -> list[tuple[Mask, Mask]]:
    """Spatial cross-validation folds by azimuth sector.

    The circle is cut into sectors of ``sector_deg`` degrees (default ``360 / n_folds``: one
    contiguous sector per fold) starting at ``start_deg``; sector ``s`` belongs to fold
    ``s % n_folds``, so narrower sectors interleave the folds around the sensor (every fold
    then sees every kind of terrain, which one scan otherwise cannot offer). Fold k tests on its
    sectors and trains on every point at least ``guard_deg`` (angular) away from any of them.
    Test sectors partition the points (every point is tested exactly once); no-return points
    at the origin have azimuth 0.

    Args:
        xyz: (N, 3) points, sensor frame, metres.
        n_folds: number of folds (>= 2).
        guard_deg: guard band on each side of every test sector excluded from training.
        start_deg: azimuth of the first sector's start.
        sector_deg: sector width; 360 / sector_deg must be a whole multiple of ``n_folds``.
    Returns:
        ``n_folds`` pairs ``(train_mask, test_mask)`` of (N,) bool arrays.
    """
    if int(n_folds) != n_folds or n_folds < 2:
        raise InvalidParameter(f"n_folds must be an integer >= 2, got {n_folds}")
    n_folds = int(n_folds)
    width = 360.0 / n_folds if sector_deg is None else float(sector_deg)
    n_sectors = 360.0 / width if width > 0 else 0.0
    if not (
        math.isfinite(n_sectors)
        and abs(n_sectors - round(n_sectors)) < 1e-9
        and round(n_sectors) % n_folds == 0
    ):
        raise InvalidParameter(
            f"sector_deg must divide 360 into a multiple of {n_folds} sectors, got {sector_deg}"
        )
    n_sec = round(n_sectors)
    room = width if n_sec > n_folds else 360.0 - width  # training arc between test sectors
    if not (math.isfinite(guard_deg) and guard_deg >= 0 and 2 * guard_deg < room):
        raise InvalidParameter(
            f"guard_deg {guard_deg} leaves no training points between test sectors of "
            f"{width:g} degrees"
        )
    az = azimuth_deg(xyz)
    rel = np.mod(az - start_deg, 360.0)
    rel = np.where(rel >= 360.0, 0.0, rel)
    sector = np.minimum((rel // width).astype(np.int64), n_sec - 1)
    fold_of = sector % n_folds
    into = rel - sector * width  # angular distance past the sector's start
    folds: list[tuple[Mask, Mask]] = []
    for k in range(n_folds):
        test = fold_of == k
        if n_sec == n_folds and guard_deg < width:
            # contiguous blocks, a guard narrower than one: only the two neighbouring blocks
            # can reach into it, so the distances are computed for their points only (the
            # same expressions as below: the same masks, a fraction of the work).
            lo, hi = k * width, (k + 1) * width
            train = ~test
            near = np.flatnonzero((sector == (k - 1) % n_sec) | (sector == (k + 1) % n_sec))
            r = rel[near]
            d = np.minimum(np.mod(lo - r, 360.0), np.mod(r - hi, 360.0))
            train[near[d < guard_deg]] = False
            folds.append((train, test))
            continue
        # distance to the nearest test sector: through this sector's start or its end
        prev_test = ((sector - 1) % n_sec) % n_folds == k
        next_test = ((sector + 1) % n_sec) % n_folds == k
        d_prev = np.where(prev_test, into, np.inf)
        d_next = np.where(next_test, width - into, np.inf)
        if n_sec == n_folds:
            # contiguous sectors: the guard may reach across a whole neighbouring sector
            lo, hi = k * width, (k + 1) * width
            d_prev = np.mod(lo - rel, 360.0)
            d_next = np.mod(rel - hi, 360.0)
        train = ~test & (np.minimum(d_prev, d_next) >= guard_deg)
        folds.append((train, test))
    return folds
