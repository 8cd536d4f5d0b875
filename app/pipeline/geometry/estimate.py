"""Which normal estimator a scan gets (:func:`estimate_normals`), and whether a claimed grid
really is the scan's range image (:func:`grid_is_plausible`)."""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt

from app.pipeline.geometry.organised import DEFAULT_METHOD, _organised_flat
from app.pipeline.geometry.points import F32, Bool, Index
from app.pipeline.geometry.rings import _MAX_SHARED_FRACTION, projected_normals
from app.pipeline.geometry.stagger import _SAMPLE_COLS, _sweep
from app.pipeline.geometry.unorganised import unorganised_normals
from app.pipeline.kernels import checks as _checks
from app.profiles import NormalParams
from app.scan import Grid, Scan


def estimate_normals(
    scan: Scan, rng: F32, valid: Bool, params: NormalParams,
    shifts: npt.NDArray[np.int64] | None = None, ring: npt.ArrayLike | None = None,
    max_shared: float = _MAX_SHARED_FRACTION,
) -> tuple[F32, Bool]:
    """Normals of a scan in its own point order.

    * organised (``scan.grid`` set, full 360° so columns wrap): range-image neighbours;
    * unorganised with a ring structure (a spinning multi-beam sensor such as a Velodyne; the
      beam comes from ``scan.extra["ring"]`` when present, else from the elevations): the
      same estimator on the projected range image (:func:`projected_normals`);
    * otherwise (no beams to be found): open3d's KD-tree (:func:`unorganised_normals`).

    Measured on the RELLIS VLP-32C scan (37,334 points), projection against open3d (radius
    0.8 m, 16 neighbours): 10 ms instead of 63 ms of CPU on one thread; flat concrete (labels
    transferred from the OS1 scan, > 6 m) median tilt from vertical 1.6° instead of 5.9°,
    grass 10.1° instead of 14.8°; with the depth gate 0.1, 82 % instead of 99.6 % of the five
    classes' returns beyond 6 m get a normal (0.25: 93 %, with the same accuracy). On the
    simulator's VLP-32C-like scans (32 beams, 1800 columns, beam azimuth offsets, shuffled):
    median error 0.42° / 1.0° instead of 2.9° / 5.0° at 1 / 3 cm range noise, for 93 %
    instead of 100 % of the points.

    The coordinates of points that are not ``valid`` are never used (they may be anything,
    NaN included): there is no need to zero them first.

    Args:
        scan: the points (``scan.xyz`` (N, 3) float32 metres). rng: (N,) float32 metres.
        valid: (N,) bool, usable returns. params: the profile's normal parameters.
        shifts: (H,) destagger shifts of an organised scan (:func:`grid_shifts`, 0.77 ms on
            an OS1-64 scan); None measures them.
        ring: (N,) beam id per point of an unorganised scan (e.g. recovered from a
            laser-major point order, :func:`app.sensors.velodyne.rings_from_order`); None:
            the scan's own ``ring`` field, if any.
        max_shared: largest share of returns sharing a projected cell (see
            :func:`ring_projection`; :data:`ORDER_MAX_SHARED_FRACTION` with rings from the
            point order).
    Returns:
        normals: (N, 3) float32 unit, oriented towards the sensor; zeros where not ok.
        ok: (N,) bool.
    """
    if scan.grid is not None:
        return _organised_flat(
            scan.xyz, rng, valid, scan.grid, params.max_range_jump, True, DEFAULT_METHOD, shifts
        )
    projected = projected_normals(
        scan.xyz, rng, valid, params.max_range_jump,
        ring=scan.extra.get("ring") if ring is None else ring, max_shared=max_shared,
    )
    if projected is not None:
        return projected
    return unorganised_normals(scan.xyz, valid, params.radius_m, params.max_nn)


# ---------------------------------------------------------------------------- grid check
#: A row's elevation spread (median absolute deviation) must stay below this fraction of
#: the gap to the neighbouring beams (median over rows; the 90th percentile below twice it).
_SPREAD_FRACTION = 0.25
#: Rows with fewer sampled returns than this are left out of the check.
_MIN_ROW_SAMPLES = 4
#: The first pass of the check looks at every this-many-th row.
_COARSE_ROW_STEP = 8
#: The sampled returns' horizontal directions, turned back by one turn's sweep over the
#: columns, must add up to at least this fraction of their number (:func:`columns_sweep_one_turn`).
_MIN_SWEEP_COHERENCE = 0.8
#: Returns nearer than this are left out of the sweep (the beams' origin offsets turn them).
_SWEEP_MIN_RANGE_M = 1.0


def _sample_stride(cols: int) -> int:
    """The column step of :func:`grid_sample`: every (cols // 128)-th column."""
    return max(1, cols // (2 * _SAMPLE_COLS))


@functools.lru_cache(maxsize=32)
def grid_sample(grid: Grid, row_step: int = 1) -> Index:
    """(rows / row_step, S) flat point indices of every (cols // 128)-th column of every
    ``row_step``-th row of ``grid`` (read-only, cached)."""
    stride = _sample_stride(grid.cols)
    flat = np.arange(grid.size, dtype=np.intp)
    out = np.ascontiguousarray(grid.to_image(flat)[::row_step, ::stride])
    out.setflags(write=False)
    return out


def grid_is_plausible(xyz: F32, grid: Grid) -> bool:
    """Does this flat point order really form ``grid``'s range image?

    In a real range image every row is one beam: its elevation ``asin(z / R)`` is nearly
    constant along the row, the row medians decrease strictly from the top row down, and
    the columns sweep one turn of azimuth in order (:func:`columns_sweep_one_turn`).
    Checked on ~8k sampled points (valid returns only) of rows with at least 4 samples; at
    least a quarter of the rows must have data. Measured: the spread is < 0.1 of the beam
    gap on every real Ouster frame here (RELLIS OS1-64, ouster-sdk OS1-64/OS1-32/OS2-128,
    staggered or not), and 6-5000x the gap for wrong orders; a wrong order with constant rows
    (e.g. 64x2048 column-major read as 128x1024) breaks the monotonic order instead.

    Args:
        xyz: (N, 3) float32 metres, no-return points at the origin (NaN tolerated).
        grid: the claimed layout.
    Returns:
        False for a point-count mismatch, too little data, or a non-image order.
    """
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] != grid.size:
        return False
    med = np.empty(grid.rows, dtype=np.float64)
    spread = np.empty(grid.rows, dtype=np.float64)
    counts = np.empty(grid.rows, dtype=np.int64)
    # Compiled passes: elevations of the sampled returns, row medians and deviations (0.43 ms
    # against 0.83 ms of small numpy passes and sorts). Each stops at the first row (of those
    # with >= 4 returns) whose median does not decrease, which fails the check below anyway.
    # Every 8th row first: medians that rise there rise in the whole sequence too, so a wrong
    # order whose first rows look right (64x2048 column-major read as 128x1024: 64 of them)
    # is rejected after 9 rows instead of 65.
    if grid.rows >= 4 * _COARSE_ROW_STEP:
        coarse = grid_sample(grid, _COARSE_ROW_STEP)
        if _checks.row_elevation_medians(xyz, coarse, med, spread, counts, 0.0,
                                         _MIN_ROW_SAMPLES) < coarse.shape[0]:
            return False
    measured = _checks.row_elevation_medians(xyz, grid_sample(grid), med, spread, counts,
                                             0.0, _MIN_ROW_SAMPLES)
    return (measured == grid.rows and rows_form_image(med, spread, counts)
            and columns_sweep_one_turn(xyz, grid))


@functools.lru_cache(maxsize=32)
def _column_angles(cols: int) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """cos and sin (S,) of 2π c / cols for the columns c that :func:`grid_sample` takes."""
    turn = _sweep(cols, _sample_stride(cols))  # exp(-i 2π c / cols), the destagger's sweep
    out = (np.ascontiguousarray(turn.real), np.ascontiguousarray(-turn.imag))
    for a in out:
        a.setflags(write=False)
    return out


def columns_sweep_one_turn(xyz: F32, grid: Grid) -> bool:
    """Do the grid's columns advance steadily through one turn of azimuth?

    The rows alone cannot tell a range image from one whose columns are out of order: a
    scan with its columns permuted, or two scans side by side read as one of twice the
    columns, has the same beams in its rows (and got labels from wrong image neighbours:
    20.5 % of the RELLIS scan's labels differed with its columns permuted). In a real image
    the azimuth of column c is ``θ0 + off_r ± 2π c / cols`` (``off_r`` the beam's stagger,
    within a few degrees), so the sampled returns' horizontal directions turned back by
    ``∓ 2π c / cols`` all point the same way and add up to nearly their number
    (:func:`app.pipeline.kernels.checks.sweep_coherence`, ~0.04 ms on the check's ~8k
    points). Measured: 0.993-1.000 on every real Ouster frame here (RELLIS OS1-64;
    ouster-sdk OS0-32, OS0-128, OS1-32, OS1-64, OS1-128, OS2-32, OS2-128, staggered and
    destaggered; pcap and OSF frames, one with 384 of its 1,024 columns); 0.05-0.20 with the
    columns permuted, 0.24-0.46 with 64-column blocks shuffled, 0.000 for a scan side by
    side with itself. A scan rolled to start at another column keeps its sweep.

    Args:
        xyz: (N, 3) float32 metres in ``grid``'s flat order (invalid points anything).
        grid: the claimed layout.
    Returns:
        False when the sampled returns beyond 1 m (horizontally) do not sweep one turn;
        True also when fewer than 16 of them have data (the row check refuses those).
    """
    cos_c, sin_c = _column_angles(grid.cols)
    coherence, n = _checks.sweep_coherence(xyz, grid_sample(grid), cos_c, sin_c,
                                           _SWEEP_MIN_RANGE_M)
    if n < 16:
        return True
    return bool(coherence >= _MIN_SWEEP_COHERENCE)


def rows_form_image(med: npt.NDArray[np.float64], spread: npt.NDArray[np.float64],
                    counts: npt.NDArray[np.int64]) -> bool:
    """:func:`grid_is_plausible`'s rule on every row's statistics (H,) each: median elevation
    and its median absolute deviation (radians), sampled returns."""
    rows = np.flatnonzero(counts >= _MIN_ROW_SAMPLES)
    if rows.size < max(3, counts.size // 4):
        return False
    m = med[rows]
    step = np.diff(m) / np.diff(rows)
    if not np.all(step < 0):
        return False
    gap = np.minimum(np.r_[np.inf, -step], np.r_[-step, np.inf])
    ratio = spread[rows] / gap
    return bool(
        np.median(ratio) < _SPREAD_FRACTION and np.percentile(ratio, 90) < 2 * _SPREAD_FRACTION
    )
