# cython: language_level=3
"""Range-image normals in one pass per stage (the "smooth" and "cross" estimators).

Layout (see ``app.pipeline.geometry._Layout``): a padded range image flattened into 1-D cells,
``idx[k]`` the scan point of cell k (N, a sentinel, for padding and empty cells). The inner
rows are the cells ``[start, start + length)``; the neighbour (dr, dc) of cell k is cell
``k + dr * wp + dc``. A neighbour is used only when it passes the depth gate of the centre,
``lo < R_nb < hi`` with ``lo, hi = R_c * (1 -+ j)``; invalid cells have range 0 and fail every
gate (and accept nothing as a centre).

Every float32 operation is the one the numpy reference does, in the same order (the build
switches off fused multiply-add), so the results are the same bits: tests compare them.
"""

from libc.math cimport copysignf, sqrtf

ctypedef unsigned char u8
ctypedef Py_ssize_t isize


cdef inline bint _gate(float nb, float lo, float hi) noexcept nogil:
    return (nb > lo) & (nb < hi)  # no short-circuit: no branch


def gather_ranges(
    const float[::1] rng, const u8[::1] valid, const isize[::1] idx, float[::1] rp
) -> None:
    """rp[k] = rng[idx[k]] where that point is valid, else 0 (padding, sentinel, invalid).

    Args:
        rng: (N,) float32 metres. valid: (N,) bool as uint8 (implies a finite range > 0).
        idx: (total,) intp point of each cell, N for none. rp: (total,) float32 output.
    """
    cdef isize n = rng.shape[0], k, p
    with nogil:
        for k in range(idx.shape[0]):
            p = idx[k]
            rp[k] = rng[p] if p < n and valid[p] else <float>0.0


def smooth_ranges(
    const float[::1] rp, const float[:, ::1] vlo, const float[:, ::1] vhi,
    float lo_f, float hi_f, isize start, isize length, isize wp, int half_cols,
    float[::1] rh, float[::1] rs, u8[:, ::1] direct,
) -> None:
    """Depth-gated point-symmetric range smoothing: ±``half_cols`` columns, then ±1 row.

    For each inner cell q (k = start + q): the horizontal mean
    ``rh = (R_c + Σ_pairs (R_+d + R_-d)) / (1 + 2 pairs)`` over the pairs of opposite
    neighbours that both pass the gate, then the same vertical mean of ``rh`` over the rows
    above and below (gated on the ranges ``rp``). With ``half_cols = 0`` nothing is
    smoothed (``rs = R_c``): the plain "cross" estimator.

    Args:
        rp: (total,) float32 padded ranges (see :func:`gather_ranges`).
        vlo, vhi: (2, H) float32 gate factors towards the row above ([0]) / below ([1]).
        lo_f, hi_f: float32 gate factors within a row (1 -+ j).
        start, length, wp: the inner range and the padded row length (cells).
        half_cols: horizontal half-width (columns).
        rh: (total,) float32 scratch (horizontal means; padding set to 0 here).
        rs: (length,) float32 output, smoothed over measured range (0 where R_c = 0); also
            the pair counts' scratch of the horizontal pass.
        direct: (4, length) uint8 output, the gates of (0, 1), (0, -1), (1, 0), (-1, 0).
    """
    cdef isize q, k, d, row, total = rp.shape[0]
    cdef float rc, lo, hi, a, b, m, acc, lo_u, hi_u, lo_d, hi_d, den
    cdef bint ga, gb
    with nogil:
        for k in range(start):
            rh[k] = 0.0
        for k in range(start + length, total):
            rh[k] = 0.0
        # Offsets outside, cells inside (rh accumulates the sums, rs counts the pairs): the
        # same additions in the same order per cell, measured 1.1 against 2.1 ms cells-outside.
        for q in range(length):
            k = start + q
            rc = rp[k]
            lo = rc * lo_f
            hi = rc * hi_f
            direct[0, q] = _gate(rp[k + 1], lo, hi)
            direct[1, q] = _gate(rp[k - 1], lo, hi)
            rh[k] = rc
            rs[q] = 0.0
        for d in range(1, half_cols + 1):
            for q in range(length):
                k = start + q
                rc = rp[k]
                lo = rc * lo_f
                hi = rc * hi_f
                a = rp[k + d]
                b = rp[k - d]
                # Branch-free: adding (a + b) * 0 leaves the sum unchanged (finite ranges).
                m = <float>(_gate(a, lo, hi) & _gate(b, lo, hi))
                rh[k] = rh[k] + (a + b) * m
                rs[q] = rs[q] + m
        for q in range(length):
            k = start + q
            rh[k] = rh[k] / (rs[q] * <float>2.0 + <float>1.0)
        # Rows, then columns: no integer division per cell.
        for row in range(length // wp):
            for q in range(row * wp, (row + 1) * wp):
                k = start + q
                rc = rp[k]
                lo_u = rc * vlo[0, row]
                hi_u = rc * vhi[0, row]
                lo_d = rc * vlo[1, row]
                hi_d = rc * vhi[1, row]
                ga = _gate(rp[k + wp], lo_d, hi_d)
                gb = _gate(rp[k - wp], lo_u, hi_u)
                direct[2, q] = ga
                direct[3, q] = gb
                if half_cols == 0:
                    rs[q] = <float>(rc != 0)
                    continue
                m = <float>(ga & gb)
                acc = rh[k] + (rh[k + wp] + rh[k - wp]) * m
                acc = acc / (m * <float>2.0 + <float>1.0)
                den = rc if rc != 0 else <float>1.0
                rs[q] = acc / den


def moved_points(
    const float[:, :] xyz, const u8[::1] valid, const isize[::1] idx, const float[::1] rs,
    isize start, isize length, float[:, ::1] xs,
) -> None:
    """xs[:, k] = the cell's point moved along its ray by the ratio ``rs`` (0 outside the
    inner range and at invalid or empty cells).

    Args:
        xyz: (N, 3) float32 metres, any strides. valid: (N,) uint8. idx: (total,) intp.
        rs: (length,) float32 (see :func:`smooth_ranges`). xs: (3, total) float32 output.
    """
    cdef isize n = xyz.shape[0], total = idx.shape[0], k, q, p, c
    cdef float s
    with nogil:
        for c in range(3):
            for k in range(start):
                xs[c, k] = 0.0
            for k in range(start + length, total):
                xs[c, k] = 0.0
        for q in range(length):
            k = start + q
            p = idx[k]
            s = rs[q]
            if p < n and valid[p]:
                for c in range(3):
                    xs[c, k] = xyz[p, c] * s
            else:
                for c in range(3):
                    xs[c, k] = 0.0


def tangent_normals(
    const float[:, ::1] xs, const u8[:, ::1] direct, const isize[::1] back, isize start,
    isize wp, float[:, ::1] cell_n, u8[::1] cell_ok, float[:, ::1] normals, u8[::1] ok,
) -> None:
    """Unit normals th x tv of every inner cell, oriented to the sensor (n · x <= 0), then
    each point's from its cell.

    ``t = g+ (x+ - x) + g- (x - x-)`` per direction (central differences when both
    neighbours pass the gate, one-sided otherwise). ok needs a horizontal and a vertical
    neighbour and tangents that are not (nearly) parallel: ``|n|² > 1e-6 (th · tv)²``.
    Cells are visited in image order (the scan's own order is column-major: visiting points
    in it measured 2x slower, a cache line per neighbour).

    Args:
        xs: (3, total) float32 points (see :func:`moved_points`). direct: (4, length) uint8.
        back: (N,) intp each point's cell in the inner range (0-based from ``start``).
        cell_n: (length, 3) float32 scratch. cell_ok: (length,) uint8 scratch.
        normals: (N, 3) float32 output, zeros where not ok. ok: (N,) uint8 output.
    """
    cdef isize p, q, k, c, length = cell_ok.shape[0]
    cdef float th0, th1, th2, tv0, tv1, tv2, n0, n1, n2, x0, x1, x2
    cdef float m0, m1, m2, m3, nn, td, dot, inv
    cdef bint good
    with nogil:
        for q in range(length):
            k = start + q
            if not ((direct[0, q] | direct[1, q]) & (direct[2, q] | direct[3, q])):
                # No horizontal or no vertical neighbour (e.g. no return): not ok.
                cell_n[q, 0] = 0.0
                cell_n[q, 1] = 0.0
                cell_n[q, 2] = 0.0
                cell_ok[q] = 0
                continue
            m0 = <float>direct[0, q]
            m1 = <float>direct[1, q]
            m2 = <float>direct[2, q]
            m3 = <float>direct[3, q]
            x0 = xs[0, k]
            x1 = xs[1, k]
            x2 = xs[2, k]
            th0 = (xs[0, k + 1] - x0) * m0 + (x0 - xs[0, k - 1]) * m1
            th1 = (xs[1, k + 1] - x1) * m0 + (x1 - xs[1, k - 1]) * m1
            th2 = (xs[2, k + 1] - x2) * m0 + (x2 - xs[2, k - 1]) * m1
            tv0 = (xs[0, k + wp] - x0) * m2 + (x0 - xs[0, k - wp]) * m3
            tv1 = (xs[1, k + wp] - x1) * m2 + (x1 - xs[1, k - wp]) * m3
            tv2 = (xs[2, k + wp] - x2) * m2 + (x2 - xs[2, k - wp]) * m3
            n0 = th1 * tv2 - th2 * tv1
            n1 = th2 * tv0 - th0 * tv2
            n2 = th0 * tv1 - th1 * tv0
            nn = n0 * n0 + n1 * n1 + n2 * n2
            td = th0 * tv0 + th1 * tv1 + th2 * tv2
            td = td * td
            td = td * <float>1e-6
            good = nn > td
            inv = nn + <float>(not good)
            inv = sqrtf(inv)
            inv = <float>good / inv
            dot = n0 * x0 + n1 * x1 + n2 * x2
            inv = copysignf(inv, -dot)
            cell_n[q, 0] = n0 * inv
            cell_n[q, 1] = n1 * inv
            cell_n[q, 2] = n2 * inv
            cell_ok[q] = good
        for p in range(back.shape[0]):
            q = back[p]
            for c in range(3):
                normals[p, c] = cell_n[q, c]
            ok[p] = cell_ok[q]
