"""Per-scan geometry: ranges, beam vectors, surface normals and the angle of incidence.

Vectorised numpy and compiled per-cell loops (:mod:`app.pipeline.kernels`) on float32, plus
open3d's KD-tree for clouds without beams.
Normals are always oriented towards the sensor (``n · l <= 0`` with ``l = p / R`` the unit beam
vector), so ``cos α = |n · l| = -n · l``.

Normal estimators (:func:`estimate_normals` picks one):

* organised scans (a range image, ``Scan.grid`` set): neighbours in the image, no search;
* unorganised scans of a spinning multi-beam sensor (Velodyne): the points are projected into
  their range image (beams from the elevation histogram, a ``ring`` field or rings recovered
  from a laser-major point order, one column per firing, see :func:`ring_projection`) and
  the organised estimator runs on it: 5-6x less CPU than the KD-tree, flat concrete 1.6°
  from level instead of 5.9° (see :func:`estimate_normals`);
* anything else (no beams to be found): open3d ``estimate_normals``, hybrid radius/k search.

Organised estimator, chosen by measurement (``organised_normals(method=...)``):

* ``"cross"``: cross product of the horizontal and vertical tangents (central differences,
  one-sided at depth edges). Range noise of a few cm over a 0.18° column step makes the
  tangents noisy.
* ``"pca"``: smallest eigenvector of the depth-gated 3x5 window covariance.
* ``"smooth"`` (default): first replace each range by its depth-gated, point-symmetric mean
  (±3 columns of the same beam, then the beams above and below; only pairs of opposite
  neighbours that both pass the gate, so a linear range profile is not biased) and move the
  point along its own ray to that range, then take the tangents' cross product. LiDAR noise
  is range noise along the ray; beam directions are precise, so denoising the range alone
  keeps the geometry and costs scalar work only.

Median angular error against the simulator's truth (default scene, 64 x 2048, range noise
σ 1.5 cm / 3 cm; staggered beams in brackets): cross 4.1° / 8.2°, pca 1.2° (1.2°) / 2.5°,
smooth 0.56° (0.70°) / 1.1° (1.2°). On the real RELLIS scan, flat concrete (label 23)
normals are this far from vertical (median): smooth 1.9°, pca 2.1°, cross 2.5°, open3d
(radius 0.5 m, 16 neighbours) 9.3°. Time on the 131,072-point RELLIS scan, one core (median
of 50): smooth 4.3 ms plus the 0.77 ms destagger estimate — compiled kernels
(:mod:`app.pipeline.kernels.normals`: gather 0.2, range smoothing 1.1, moved points 0.3,
tangents and the gather back to scan order 1.9), against 9.2-9.5 ms for the former ~150
band-wise numpy passes, the same bits (tests/pipeline/test_fast_paths.py keeps that numpy
form as its reference); pca ~23 ms (numpy, memory-bound: 14 window offsets x 9 moment
channels), open3d ~140 ms on 2 threads (~235 ms on one).

Known blending: at a crease (two surfaces meeting with continuous range, e.g. a wall base on
the ground) no depth gate can separate them; "smooth" blends within ±2 rows / ±4 columns of
the crease, "pca" ±1 / ±2, "cross" ±1 / ±1.

Staggered Ouster data (RELLIS-3D ``.bin``, ouster-sdk frames) is destaggered first
(:func:`stagger_shifts`, measured from the data), otherwise vertical image neighbours are up
to 2.5° apart in azimuth.

Limitation of the depth gate ``|R_nb - R_c| < j R_c``: on flat ground the range ratio of
adjacent beams grows like ``Δelevation / tan(elevation)``, so with j = 0.1 and an OS1-64
(0.53° beam gap) 1.7 m above the ground, ground points beyond ~19 m have no vertical
neighbour and get no normal (ok = False).
"""

from __future__ import annotations

import functools
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.pipeline.kernels import checks as _checks
from app.pipeline.kernels import normals as _kernels
from app.pipeline.kernels import points as _points
from app.pipeline.scratch import Scratch, scratch
from app.profiles import NormalParams
from app.scan import Grid, Scan

F32 = npt.NDArray[np.float32]
Bool = npt.NDArray[np.bool_]
Index = npt.NDArray[np.intp]
OrganisedMethod = Literal["smooth", "pca", "cross"]


# ---------------------------------------------------------------------------- small helpers
def _check_points(xyz: np.ndarray, name: str = "xyz") -> None:
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInput(f"{name} must have shape (N, 3), got {xyz.shape}")


def _check_same_length(n: int, **arrays: np.ndarray) -> None:
    for name, arr in arrays.items():
        if arr.shape[:1] != (n,):
            raise BadInput(f"{name} must have one value per point ({n}), got shape {arr.shape}")


def ranges(xyz: F32) -> F32:
    """Euclidean range of each point, ``sqrt((x² + y²) + z²)`` in float32.

    Args:
        xyz: (N, 3) float32 metres, sensor frame (any strides: a column view of the decoded
            KITTI rows is read in place).
    Returns:
        (N,) float32 metres (0 for no-return points stored as the origin).
    """
    _check_points(xyz)
    x = np.asarray(xyz, dtype=np.float32)
    # Same sum order as einsum("ij,ij->i"), bit for bit, 3x faster on the strided rows of a
    # decoded body (measured 0.33 against 0.94-1.25 ms on the 131,072-point scan): 1-D
    # column passes, no (N, 3) temporary.
    out = np.multiply(x[:, 0], x[:, 0])
    tmp = np.multiply(x[:, 1], x[:, 1])
    out += tmp
    np.multiply(x[:, 2], x[:, 2], out=tmp)
    out += tmp
    return np.sqrt(out, out=out)


def beam_directions(xyz: F32, rng: F32) -> F32:
    """Unit beam vectors ``l = xyz / R``.

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres (see :func:`ranges`).
    Returns:
        (N, 3) float32 unit vectors; zeros where ``R == 0`` (or R is not finite).
    """
    _check_points(xyz)
    _check_same_length(xyz.shape[0], rng=rng)
    r = np.asarray(rng, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        usable = (r > 0) & np.isfinite(r)
    # Dividing by +inf where R is unusable gives the zeros directly (no masked divide into a
    # zeroed array), one 1-D pass per coordinate: 0.32 ms on the 131,072-point scan whether
    # ``xyz`` is contiguous or a strided view of the decoded rows, against 2.0 ms for the
    # masked (N, 3) divide and 2.6 ms for a broadcast divide of the strided view. The same
    # quotients bit for bit.
    den = np.where(usable, r, np.float32(np.inf))
    out = np.empty(xyz.shape, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        for k in range(3):
            np.divide(xyz[:, k], den, out=out[:, k])
    if not np.isfinite(out).all():
        out[~usable] = 0.0  # inf / inf and NaN / inf are NaN, not 0
    return out


@dataclass(frozen=True)
class PreparedPoints:
    """Per-point quantities of a scan before any neighbourhood (all (N,) unless noted).

    rng: float32 metres. intensity: float32 ``intensity * scale``, NaN where not finite.
    finite: bool, range and scaled intensity finite. valid: bool, finite, within the profile's
    range limits and intensity >= 0. beams: (N, 3) float32 unit beam vectors ``xyz / R``,
    zeros where not valid.
    """

    rng: F32
    intensity: F32
    finite: Bool
    valid: Bool
    beams: F32


def prepare_points(
    xyz: F32, intensity: F32, scale: float, min_range_m: float, max_range_m: float
) -> PreparedPoints:
    """Range, scaled intensity, validity and beam vector of every point in one compiled pass.

    The same bits as :func:`ranges`, ``intensity * float32(scale)`` (NaN where the point is not
    finite), the float32 range comparisons and :func:`beam_directions` of the zeroed invalid
    points (0.8 ms on the 131,072-point scan; it replaced separate numpy passes for these and
    a zeroed copy of the coordinates that alone cost 2.2 ms).

    Args:
        xyz: (N, 3) float32 metres, any strides. intensity: (N,) float32, any stride.
        scale: factor to the profile's intensity units. min_range_m, max_range_m: metres.
    Returns:
        :class:`PreparedPoints`.
    """
    _check_points(xyz)
    _check_same_length(xyz.shape[0], intensity=intensity)
    n = xyz.shape[0]
    out = PreparedPoints(
        rng=np.empty(n, dtype=np.float32),
        intensity=np.empty(n, dtype=np.float32),
        finite=np.empty(n, dtype=np.bool_),
        valid=np.empty(n, dtype=np.bool_),
        beams=np.empty((n, 3), dtype=np.float32),
    )
    _points.prepare_points(
        np.asarray(xyz, dtype=np.float32), np.asarray(intensity, dtype=np.float32),
        float(np.float32(scale)), min_range_m, max_range_m, out.rng, out.intensity,
        out.finite.view(np.uint8), out.valid.view(np.uint8), out.beams,
    )
    return out


def take_rows(values: np.ndarray, idx: npt.ArrayLike) -> np.ndarray:
    """``values[idx]`` for a C-contiguous (N, k) array, gathering whole rows at once.

    ``np.take`` on a view of each row as one opaque item moves one 12-byte row per index
    instead of k separate elements: measured 0.15 against 0.64 ms for 39,351 rows of a
    (131,072, 3) float32 array. Same values, fresh (M, k) array.

    Args:
        values: (N, k) array (any dtype). idx: (M,) integer indices.
    Returns:
        (M, k) array of the same dtype.
    """
    v = np.ascontiguousarray(values)
    if v.ndim != 2:
        raise BadInput(f"take_rows needs an (N, k) array, got shape {v.shape}")
    row = np.dtype((np.void, v.dtype.itemsize * v.shape[1]))
    rows = np.take(v.view(row).reshape(-1), np.asarray(idx, dtype=np.intp))
    return rows.view(v.dtype).reshape(-1, v.shape[1])


def cos_incidence(normals: F32, l: F32) -> F32:  # noqa: E741 (l is the paper's symbol)
    """``cos α = |n · l|`` clipped to [0, 1].

    Args:
        normals: (N, 3) unit normals (sign irrelevant). l: (N, 3) unit beam vectors.
    Returns:
        (N,) float32, 0 where either vector is zero.
    """
    _check_points(normals, "normals")
    _check_points(l, "l")
    _check_same_length(normals.shape[0], l=l)
    c = np.abs(np.einsum("ij,ij->i", normals, l, dtype=np.float32))
    return np.clip(c, 0.0, 1.0).astype(np.float32, copy=False)


def geometric_alpha(normals: F32, l: F32) -> F32:  # noqa: E741
    """Angle of incidence ``α = arccos(|n · l|)``.

    Args:
        normals: (N, 3) unit normals. l: (N, 3) unit beam vectors.
    Returns:
        (N,) float32 radians in [0, π/2] (π/2 where a vector is zero).
    """
    return np.arccos(cos_incidence(normals, l)).astype(np.float32, copy=False)


# ---------------------------------------------------------------------------- organised
#: Default organised estimator (chosen by measurement, see the module docstring).
DEFAULT_METHOD: OrganisedMethod = "smooth"
#: Window (rows, columns) of the covariance of the "pca" estimator.
PCA_WINDOW = (3, 5)
#: Columns sampled per row when estimating the stagger or checking a grid.
_SAMPLE_COLS = 64


def _row_medians(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median of ``values[r, mask[r]]`` for every row r of (H, M) arrays, vectorised.

    Returns (H,) float64 medians (NaN for empty rows) and (H,) int64 counts.
    """
    counts = mask.sum(axis=1)
    srt = np.sort(np.where(mask, values, np.inf), axis=1)
    lo = np.clip((counts - 1) // 2, 0, None)
    hi = np.clip(counts // 2, 0, None)
    lo = np.minimum(lo, values.shape[1] - 1)
    hi = np.minimum(hi, values.shape[1] - 1)
    med = 0.5 * (
        np.take_along_axis(srt, lo[:, None], axis=1)[:, 0]
        + np.take_along_axis(srt, hi[:, None], axis=1)[:, 0]
    )
    return np.where(counts > 0, med, np.nan), counts


def stagger_shifts(xyz_img: F32, valid: Bool) -> npt.NDArray[np.int64]:
    """Per-beam column shift that destaggers a range image.

    Ouster frames that are not destaggered (the RELLIS-3D OS1-64 ``.bin``, the ouster-sdk
    frames) fire each beam at its own azimuth offset: in one column, adjacent beams are up to
    ~2.5° (14 columns at 2048) apart, so "vertical" image neighbours are not vertical
    neighbours on the surface. ``D[r, c] = X[r, (c + shift[r]) % W]`` puts points of equal
    azimuth into one column.

    Measured on a few thousand sampled points: beam r at column c has azimuth
    ``θ0 + off_r ± 2π c / W``. The sweep direction (±) is the one under which the
    de-rotated sample directions ``exp(i (az ∓ 2π c / W))`` add up coherently, ``θ0`` is the
    angle of that sum, ``off_r`` the row median of the remainder, and
    ``shift_r = round(∓ off_r W / 2π)`` relative to the median beam.

    Args:
        xyz_img: (H, W, 3) float32 metres. valid: (H, W) bool.
    Returns:
        (H,) int64 columns; zeros for rows without data, or all zeros when the image shows no
        coherent azimuth sweep (not a range image).
    """
    h, w = valid.shape
    shifts = np.zeros(h, dtype=np.int64)
    if w < 8:
        return shifts
    stride = max(1, w // _SAMPLE_COLS)
    z = _unit_xy(xyz_img[:, ::stride], valid[:, ::stride])
    n_valid = int(np.count_nonzero(z))
    if n_valid < 16:
        return shifts
    rot = _sweep(w, stride)  # exp(-i 2π c / W) for the sampled columns
    # The sweep direction is the one under which the de-rotated directions add up.
    s_dec, s_inc = (z * np.conj(rot)).sum(), (z * rot).sum()
    sign, total = (-1.0, s_dec) if abs(s_dec) >= abs(s_inc) else (1.0, s_inc)
    if abs(total) < 0.5 * n_valid:
        return shifts
    derot = (rot if sign > 0 else np.conj(rot)) * (abs(total) / total)
    off, counts = _row_medians(np.angle(z * derot), z != 0)
    # Rows with few samples (mostly sky) are measured again on 8x more of their columns.
    sparse = np.flatnonzero(counts < 8)
    if sparse.size and stride > 1:
        fine = max(1, stride // 8)
        zf = _unit_xy(xyz_img[sparse, ::fine], valid[sparse, ::fine])
        rf = _sweep(w, fine)
        dense = (rf if sign > 0 else np.conj(rf)) * (abs(total) / total)
        off[sparse], counts[sparse] = _row_medians(np.angle(zf * dense), zf != 0)
    rows = counts >= 3
    if not rows.any():
        return shifts
    sh = np.round(-sign * off[rows] * w / (2.0 * np.pi)).astype(np.int64)
    shifts[rows] = sh - int(np.sort(sh)[sh.size // 2])
    # A shift beyond a quarter turn is no stagger: the image is not what it claims to be.
    if np.abs(shifts).max() > w // 4:
        return np.zeros(h, dtype=np.int64)
    return shifts


class StaggerCache:
    """Destagger shifts per grid, measured once and re-checked cheaply on every scan.

    A sensor's stagger is fixed by its beam azimuth offsets. Measuring it
    (:func:`stagger_shifts`) costs milliseconds; checking that the
    cached shifts still align the beams costs about 0.2 ms: over 16 sampled columns, the
    azimuths of the rows after destaggering must stay close to their column's mean azimuth
    (median deviation below 0.5 columns, 95th percentile below 1.5).
    """

    def __init__(self) -> None:
        self._shifts: dict[Grid, npt.NDArray[np.int64]] = {}
        self._lock = threading.Lock()

    def get(self, grid: Grid, xyz: F32, valid: Bool) -> npt.NDArray[np.int64]:
        """(H,) int64 shifts for this scan (``xyz`` (N, 3) f32 m, ``valid`` (N,) bool)."""
        cached = self._shifts.get(grid)
        if cached is not None and _shifts_fit(grid, xyz, valid, cached):
            return cached
        shifts = stagger_shifts(grid.to_image(xyz), grid.to_image(valid))
        with self._lock:
            self._shifts[grid] = shifts
        return shifts


@functools.lru_cache(maxsize=16)
def _check_index(grid: Grid, shifts: tuple[int, ...]) -> Index:
    """(H, S) flat point indices of 16 sampled destaggered columns (all rows)."""
    h, w = grid.rows, grid.cols
    img_cols = (np.arange(0, w, max(1, w // 16))[None, :] + np.asarray(shifts)[:, None]) % w
    rows = np.arange(h)[:, None]
    flat = img_cols * h + rows if grid.order == "column-major" else rows * w + img_cols
    out = np.ascontiguousarray(flat, dtype=np.intp)
    out.setflags(write=False)
    return out


def _shifts_fit(grid: Grid, xyz: F32, valid: Bool, shifts: npt.NDArray[np.int64]) -> bool:
    """Do ``shifts`` still put each sampled column's beams at one azimuth? (see StaggerCache)"""
    flat = _check_index(grid, tuple(int(v) for v in shifts))
    px = np.take(xyz[:, 0], flat)
    py = np.take(xyz[:, 1], flat)
    ok = np.take(valid, flat) & ((px != 0) | (py != 0))
    n_ok = np.count_nonzero(ok)
    if n_ok < 16:
        return True  # nothing to check against (an almost empty scan): keep the cache
    az = np.arctan2(py, px)
    # Reference azimuth per column: the circular mean of its beams.
    ref = np.arctan2(np.sum(np.sin(az) * ok, axis=0), np.sum(np.cos(az) * ok, axis=0))
    dev = np.abs(np.mod(az - ref + np.pi, 2 * np.pi) - np.pi)[ok] * (grid.cols / (2 * np.pi))
    # median below 0.5 columns and 95th percentile below 1.5 (counted, no sort)
    return bool(np.count_nonzero(dev < 0.5) >= 0.5 * n_ok
                and np.count_nonzero(dev < 1.5) >= 0.95 * n_ok)


@functools.lru_cache(maxsize=16)
def _sweep(w: int, stride: int) -> npt.NDArray[np.complex128]:
    """exp(-i 2π c / w) for columns c = 0, stride, 2 stride, ... (read-only, cached)."""
    out = np.exp(-2j * np.pi * np.arange(0, w, stride) / w)
    out.setflags(write=False)
    return out


def _unit_xy(xyz: np.ndarray, valid: np.ndarray) -> npt.NDArray[np.complex128]:
    """Horizontal unit directions x + iy (rows, cols) of an image block; 0 where invalid
    (invalid points' coordinates may be anything, NaN and inf included)."""
    with np.errstate(invalid="ignore", over="ignore"):
        z = xyz[..., 0] + 1j * xyz[..., 1].astype(np.float64)
        mag = np.abs(z)
        use = valid & (mag > 0) & np.isfinite(mag)
        return np.where(use, z / np.where(use, mag, 1.0), 0.0)


class _Layout:
    """Index map from a flat scan to a padded, destaggered range image stored as 1-D rows.

    The padded image has ``hp = H + 2 pr`` rows of ``wp = W2 + 2 pc`` cells, flattened and
    surrounded by ``margin`` extra cells, so that the neighbour (dr, dc) of every cell of the
    inner rows is the contiguous slice shifted by ``dr * wp + dc`` (no copies). ``idx`` holds
    flat point indices, N (a sentinel, invalid point) outside the scan. With ``wrap``, columns
    are taken modulo W (W2 = W); without, the image is widened by the stagger span (W2 = W +
    span) so that no point is lost. ``back`` (N,) gives each point's position in the inner
    range ``[start, start + H * wp)`` (0 for points in no cell: see :func:`_cells_layout`).

    Built by :func:`_grid_layout` (an organised scan) or :func:`_cells_layout` (a projected
    one) from ``img`` (hp, wp) intp point indices and ``real`` (hp, wp) bool, the cells that
    are the point's own (not a wrap-around copy in a padding column).
    """

    def __init__(
        self, img: npt.NDArray[np.intp], real: Bool, n: int, h: int, pr: int, pc: int
    ) -> None:
        self.margin = pc
        self.wp = img.shape[1]
        self.h, self.w2, self.pr, self.pc = h, self.wp - 2 * pc, pr, pc
        self.idx = np.pad(img.ravel(), pc, constant_values=n).astype(np.intp)
        self.start = self.margin + pr * self.wp
        self.length = h * self.wp
        pos = (np.arange(img.size, dtype=np.intp) - pr * self.wp).reshape(img.shape)
        back = np.zeros(n, dtype=np.intp)
        back[img[real]] = pos[real]
        self.back = back
        self.idx.setflags(write=False)
        self.back.setflags(write=False)

    def bands(self) -> list[_Band]:
        """The inner range cut into bands of whole rows of about ``_BAND_CELLS`` cells.

        Working band by band keeps every temporary small (cache-resident, no fresh pages):
        measured 3-4x faster than whole-image numpy passes on the 2048 x 64 RELLIS scan.
        """
        rows = max(1, _BAND_CELLS // self.wp)
        cap = rows * self.wp
        return [
            _Band(self, r0 * self.wp, min(self.h, r0 + rows) * self.wp, cap)
            for r0 in range(0, self.h, rows)
        ]


class _Band:
    """Cells ``[a, b)`` of a layout's inner range (whole rows); ``cap`` is the largest band
    size of the layout (the scratch arrays' length)."""

    def __init__(self, lay: _Layout, a: int, b: int, cap: int) -> None:
        self.lay, self.a, self.b, self.cap = lay, a, b, cap

    def view(self, arr: np.ndarray, dr: int, dc: int) -> np.ndarray:
        """Slice of padded ``arr`` (..., total): out[..., q] = the neighbour (dr, dc) of the
        band's cell q (no copy)."""
        k = self.lay.start + dr * self.lay.wp + dc
        return arr[..., k + self.a : k + self.b]


#: Cells per band (see :meth:`_Layout.bands`).
_BAND_CELLS = 32768


@functools.lru_cache(maxsize=8)
def _layout(grid: Grid, shifts: tuple[int, ...], wrap: bool, pr: int, pc: int) -> _Layout:
    # Scans of one sensor share grid and stagger: the maps are built once and reused.
    return _grid_layout(grid, shifts, wrap, pr, pc)


def _grid_layout(grid: Grid, shifts: tuple[int, ...], wrap: bool, pr: int, pc: int) -> _Layout:
    """The layout of an organised scan: ``grid`` destaggered by per-row ``shifts``."""
    h, w, n = grid.rows, grid.cols, grid.size
    s = np.asarray(shifts, dtype=np.int64)
    smax = int(s.max(initial=0))
    w2 = w if wrap else w + smax - int(s.min(initial=0))
    rr = np.arange(-pr, h + pr, dtype=np.int64)[:, None]
    cc = np.arange(-pc, w2 + pc, dtype=np.int64)[None, :]
    row_in = (rr >= 0) & (rr < h)
    rs = np.where(row_in, s[np.clip(rr, 0, h - 1)], 0)
    if wrap:
        src = (cc + rs) % w
        inside = np.broadcast_to(row_in, (rr.shape[0], cc.shape[1]))
    else:
        src = cc + rs - smax
        inside = row_in & (src >= 0) & (src < w)
    r_safe = np.clip(rr, 0, h - 1)
    c_safe = np.clip(src, 0, w - 1)
    flat = c_safe * h + r_safe if grid.order == "column-major" else r_safe * w + c_safe
    img = np.where(inside, flat, n).astype(np.intp)
    # Inner cells whose column is a wrap-around copy must not claim the point in ``back``.
    real = np.zeros(img.shape, dtype=np.bool_)
    real[pr : pr + h, pc : pc + w2] = inside[pr : pr + h, pc : pc + w2]
    return _Layout(img, real, n, h, pr, pc)


def _cells_layout(
    rows: int, cols: int, cells: npt.NDArray[np.intp], points: npt.NDArray[np.intp], n: int,
    pr: int, pc: int,
) -> _Layout:
    """The layout of a projected scan: ``points`` (M,) of an N-point scan sit in the distinct
    beam-major ``cells`` (M,) of a (rows, cols) image whose columns wrap around."""
    flat = np.full(rows * cols, n, dtype=np.intp)
    flat[cells] = points
    base = flat.reshape(rows, cols)
    img = np.full((rows + 2 * pr, cols + 2 * pc), n, dtype=np.intp)
    img[pr : pr + rows, pc : pc + cols] = base
    img[pr : pr + rows, :pc] = base[:, cols - pc :]
    img[pr : pr + rows, pc + cols :] = base[:, :pc]
    real = np.zeros(img.shape, dtype=np.bool_)
    real[pr : pr + rows, pc : pc + cols] = base < n
    return _Layout(img, real, n, rows, pr, pc)


def _smooth_half_cols(cols: int) -> int:
    """Half-width in columns of the horizontal range smoothing: 3 at 2048 columns (±0.53°),
    scaled so that coarser scans keep about the same angular extent (2 at 1024, 1 at 512)."""
    return max(1, int(cols * 3 / 2048 + 0.5))


class _BandOps:
    """Gates and scratch of one band: ``lo < R_nb < hi`` with ``lo, hi = R_c (1 ∓ j)``.

    The gate is ``|R_nb - R_c| < j R_c``. Invalid cells have range 0: as neighbours they fail
    (``0 > lo`` is false since j <= 1); as centres they have ``lo = hi = 0`` and accept nothing.
    ``vertical`` (2, H) float32, optional: per-row j towards the row above (``[0]``) and below
    (``[1]``) for neighbours in other rows (projected scans with uneven beam spacing); None
    uses ``max_range_jump`` everywhere.
    """

    def __init__(
        self, ws: Scratch, rp: np.ndarray, band: _Band, max_range_jump: float,
        vertical: np.ndarray | None = None,
    ) -> None:
        self.ws, self.rp, self.band = ws, rp, band
        m = band.b - band.a
        self.m = m
        r_c = band.view(rp, 0, 0)
        self.lo = self.f32("lo")
        self.hi = self.f32("hi")
        np.multiply(r_c, np.float32(1.0 - max_range_jump), out=self.lo)
        np.multiply(r_c, np.float32(1.0 + max_range_jump), out=self.hi)
        self.vertical = vertical
        self._vbounds: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def bounds(self, dr: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (m,) of neighbours ``dr`` rows away."""
        if dr == 0 or self.vertical is None:
            return self.lo, self.hi
        k = 0 if dr < 0 else 1
        if k not in self._vbounds:
            wp = self.band.lay.wp
            j = np.repeat(self.vertical[k, self.band.a // wp : self.band.b // wp], wp)
            r_c = self.band.view(self.rp, 0, 0)
            self._vbounds[k] = (r_c * (1.0 - j), r_c * (1.0 + j))
        return self._vbounds[k]

    def f32(self, name: str, channels: int = 0) -> np.ndarray:
        """A scratch float32 array (m,) or (channels, m) of this band."""
        if channels:
            return self.ws.get(name, (channels, self.band.cap))[:, : self.m]
        return self.ws.get(name, (self.band.cap,))[: self.m]

    def boolean(self, name: str) -> np.ndarray:
        return self.ws.get(name, (self.band.cap,), np.bool_)[: self.m]

    def gate(self, dr: int, dc: int, out: np.ndarray) -> np.ndarray:
        """Writes the (m,) bool gate of neighbour (dr, dc) into ``out``."""
        nb = self.band.view(self.rp, dr, dc)
        lo, hi = self.bounds(dr)
        np.greater(nb, lo, out=out)
        tmp = self.boolean("gate_tmp")
        np.less(nb, hi, out=tmp)
        out &= tmp
        return out


def _normalise_towards_sensor(
    n: np.ndarray, nn: np.ndarray, ok: Bool, x: np.ndarray, inv: np.ndarray, dot: np.ndarray,
    out: np.ndarray,
) -> None:
    """``out`` (m, 3) = n (3, m) / |n| (|n|² = nn) with the sign of -(n · x); zeros where
    not ok."""
    inv[...] = ~ok
    inv += nn
    np.sqrt(inv, out=inv)
    np.divide(ok, inv, out=inv)
    # n · x has the sign of n · l: facing the sensor means n · x <= 0.
    np.einsum("il,il->l", n, x, out=dot)
    np.negative(dot, out=dot)
    np.copysign(inv, dot, out=inv)
    np.multiply(n, inv, out=out.T)


def _pca_normals(ops: _BandOps, xp: np.ndarray, n_out: np.ndarray, ok_out: Bool) -> None:
    """Unit smallest-eigenvector normals of the gated PCA_WINDOW covariance of a band,
    oriented to the sensor, written point-major into ``n_out`` (m, 3) with ``ok_out`` (m,).
    Kept as the reference estimator (see the module docstring for why it is not the default).
    """
    band = ops.band
    x = band.view(xp, 0, 0)
    n_cells = x.shape[1]
    hr, hc = PCA_WINDOW[0] // 2, PCA_WINDOW[1] // 2
    cnt = (ops.hi > 0).astype(np.float32)
    s1 = np.zeros((3, n_cells), dtype=np.float32)
    s2 = np.zeros((6, n_cells), dtype=np.float32)
    d = np.empty((3, n_cells), dtype=np.float32)
    tmp = np.empty((3, n_cells), dtype=np.float32)
    g = np.empty(n_cells, dtype=np.bool_)
    gf = np.empty(n_cells, dtype=np.float32)
    has_h = np.zeros(n_cells, dtype=np.bool_)
    has_v = np.zeros(n_cells, dtype=np.bool_)
    for dr in range(-hr, hr + 1):
        for dc in range(-hc, hc + 1):
            if dr == 0 and dc == 0:
                continue
            ops.gate(dr, dc, g)
            if dr == 0:
                has_h |= g
            if dc == 0:
                has_v |= g
            gf[...] = g
            # Differences to the centre point keep float32 accurate far from the sensor.
            np.subtract(band.view(xp, dr, dc), x, out=d)
            d *= gf
            s1 += d
            cnt += gf
            np.multiply(d[0], d, out=tmp)
            s2[0:3] += tmp
            np.multiply(d[1], d[1:3], out=tmp[:2])
            s2[3:5] += tmp[:2]
            np.multiply(d[2], d[2], out=tmp[0])
            s2[5] += tmp[0]
    inv = 1.0 / np.maximum(cnt, 1.0)
    m = s1 * inv
    a = s2[0] * inv - m[0] * m[0]
    dxy = s2[1] * inv - m[0] * m[1]
    dxz = s2[2] * inv - m[0] * m[2]
    b = s2[3] * inv - m[1] * m[1]
    dyz = s2[4] * inv - m[1] * m[2]
    c = s2[5] * inv - m[2] * m[2]
    n, ok = _smallest_eigenvector(a, b, c, dxy, dxz, dyz)
    ok &= has_h & has_v
    nn = np.einsum("il,il->l", n, n)
    ok &= nn > 0
    _normalise_towards_sensor(n, nn, ok, x, np.empty_like(nn), np.empty_like(nn), n_out)
    ok_out[...] = ok


def _smallest_eigenvector(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, e: np.ndarray, f: np.ndarray
) -> tuple[np.ndarray, Bool]:
    """Eigenvector of the smallest eigenvalue of [[a, d, e], [d, b, f], [e, f, c]], batched.

    λ_min by Newton's method on the characteristic polynomial from 0 (it is convex and
    decreasing on [0, λ_min], so the iteration climbs monotonically to the root); the
    eigenvector is the column of adj(C - λ_min I) with the largest diagonal (that adjugate is
    ``μ v vᵀ``). Arrays (n,) float32; returns (3, n) unnormalised vectors and (n,) bool
    non-degenerate (a unique smallest eigenvalue, i.e. the points span a plane).
    """
    tr = a + b + c
    minors = (b * c - f * f) + (a * c - e * e) + (a * b - d * d)
    det = a * (b * c - f * f) - d * (d * c - f * e) + e * (d * f - b * e)
    lam = np.zeros_like(a)
    for _ in range(4):
        # p(λ) = det - minors λ + tr λ² - λ³ ;  p'(λ) = -minors + 2 tr λ - 3 λ².
        p = det - lam * (minors - lam * (tr - lam))
        dp = -minors + lam * (2.0 * tr - 3.0 * lam)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(dp < 0, p / dp, 0.0)
        lam -= step
    al, bl, cl = a - lam, b - lam, c - lam
    adj00 = bl * cl - f * f
    adj11 = al * cl - e * e
    adj22 = al * bl - d * d
    adj01 = e * f - d * cl
    adj02 = d * f - bl * e
    adj12 = d * e - al * f
    use1 = adj11 > adj00
    use2 = adj22 > np.maximum(adj00, adj11)
    col = np.stack([adj00, adj01, adj02])
    np.copyto(col, np.stack([adj01, adj11, adj12]), where=use1 & ~use2)
    np.copyto(col, np.stack([adj02, adj12, adj22]), where=use2)
    big = np.maximum(np.maximum(adj00, adj11), adj22)
    # adj entries scale like eigenvalue², i.e. like tr²: collinear points give big ~ 0.
    return col, big > np.float32(1e-8) * (tr * tr)


def _organised_flat(
    xyz: F32,
    rng: F32,
    valid: Bool,
    grid: Grid,
    max_range_jump: float,
    wrap: bool,
    method: OrganisedMethod,
    shifts: npt.NDArray[np.int64] | None,
    vertical: np.ndarray | None = None,
) -> tuple[F32, Bool]:
    """Organised normals of a flat scan laid out as ``grid``; (N, 3) f32 and (N,) bool.

    ``vertical``: optional (2, rows) float32 depth gates towards the row above / below (see
    :class:`_BandOps`); None gates every neighbour with ``max_range_jump``.
    """
    if not (np.isfinite(max_range_jump) and 0 < max_range_jump <= 1):
        raise InvalidParameter(f"max_range_jump must be in (0, 1], got {max_range_jump}")
    if method not in ("smooth", "pca", "cross"):
        raise InvalidParameter(f"method must be 'smooth', 'pca' or 'cross', got {method!r}")
    n_pts = grid.size
    _check_points(xyz)
    _check_same_length(n_pts, xyz=xyz, rng=rng, valid=valid)
    finite_rng = bool(np.isfinite(rng).all())
    valid = valid & (rng > 0) if finite_rng else valid & (rng > 0) & np.isfinite(rng)
    if shifts is None:
        shifts = stagger_shifts(grid.to_image(xyz), grid.to_image(valid))
    if shifts.shape != (grid.rows,):
        raise BadInput(f"column shifts must have {grid.rows} values, got {shifts.shape}")
    half_cols = _smooth_half_cols(grid.cols)
    pr, pc = _padding(method, half_cols)
    lay = _layout(grid, tuple(int(s) for s in shifts), wrap, pr, pc)
    return _normals_on_layout(xyz, rng, valid, lay, max_range_jump, method, half_cols, vertical)


def _padding(method: OrganisedMethod, half_cols: int) -> tuple[int, int]:
    """(rows, columns) of padding the method's neighbourhood needs."""
    # "smooth" needs the smoothed range one cell beyond the wrap seam: one more pad column.
    return {"smooth": (1, half_cols + 1), "pca": (PCA_WINDOW[0] // 2, PCA_WINDOW[1] // 2),
            "cross": (1, 1)}[method]


def _normals_on_layout(
    xyz: F32, rng: F32, valid: Bool, lay: _Layout, max_range_jump: float,
    method: OrganisedMethod, half_cols: int, vertical: np.ndarray | None,
) -> tuple[F32, Bool]:
    """The organised estimator on a prepared layout: (N, 3) f32 normals and (N,) bool ok of
    the N scan points (``valid`` already implies a finite ``rng > 0``).

    "smooth" and "cross" run in the compiled kernels (:mod:`app.pipeline.kernels.normals`,
    one pass per stage, 1.5 ms instead of ~11 ms of numpy passes on the 131,072-point scan);
    "pca" is the numpy reference estimator, band by band.
    """
    n_pts = xyz.shape[0]
    total = lay.idx.size
    valid_u8 = valid.view(np.uint8)
    with scratch() as ws:
        rp = ws.get("rp", (total,))
        _kernels.gather_ranges(rng, valid_u8, lay.idx, rp)
        if method == "pca":
            return _pca_on_layout(ws, xyz, valid, rp, lay, max_range_jump, vertical)
        lo_f, hi_f = np.float32(1.0 - max_range_jump), np.float32(1.0 + max_range_jump)
        if vertical is None:
            vlo = np.full((2, lay.h), lo_f, dtype=np.float32)
            vhi = np.full((2, lay.h), hi_f, dtype=np.float32)
        else:
            # Same float32 arithmetic as r_c * (1 -+ j) on a float32 j array.
            vj = np.asarray(vertical, dtype=np.float32)
            vlo, vhi = np.float32(1.0) - vj, np.float32(1.0) + vj
        rs = ws.get("rs", (lay.length,))
        direct = ws.get("direct", (4, lay.length), np.uint8)
        _kernels.smooth_ranges(
            rp, vlo, vhi, lo_f, hi_f, lay.start, lay.length, lay.wp,
            half_cols if method == "smooth" else 0, ws.get("rh", (total,)), rs, direct,
        )
        xs = ws.get("xs", (3, total))
        _kernels.moved_points(xyz, valid_u8, lay.idx, rs, lay.start, lay.length, xs)
        # Fresh output arrays: they escape the workspace.
        normals = np.empty((n_pts, 3), dtype=np.float32)
        ok = np.empty(n_pts, dtype=np.bool_)
        _kernels.tangent_normals(
            xs, direct, lay.back, lay.start, lay.wp, ws.get("n_pm", (lay.length, 3)),
            ws.get("ok", (lay.length,), np.uint8), normals, ok.view(np.uint8),
        )
        return normals, ok


def _pca_on_layout(
    ws: Scratch, xyz: F32, valid: Bool, rp: np.ndarray, lay: _Layout, max_range_jump: float,
    vertical: np.ndarray | None,
) -> tuple[F32, Bool]:
    """The "pca" estimator band by band on padded ranges ``rp``; scan-order outputs."""
    n_pts = xyz.shape[0]
    xt = ws.get("xt", (3, n_pts + 1))
    xt[:, :n_pts] = xyz.T
    xt[:, n_pts] = 0.0
    np.copyto(xt[:, :n_pts], np.float32(0.0), where=~valid)
    xp = np.take(xt, lay.idx, axis=1, out=ws.get("xp", (3, lay.idx.size)))
    n_pm = ws.get("n_pm", (lay.length, 3))
    ok = ws.get("ok", (lay.length,), np.bool_)
    for band in lay.bands():
        ops = _BandOps(ws, rp, band, max_range_jump, vertical)
        _pca_normals(ops, xp, n_pm[band.a : band.b], ok[band.a : band.b])
    # Gather whole 12-byte rows back into the scan's order (fresh arrays: they escape).
    rows = n_pm.view(np.dtype((np.void, 12))).reshape(lay.length)
    out = np.take(rows, lay.back).view(np.float32).reshape(n_pts, 3)
    return out, np.take(ok, lay.back)


def organised_normals(
    xyz_img: F32,
    rng_img: F32,
    valid: Bool,
    max_range_jump: float,
    wrap: bool = True,
    *,
    method: OrganisedMethod = DEFAULT_METHOD,
    column_shifts: npt.NDArray[np.int64] | None = None,
) -> tuple[F32, Bool]:
    """Surface normals of a range image from its image neighbours.

    Args:
        xyz_img: (H, W, 3) float32 metres, row 0 = top beam, columns in azimuth order.
        rng_img: (H, W) float32 metres. valid: (H, W) bool, usable returns.
        max_range_jump: in (0, 1]; a neighbour is used only if
            ``|R_nb - R_c| < max_range_jump * R_c`` (no normal across a depth edge).
        wrap: the first and last columns are neighbours (a full 360° scan).
        method: ``"smooth"`` (default: gated symmetric range smoothing, then tangents),
            ``"cross"`` (plain tangents) or ``"pca"`` (gated window covariance); see the
            module docstring for the measured comparison.
        column_shifts: (H,) int destagger shifts (see :func:`stagger_shifts`); None measures
            them from the data (all zeros for a destaggered image).
    Returns:
        normals: (H, W, 3) float32 unit, oriented towards the sensor (n · l <= 0); zeros where
        not ok. ok: (H, W) bool, False for invalid points, points without a usable horizontal
        and vertical neighbour, and degenerate neighbourhoods.
    """
    if xyz_img.ndim != 3 or xyz_img.shape[2] != 3:
        raise BadInput(f"xyz_img must have shape (H, W, 3), got {xyz_img.shape}")
    h, w = xyz_img.shape[:2]
    if rng_img.shape != (h, w) or valid.shape != (h, w):
        raise BadInput(
            f"rng_img {rng_img.shape} and valid {valid.shape} must match the image {(h, w)}"
        )
    shifts = None if column_shifts is None else np.asarray(column_shifts, dtype=np.int64)
    n, ok = _organised_flat(
        np.ascontiguousarray(xyz_img, dtype=np.float32).reshape(-1, 3),
        np.ascontiguousarray(rng_img, dtype=np.float32).reshape(-1),
        np.ascontiguousarray(valid, dtype=np.bool_).reshape(-1),
        Grid(h, w, "beam-major"),
        max_range_jump,
        wrap,
        method,
        shifts,
    )
    return n.reshape(h, w, 3), ok.reshape(h, w)


# ---------------------------------------------------------------------------- ring projection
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


# ---------------------------------------------------------------------------- unorganised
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
        shifts: (H,) destagger shifts of an organised scan (e.g. from a :class:`StaggerCache`:
            0.3 ms to check cached ones against 0.77 ms to measure); None measures them.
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


@functools.lru_cache(maxsize=16)
def _grid_sample(grid: Grid) -> Index:
    """(rows, S) flat point indices of every (cols // 128)-th column of ``grid``."""
    stride = max(1, grid.cols // (2 * _SAMPLE_COLS))
    flat = np.arange(grid.size, dtype=np.intp)
    out = np.ascontiguousarray(grid.to_image(flat)[:, ::stride])
    out.setflags(write=False)
    return out


def grid_is_plausible(xyz: F32, grid: Grid) -> bool:
    """Does this flat point order really form ``grid``'s range image?

    In a real range image every row is one beam: its elevation ``asin(z / R)`` is nearly
    constant along the row, and the row medians decrease strictly from the top row down.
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
    # One compiled pass: elevations of the sampled returns, row medians and deviations
    # (0.43 ms against 0.83 ms of small numpy passes and sorts).
    _checks.row_elevation_medians(xyz, _grid_sample(grid), med, spread, counts)
    rows = np.flatnonzero(counts >= 4)
    if rows.size < max(3, grid.rows // 4):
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
