"""Normals of an organised scan (a range image) from its image neighbours, no search.

The estimator, chosen by measurement (``organised_normals(method=...)``):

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
(:func:`~app.pipeline.geometry.stagger.stagger_shifts`, measured from the data), otherwise
vertical image neighbours are up to 2.5° apart in azimuth.

Limitation of the depth gate ``|R_nb - R_c| < j R_c``: on flat ground the range ratio of
adjacent beams grows like ``Δelevation / tan(elevation)``, so with j = 0.1 and an OS1-64
(0.53° beam gap) 1.7 m above the ground, ground points beyond ~19 m have no vertical
neighbour and get no normal (ok = False).
"""


from __future__ import annotations

import functools
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.pipeline.geometry.points import F32, Bool, _check_points, _check_same_length
from app.pipeline.geometry.stagger import stagger_shifts
from app.pipeline.kernels import normals as _kernels
from app.pipeline.scratch import Scratch, scratch
from app.scan import Grid

OrganisedMethod = Literal["smooth", "pca", "cross"]

#: Default organised estimator (chosen by measurement, see the module docstring).
DEFAULT_METHOD: OrganisedMethod = "smooth"
#: Window (rows, columns) of the covariance of the "pca" estimator.
PCA_WINDOW = (3, 5)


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

