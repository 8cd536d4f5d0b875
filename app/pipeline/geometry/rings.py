"""Range images of unorganised scans from spinning multi-beam sensors (Velodyne).

:func:`ring_projection` places every return of such a scan in its range image (beams from the
elevation histogram, a ``ring`` field or rings recovered from a laser-major point order, one
column per firing); :func:`projected_normals` runs the organised estimator
(:mod:`app.pipeline.geometry.organised`) on that image without materialising it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.pipeline.geometry.organised import (
    DEFAULT_METHOD,
    OrganisedMethod,
    _cells_layout,
    _normals_on_layout,
    _padding,
    _smooth_half_cols,
)
from app.pipeline.geometry.points import F32, Bool, _check_points, _check_same_length
from app.scan import Grid

#: Histogram bin of ``z / R`` (0.01° of elevation at the horizon) used to find the beams.
_RING_BIN = float(np.sin(np.deg2rad(0.01)))
#: Two beams are told apart when more than this many empty bins (0.04°) separate them; the
#: closest VLP-32C beams are 0.33° apart, and a beam's own spread on the RELLIS scan is 0.004°.
_RING_GAP_BINS = 4
#: Elevation clusters with fewer points are stray returns (mixed pixels), not beams.
_RING_MIN_POINTS = 8
#: Fewest beams / most beams / columns accepted as a spinning multi-beam scan.
_RING_MIN_ROWS, _RING_MAX_ROWS = 4, 512
_RING_MIN_COLS, _RING_MAX_COLS = 64, 16384
#: Azimuth sectors over which the firing phase is tracked (see :func:`ring_projection`).
_PHASE_SECTORS = 64
#: A projection in which more returns than this share a cell with another return of their
#: beam does not describe the scan (e.g. several sweeps merged): the caller uses the KD-tree.
_MAX_SHARED_FRACTION = 0.05
#: The same bound for rings recovered from a laser-major point order
#: (:func:`app.sensors.velodyne.rings_from_order`), which are one turn per laser by
#: construction (a merged sweep has twice the wraps and is refused there). SemanticKITTI's
#: HDL-64E returns are not evenly spaced in azimuth (steps of 0.17-0.19°, about one in seven
#: a half step of 0.07-0.10°), so 7.5 % of them share a 0.17° cell on seq00 frame 0, whatever
#: the column count (2,000-2,250 columns: 6.4-9.1 %); they take the owner's normal (below).
ORDER_MAX_SHARED_FRACTION = 0.15


@dataclass(frozen=True)
class RingProjection:
    """Where each return of an unorganised spinning-LiDAR scan sits in a range image.

    The image has ``rows`` beams (row 0 = highest elevation) by ``cols`` azimuth columns
    covering 360° (a column is one firing of the sensor), flattened beam-major:
    cell = row * cols + col.

    Attributes:
        rows, cols: image shape.
        points: (M,) intp scan indices of the points that own a cell.
        cells: (M,) intp their distinct cells.
        shared: (K,) intp scan indices of points whose cell another point of the same beam
            already owns: a sweep is cut at a fixed encoder angle, so the beams' own azimuth
            offsets (±1.4°, ±4.2° on a VLP-32C) make them see a few columns at the seam twice
            (102 of 37,322 returns on the RELLIS scan), as do dual returns.
        shared_cells: (K,) intp the cells they fall in.
        elevations: (rows,) float64 mean elevation of each row's returns, radians.
    """

    rows: int
    cols: int
    points: npt.NDArray[np.intp]
    cells: npt.NDArray[np.intp]
    shared: npt.NDArray[np.intp]
    shared_cells: npt.NDArray[np.intp]
    elevations: npt.NDArray[np.float64]

    def vertical_jumps(self, max_range_jump: float) -> npt.NDArray[np.float32]:
        """(2, rows) float32 depth gates towards the row above ([0]) and below ([1]).

        The gate ``|ΔR| < j R`` between neighbours an angle δ apart accepts a surface up to
        the incidence ``atan(j / δ)`` (a plane at incidence α changes range by ``≈ R δ tan α``
        over δ). ``max_range_jump`` is taken as the gate of the column step ``δ_h = 2π/cols``;
        rows get the gate of the same incidence at their own spacing, ``j δ_v / δ_h``
        (at least j, at most 0.9 so that an empty cell, range 0, never passes). Beams of a
        VLP-32C are 0.33° to 9.4° apart, 1.6 to 47 column steps of 0.2°: with one gate for
        all, ground beyond a few metres has no vertical neighbour at all.
        """
        gap = np.abs(np.diff(self.elevations))
        up = np.r_[gap[:1], gap] if gap.size else np.zeros(self.rows)
        down = np.r_[gap, gap[-1:]] if gap.size else np.zeros(self.rows)
        step = 2.0 * np.pi / self.cols
        j = max_range_jump * np.stack([up, down]) / step
        return np.clip(j, max_range_jump, max(0.9, max_range_jump)).astype(np.float32)

    @property
    def grid(self) -> Grid:
        return Grid(self.rows, self.cols, "beam-major")


def _elevation_rings(
    s: npt.NDArray[np.float32],
) -> tuple[npt.NDArray[np.intp], int] | None:
    """Beam index per return (0 = lowest beam) from the clusters of the histogram of
    ``s = sin(elevation) = z / R``, and the number of beams; None when the elevations do not
    form separate beams.

    Bins are ``_RING_BIN`` wide in s (0.01° of elevation at the horizon, 0.011° at ±25°).
    """
    lo = float(s.min())
    q = ((s - np.float32(lo)) * np.float32(1.0 / _RING_BIN)).astype(np.intp)
    hist = np.bincount(q)
    occupied = np.flatnonzero(hist)
    cut = np.flatnonzero(np.diff(occupied) > _RING_GAP_BINS + 1)
    starts = occupied[np.r_[0, cut + 1]]
    ends = occupied[np.r_[cut, occupied.size - 1]]
    csum = np.cumsum(hist)
    counts = csum[ends] - np.where(starts > 0, csum[np.maximum(starts - 1, 0)], 0)
    keep = counts >= _RING_MIN_POINTS
    n_rings = int(keep.sum())
    if not _RING_MIN_ROWS <= n_rings <= _RING_MAX_ROWS:
        return None
    # Boundaries halfway across the empty gap between consecutive beams (stray returns in
    # dropped clusters go to the nearer beam), applied to the bins, then to the returns.
    st, en = starts[keep], ends[keep]
    bounds = (en[:-1] + st[1:] + 1) // 2
    beam_of_bin = np.searchsorted(bounds, np.arange(hist.size), side="right").astype(np.intp)
    return beam_of_bin[q], n_rings


def ring_ranks(
    ring: np.ndarray, s: npt.NDArray[np.float32]
) -> tuple[npt.NDArray[np.intp], int] | None:
    """Beam index per return (0 = lowest) from a sensor's own ``ring`` field (or rings
    recovered from the point order, :func:`app.sensors.velodyne.rings_from_order`): ids are
    ranked by their mean elevation (drivers number them differently).

    Args:
        ring: (M,) ring id of each return (any numeric dtype). s: (M,) float32
            sin(elevation) = z / R of the same returns.
    Returns:
        ((M,) intp beam index, number of beams B), or None for ids that are not small
        non-negative integers or name fewer than 4 / more than 512 beams.
    """
    r = np.asarray(ring)
    if r.size == 0 or not np.all(np.isfinite(r)) or r.min() < 0 or r.max() >= 4 * _RING_MAX_ROWS:
        return None
    ids = r.astype(np.intp)
    if not np.array_equal(ids, r):
        return None
    count = np.bincount(ids)
    present = np.flatnonzero(count)
    if not _RING_MIN_ROWS <= present.size <= _RING_MAX_ROWS:
        return None
    mean_s = np.bincount(ids, weights=s)[present] / count[present]
    rank = np.zeros(count.size, dtype=np.intp)
    rank[present[np.argsort(mean_s, kind="stable")]] = np.arange(present.size)
    return rank[ids], int(present.size)


def _column_count(frac: npt.NDArray[np.float64], beam: npt.NDArray[np.intp]) -> int | None:
    """Firings per turn: ``round(1 / step)`` with the step (turns) between consecutive returns
    of a beam, measured on the (up to) 4 fullest beams: the median step, refined by the mean
    of the steps within ±50 % of it. None without a regular step."""
    counts = np.bincount(beam)
    chosen = np.zeros(counts.size, dtype=np.bool_)
    chosen[np.argsort(counts)[-4:]] = True
    sel = chosen[beam]
    key = np.sort(beam[sel] + frac[sel])
    steps = np.diff(key)
    steps = steps[(steps > 0) & (steps < 0.5)]  # drops the jumps from one beam to the next
    if steps.size < 64:
        return None
    med = float(np.median(steps))
    near = steps[(steps > 0.5 * med) & (steps < 1.5 * med)]
    if near.size < steps.size // 3:
        return None
    cols = round(1.0 / float(near.mean()))
    return cols if _RING_MIN_COLS <= cols <= _RING_MAX_COLS else None


def ring_projection(
    xyz: F32, rng: F32, valid: Bool, ring: npt.ArrayLike | None = None,
    max_shared: float = _MAX_SHARED_FRACTION,
) -> RingProjection | None:
    """Project an unorganised spinning multi-beam scan (Velodyne) into its range image.

    1. Beams: ``ring`` when the sensor sent it, else the clusters of the histogram of
       ``z / R`` (the beams of a spinning sensor sit at fixed elevations).
    2. Columns: ``cols = round(1 / step)`` firings per turn, the step being the azimuth
       between consecutive returns of a beam (:func:`_column_count`).
    3. Firing phase: firings are not aligned to a fixed azimuth grid (the rotation rate
       drifts: on the RELLIS VLP-32C scan the fractional column position of the returns
       drifts by ~0.3 column every 28° of azimuth), so plain rounding would put two
       consecutive firings into one column. The phase ``ψ(az)`` = fractional column
       position is tracked as a circular mean over 64 azimuth sectors, interpolated, plus a
       constant per beam (:func:`_firing_phase`); a return's column is ``round(u - ψ)`` with
       ``u = cols · az / 2π``. Measured on the RELLIS scan: ``|u - ψ - column|`` has median
       0.024 and 99th percentile 0.10 of a column.
    4. One return per cell: the first return (scan order) owns its cell, later ones of the
       same beam that land on it (the seam of the sweep, dual returns) are ``shared``.

    Args:
        xyz: (N, 3) float32 metres, sensor frame. rng: (N,) float32 metres.
        valid: (N,) bool, usable returns (only these are placed).
        ring: optional (N,) integer beam id per point (e.g. a Velodyne driver's ``ring``).
        max_shared: largest share of the returns that may share a cell (0.05;
            :data:`ORDER_MAX_SHARED_FRACTION` for rings recovered from the point order).
    Returns:
        The projection, or None when the scan is not one spinning multi-beam sweep (too few
        or too many beams, no regular azimuth step, or more than ``max_shared`` of the
        returns sharing a cell).
    """
    _check_points(xyz)
    _check_same_length(xyz.shape[0], rng=rng, valid=valid)
    with np.errstate(invalid="ignore"):
        use = valid & (rng > 0) & np.isfinite(rng)
    idx = np.flatnonzero(use)
    if idx.size < _RING_MIN_ROWS * _RING_MIN_COLS:
        return None
    p = xyz[idx]
    if not np.isfinite(p).all():
        return None
    s = np.clip(p[:, 2] / rng[idx], np.float32(-1.0), np.float32(1.0))
    found = None
    if ring is not None:
        ring_arr = np.asarray(ring)
        if ring_arr.shape != (xyz.shape[0],):
            raise BadInput(f"ring must have one value per point, got shape {ring_arr.shape}")
        found = ring_ranks(ring_arr[idx], s)
    if found is None:  # no ring field, or one that is not small integer beam ids
        found = _elevation_rings(s)
    if found is None:
        return None
    beam, n_rows = found
    counts = np.bincount(beam, minlength=n_rows)
    if np.any(counts == 0):
        return None
    # Turns in [0, 1): float32 atan2 is within 1e-7 rad, 3e-5 of a 0.2° column.
    frac = np.arctan2(p[:, 1], p[:, 0]).astype(np.float64)
    frac += np.pi
    frac *= 1.0 / (2.0 * np.pi)
    np.minimum(frac, np.nextafter(1.0, 0.0), out=frac)
    cols = _column_count(frac, beam)
    if cols is None:
        return None
    u = frac * cols
    u -= _firing_phase(u, frac, beam, n_rows)
    c = np.rint(u).astype(np.intp) % cols
    cells = ((n_rows - 1) - beam) * cols + c
    # One owner per cell: the first return in scan order; later ones are shared.
    rank = np.arange(idx.size, dtype=np.intp)
    owner = np.full(n_rows * cols, idx.size, dtype=np.intp)
    np.minimum.at(owner, cells, rank)
    shared = owner[cells] != rank
    if np.count_nonzero(shared) > max_shared * idx.size:
        return None
    mean_s = np.bincount(beam, weights=s, minlength=n_rows) / counts
    keep = ~shared
    return RingProjection(
        rows=n_rows,
        cols=cols,
        points=idx[keep],
        cells=cells[keep],
        shared=idx[shared],
        shared_cells=cells[shared],
        elevations=np.arcsin(mean_s)[::-1].copy(),
    )


#: Every this-many-th return enters the firing-phase statistics (the phase varies slowly).
_PHASE_SUBSAMPLE = 4


def _firing_phase(
    u: npt.NDArray[np.float64], frac: npt.NDArray[np.float64], beam: npt.NDArray[np.intp],
    n_rows: int,
) -> npt.NDArray[np.float64]:
    """Fractional column position ψ of each return (see :func:`ring_projection`, step 3).

    Args: u (M,) column positions; frac (M,) azimuth in turns [0, 1); beam (M,) beam index.
    Returns (M,) float64 ψ in columns, defined modulo 1.
    """
    sub = slice(None, None, _PHASE_SUBSAMPLE)
    # float32 trigonometry (vectorised; 1e-7 of a turn is far below the phase's scatter).
    ang = ((2.0 * np.pi) * (u[sub] - np.floor(u[sub]))).astype(np.float32)
    sector = np.minimum((frac[sub] * _PHASE_SECTORS).astype(np.intp), _PHASE_SECTORS - 1)
    zc = np.bincount(sector, weights=np.cos(ang), minlength=_PHASE_SECTORS)
    zs = np.bincount(sector, weights=np.sin(ang), minlength=_PHASE_SECTORS)
    filled = np.flatnonzero(np.hypot(zc, zs) > 1e-9)
    if filled.size == 0:
        return np.zeros_like(u)
    phase = np.unwrap(np.arctan2(zs[filled], zc[filled]))
    centres = (filled + 0.5) / _PHASE_SECTORS
    # Periodic interpolation: the first sector again one turn later (and the last one turn
    # earlier), shifted by the whole turns the phase drifted over the sweep.
    drift = 2.0 * np.pi * np.round((phase[-1] - phase[0]) / (2.0 * np.pi))
    xs = np.r_[centres[-1] - 1.0, centres, centres[0] + 1.0]
    ys = np.r_[phase[-1] - drift, phase, phase[0] + drift] * (1.0 / (2.0 * np.pi))
    psi = np.interp(frac, xs, ys)
    # Constant offset per beam (e.g. Ouster-like azimuth offsets that are not whole columns).
    rest = ang - ((2.0 * np.pi) * psi[sub]).astype(np.float32)
    bsub = beam[sub]
    bc = np.bincount(bsub, weights=np.cos(rest), minlength=n_rows)
    bs = np.bincount(bsub, weights=np.sin(rest), minlength=n_rows)
    psi += (np.arctan2(bs, bc) * (1.0 / (2.0 * np.pi)))[beam]
    return psi


def projected_normals(
    xyz: F32, rng: F32, valid: Bool, max_range_jump: float,
    method: OrganisedMethod = DEFAULT_METHOD, ring: npt.ArrayLike | None = None,
    projection: RingProjection | None = None, max_shared: float = _MAX_SHARED_FRACTION,
) -> tuple[F32, Bool] | None:
    """Normals of an unorganised spinning-LiDAR scan from its range image (see
    :func:`ring_projection`), by the organised estimator (``method``) on that image, with
    the per-row vertical gates of :meth:`RingProjection.vertical_jumps`.

    The image is never materialised: its index map points straight into the scan's arrays.
    A return that shares a cell takes the owner's normal when its range passes the depth
    gate against the owner's (the same surface seen again at the seam of the sweep).

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres. valid: (N,) bool.
        max_range_jump: depth gate in (0, 1] (see :func:`organised_normals`).
        ring: optional (N,) beam ids. projection: a projection already computed for this scan.
        max_shared: see :func:`ring_projection`.
    Returns:
        ((N, 3) float32 unit normals oriented towards the sensor, zeros where not ok, (N,)
        bool ok) in the scan's order, or None when the scan has no ring structure (use
        :func:`unorganised_normals`).
    """
    if not (np.isfinite(max_range_jump) and 0 < max_range_jump <= 1):
        raise InvalidParameter(f"max_range_jump must be in (0, 1], got {max_range_jump}")
    if method not in ("smooth", "pca", "cross"):
        raise InvalidParameter(f"method must be 'smooth', 'pca' or 'cross', got {method!r}")
    proj = (projection if projection is not None
            else ring_projection(xyz, rng, valid, ring, max_shared))
    if proj is None:
        return None
    n_pts = xyz.shape[0]
    placed = np.zeros(n_pts, dtype=np.bool_)
    placed[proj.points] = True
    half_cols = _smooth_half_cols(proj.cols)
    pr, pc = _padding(method, half_cols)
    lay = _cells_layout(proj.rows, proj.cols, proj.cells, proj.points, n_pts, pr, pc)
    if proj.shared.size:
        # Shared returns read their owner's cell: ``back`` of the owner, gated below.
        back = lay.back.copy()
        owner = np.empty(proj.rows * proj.cols, dtype=np.intp)
        owner[proj.cells] = proj.points
        own = owner[proj.shared_cells]
        back[proj.shared] = back[own]
        lay.back = back
        r_own = rng[own]
        same = np.abs(rng[proj.shared] - r_own) < np.float32(max_range_jump) * r_own
        placed[proj.shared[same]] = True
    normals, ok = _normals_on_layout(
        xyz, rng, placed & np.isfinite(rng) & (rng > 0), lay, max_range_jump, method, half_cols,
        proj.vertical_jumps(max_range_jump),
    )
    # Points in no cell (invalid, or shared across a depth jump) read cell 0: clear them.
    if not placed.all():
        normals[~placed] = 0.0
        ok &= placed
    return normals, ok

