# cython: language_level=3
"""Per-point preparation of a scan in one pass: range, scaled intensity, validity, beam.

Every float32 operation is the numpy one in the same order (no fused multiply-add), so the
outputs are the same bits as ``app.pipeline.geometry.ranges`` / ``beam_directions`` and the
masks the segmenter used to build with numpy (tests compare them).
"""

from libc.math cimport NAN, acosf, fabsf, isfinite, sqrtf

ctypedef unsigned char u8
ctypedef Py_ssize_t isize


def prepare_points(
    const float[:, :] xyz, const float[:] intensity, float scale, float min_range,
    float max_range, float[::1] rng, float[::1] inten, u8[::1] finite, u8[::1] valid,
    float[:, ::1] beams,
) -> None:
    """One pass over the points of a scan.

    Args:
        xyz: (N, 3) float32 metres, any strides (a column view of decoded KITTI rows).
        intensity: (N,) float32 as received, any stride. scale: factor to the profile's units.
        min_range, max_range: the profile's usable range, metres (compared in float32).
        rng: (N,) float32 output, ``sqrt((x² + y²) + z²)``.
        inten: (N,) float32 output, ``intensity * scale``; NaN where not ``finite``.
        finite: (N,) uint8 output, range and scaled intensity finite.
        valid: (N,) uint8 output, finite, ``min_range <= R <= max_range`` and intensity >= 0.
        beams: (N, 3) float32 output, ``xyz / R`` for valid points with R > 0, else 0.
    """
    cdef isize n = xyz.shape[0], p
    cdef float x, y, z, r, i
    cdef bint fin, ok
    with nogil:
        for p in range(n):
            x = xyz[p, 0]
            y = xyz[p, 1]
            z = xyz[p, 2]
            r = sqrtf((x * x + y * y) + z * z)
            i = intensity[p] * scale
            rng[p] = r
            fin = isfinite(r) and isfinite(i)
            inten[p] = i if fin else <float>NAN
            ok = fin and r >= min_range and r <= max_range and i >= <float>0.0
            finite[p] = fin
            valid[p] = ok
            if ok and r > <float>0.0:
                beams[p, 0] = x / r
                beams[p, 1] = y / r
                beams[p, 2] = z / r
            else:
                beams[p, 0] = 0.0
                beams[p, 1] = 0.0
                beams[p, 2] = 0.0


def incidence_alpha(
    const float[:, ::1] normals, const float[:, ::1] beams, const isize[::1] idx,
    float[::1] out,
) -> None:
    """Geometric angle of incidence ``acos(min(|n · l|, 1))`` of the points ``idx``.

    The same bits as ``GeometricAlpha.predict(normals[idx], beams[idx])``: the dot product
    summed in einsum's order, NaN kept by the clip (like np.minimum), and glibc's acosf, which
    equals numpy's float32 arccos on [0, 1] (checked on 2,000,001 evenly spaced values).

    Args:
        normals, beams: (N, 3) float32 unit vectors. idx: (M,) intp points.
        out: (M,) float32 output, radians in [0, π/2] (NaN where an input is NaN).
    """
    cdef isize m = idx.shape[0], i, p
    cdef float c
    with nogil:
        for i in range(m):
            p = idx[i]
            c = (normals[p, 0] * beams[p, 0] + normals[p, 1] * beams[p, 1]) \
                + normals[p, 2] * beams[p, 2]
            c = fabsf(c)
            if c > <float>1.0:  # NaN fails the test and stays NaN, as with np.minimum
                c = 1.0
            out[i] = acosf(c)


def box_members(
    const float[:, :] xyz, const float[::1] rng, float far, float x0, float x1, float y0,
    float y1, float z0, float z1, isize[::1] out,
) -> int:
    """Indices of the points with ``0 < R <= far`` inside the closed box [x0, x1] x [y0, y1]
    x [z0, z1] (metres, compared in float32 like numpy's array-vs-scalar comparisons),
    ascending, written into ``out`` ((N,) intp); returns their count. NaN coordinates are
    never inside."""
    cdef isize n = xyz.shape[0], p, m = 0
    cdef float r, x, y, z
    with nogil:
        for p in range(n):
            r = rng[p]
            if not (r > 0 and r <= far):
                continue
            x = xyz[p, 0]
            y = xyz[p, 1]
            z = xyz[p, 2]
            if x >= x0 and x <= x1 and y >= y0 and y <= y1 and z >= z0 and z <= z1:
                out[m] = p
                m += 1
    return m
