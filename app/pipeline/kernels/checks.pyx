# cython: language_level=3
"""The routing's structure checks in compiled passes.

* ``row_elevation_medians``: the per-row statistics behind ``geometry.grid_is_plausible`` (is
  the point order a range image?) and the rows' elevations: 0.43 ms against 0.83 ms of small
  numpy passes and sorts per OS1-64 scan; the same statistics up to the last bit of an asin
  (tests compare them with the numpy form).
* ``count_returns``: the points with a return, 0.5 ms against 1.1 ms of column-wise numpy
  passes per OS1-64 scan.
* ``sweep_coherence``: do the columns of a claimed range image sweep one turn of azimuth
  (``geometry.columns_sweep_one_turn``)? 0.04 ms on the check's ~8k sampled points, against
  0.21 ms of numpy passes on a quarter of them.
"""

from libc.math cimport NAN, asin, fabs, isfinite, sqrt
from libc.stdlib cimport free, malloc

ctypedef Py_ssize_t isize


cdef void _sort(double* v, isize n) noexcept nogil:
    """Shell sort (Ciura's gaps) in place: rows hold ~128 values, and an inlined sort is
    several times faster than qsort's comparator calls at that size."""
    cdef isize gaps[8]
    gaps[:] = [701, 301, 132, 57, 23, 10, 4, 1]
    cdef isize gi, gap, i, j
    cdef double t
    for gi in range(8):
        gap = gaps[gi]
        for i in range(gap, n):
            t = v[i]
            j = i
            while j >= gap and v[j - gap] > t:
                v[j] = v[j - gap]
                j -= gap
            v[j] = t


cdef inline double _median_sorted(double* v, isize c) noexcept nogil:
    return 0.5 * (v[(c - 1) // 2] + v[c // 2])


def row_elevation_medians(
    const float[:, :] xyz, const isize[:, ::1] idx, double[::1] med, double[::1] spread,
    long long[::1] counts, double min_range=0.0, isize stop_below=0,
) -> isize:
    """Per image row: the median elevation of its sampled returns and their median absolute
    deviation from it.

    Elevation ``asin(clip(z / R, -1, 1))`` in float64 of the points ``idx[r, :]`` with a
    finite ``R > min_range``; medians of c values are the mean of the sorted values
    (c - 1) // 2 and c // 2 (numpy's).

    With ``stop_below > 0`` the rows are measured top down only while the medians of the rows
    with at least ``stop_below`` returns decrease strictly: at the first that does not, the
    order is no range image (``grid_is_plausible``) and the rest is skipped. A wrong order
    breaks it within a few rows, so a rejected candidate grid costs a few rows, not all.

    Args:
        xyz: (N, 3) float32 metres, any strides. idx: (H, S) intp sampled points per row.
        med, spread: (H,) float64 outputs, radians (NaN for a row without returns).
        counts: (H,) int64 output, returns per row.
        min_range: returns at most this far (metres) are left out.
        stop_below: see above (0: every row).
    Returns:
        The rows measured: H, or fewer when stopped (the outputs past them are unset).
    """
    cdef isize h = idx.shape[0], s = idx.shape[1], r, j, p, c
    cdef double x, y, z, rr, e, m
    cdef double last = 1e300
    cdef isize measured = h
    cdef double* buf = <double*>malloc(2 * s * sizeof(double) + 16)
    cdef double* dev = buf + s
    if buf == NULL:
        raise MemoryError()
    try:
        with nogil:
            for r in range(h):
                c = 0
                for j in range(s):
                    p = idx[r, j]
                    x = xyz[p, 0]
                    y = xyz[p, 1]
                    z = xyz[p, 2]
                    rr = sqrt((x * x + y * y) + z * z)
                    if isfinite(rr) and rr > 0 and rr > min_range:
                        e = z / rr
                        if e > 1.0:
                            e = 1.0
                        elif e < -1.0:
                            e = -1.0
                        buf[c] = asin(e)
                        c += 1
                counts[r] = c
                if c == 0:
                    med[r] = NAN
                    spread[r] = NAN
                    continue
                _sort(buf, c)
                m = _median_sorted(buf, c)
                for j in range(c):
                    dev[j] = fabs(buf[j] - m)
                _sort(dev, c)
                med[r] = m
                spread[r] = _median_sorted(dev, c)
                if stop_below > 0 and c >= stop_below:
                    if not m < last:
                        measured = r + 1
                        break
                    last = m
    finally:
        free(buf)
    return measured


def count_returns(const float[:, :] xyz) -> isize:
    """Points with a return: every coordinate finite and one not zero, i.e. exactly those with
    a finite range > 0 (float32 squares neither overflow nor underflow in float64).

    Args:
        xyz: (N, 3) float32 metres, any strides.
    """
    cdef isize n = xyz.shape[0], i, c = 0
    cdef float x, y, z
    with nogil:
        for i in range(n):
            x = xyz[i, 0]
            y = xyz[i, 1]
            z = xyz[i, 2]
            if isfinite(x) and isfinite(y) and isfinite(z) and (x != 0 or y != 0 or z != 0):
                c += 1
    return c


def sweep_coherence(
    const float[:, :] xyz, const isize[:, ::1] idx, const double[::1] cos_c,
    const double[::1] sin_c, double min_range,
) -> tuple[float, int]:
    """How coherently the sampled returns' horizontal directions turn with their columns.

    With ``u`` the unit horizontal direction ``(x + iy) / sqrt(x² + y²)`` of each point
    ``idx[r, j]`` whose horizontal distance is finite and > ``min_range``, and
    ``φ_j = 2π c_j / cols`` its column's share of one turn (``cos_c``, ``sin_c`` (S,)):
    ``max(|Σ u e^{iφ}|, |Σ u e^{-iφ}|) / n``. Near 1 when the azimuth sweeps one turn over
    the columns in either direction (whatever the start and small per-beam offsets), near 0
    when the columns are out of order.

    Args:
        xyz: (N, 3) float32 metres, any strides. idx: (R, S) intp sampled points.
        cos_c, sin_c: (S,) float64 of the sampled columns' angles. min_range: metres.
    Returns:
        (coherence, n): NaN and 0 when no sampled point is usable.
    """
    cdef isize h = idx.shape[0], s = idx.shape[1], r, j, p, n = 0
    cdef double x, y, m, ux, uy, c, sn, a_re = 0, a_im = 0, b_re = 0, b_im = 0
    if cos_c.shape[0] != s or sin_c.shape[0] != s:
        raise ValueError("cos_c and sin_c need one value per sampled column")
    with nogil:
        for r in range(h):
            for j in range(s):
                p = idx[r, j]
                x = xyz[p, 0]
                y = xyz[p, 1]
                # float32 squares neither overflow nor underflow in float64
                m = sqrt(x * x + y * y)
                if isfinite(m) and m > min_range:
                    m = 1.0 / m
                    ux = x * m
                    uy = y * m
                    # u e^{iφ} and u e^{-iφ}
                    c = cos_c[j]
                    sn = sin_c[j]
                    a_re += ux * c - uy * sn
                    a_im += ux * sn + uy * c
                    b_re += ux * c + uy * sn
                    b_im += uy * c - ux * sn
                    n += 1
    if n == 0:
        return NAN, 0
    return max(sqrt(a_re * a_re + a_im * a_im), sqrt(b_re * b_re + b_im * b_im)) / n, n
