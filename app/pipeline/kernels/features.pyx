# cython: language_level=3
"""Per-cell loops of the fused classifier's features and smoothing (app.pipeline.features,
app.pipeline.fused) in one pass each.

Layout (see ``app.pipeline.features.neighbourhoods._ImageLayout``): a padded range image flattened into 1-D
cells (``wp`` cells per padded row); the neighbour (dr, dc) of cell k is cell
``k + dr * wp + dc``. ``rc`` (total,) is each cell's range (0 for an empty or padding-row
cell); a neighbour passes the depth gate of cell k when ``rc[k] * lo_f < rc_nb < rc[k] * hi_f``.
Rows: the inner cells holding a valid point; ``rid`` (total,) the row of every cell (``m``, the
number of rows, for none; a wrapped padding cell holds the row of the inner cell it repeats).

Every float32 operation is the one the numpy reference does, in the same order (the build
switches off fused multiply-add), including numpy's NaN rules for minimum/maximum, so the
results are the same bits: tests/pipeline/test_features_kernels.py compares them.
Transcendentals (log) stay in numpy, whose SIMD code may differ from libm by an ulp.
"""

from libc.math cimport INFINITY, fabsf, sqrtf

ctypedef unsigned char u8
ctypedef unsigned int u32
ctypedef Py_ssize_t isize


cdef inline float _max0(float v) noexcept nogil:
    # np.maximum(v, 0): NaN propagates.
    return <float>0.0 if v < <float>0.0 else v


cdef inline float _min(float v, float b) noexcept nogil:
    # np.minimum(v, b) for a non-NaN b: NaN propagates.
    return b if v > b else v


cdef inline float _max(float v, float b) noexcept nogil:
    # np.maximum(v, b) for a non-NaN b: NaN propagates.
    return b if v < b else v


# ---------------------------------------------------------------------------- neighbourhoods
def point_ranges(const float[::1] rng, const u8[::1] valid, float[::1] r_ext) -> None:
    """r_ext[p] = rng[p] where valid and > 0, else 0 (NaN and inf * 0 included); r_ext[N] = 0.

    Args:
        rng: (N,) float32 metres. valid: (N,) bool as uint8. r_ext: (N + 1,) float32 output.
    """
    cdef isize n = rng.shape[0], p
    cdef float v
    with nogil:
        for p in range(n):
            v = rng[p] * <float>valid[p]
            # np.fmax(v, 0): NaN gives 0
            r_ext[p] = v if v > <float>0.0 else <float>0.0
        r_ext[n] = 0.0


def primary_cells(
    const isize[:, ::1] members, const float[::1] r_ext, isize[::1] cells, float[::1] rc
) -> None:
    """Each cell's primary point, its first member with a return (else its last member),
    and that point's range.

    Args:
        members: (S, total) intp member points of every cell (N = none).
        r_ext: (N + 1,) float32 ranges (0 = no return; see :func:`point_ranges`).
        cells: (total,) intp output. rc: (total,) float32 output.
    """
    cdef isize s = members.shape[0], total = members.shape[1], k, j, c
    with nogil:
        for k in range(total):
            c = members[0, k]
            for j in range(1, s):
                if r_ext[c] <= <float>0.0:
                    c = members[j, k]
            cells[k] = c
            rc[k] = r_ext[c]


def row_maps(
    const isize[::1] inner, const float[::1] rc, const isize[::1] pad, const isize[::1] canon,
    isize[::1] rows, isize[::1] rid,
) -> isize:
    """Rows (inner cells with a range > 0, in cell order) and the row of every cell.

    Args:
        inner: (I,) intp inner cells, ascending. rc: (total,) float32 metres.
        pad, canon: (P,) intp wrapped padding cells and (total,) intp the inner cell each
            cell stands for.
        rows: (I,) intp output, the first m entries filled. rid: (total,) intp output
            (m where no row; a padding cell gets the row of its inner cell).
    Returns:
        m, the number of rows.
    """
    cdef isize m = 0, i, k, total = rc.shape[0]
    with nogil:
        for i in range(inner.shape[0]):
            k = inner[i]
            if rc[k] > <float>0.0:
                rows[m] = k
                m += 1
        for k in range(total):
            rid[k] = m
        for i in range(m):
            rid[rows[i]] = i
        for i in range(pad.shape[0]):
            rid[pad[i]] = rid[canon[pad[i]]]
    return m


def gates(
    const float[::1] rc, float lo_f, float hi_f, const isize[::1] offs, const isize[::1] start,
    const isize[::1] stop, u8[:, ::1] g,
) -> None:
    """g[i, k] = 1 where cell k + offs[i] passes the depth gate of cell k, for k in
    [start[i], stop[i]) (0 elsewhere).

    Args:
        rc: (total,) float32 metres. lo_f, hi_f: float32 gate factors (1 -+ jump).
        offs, start, stop: (G,) intp offsets and their cell ranges. g: (G, total) uint8 output.
    """
    cdef isize i, k, o, total = rc.shape[0]
    cdef float nb, r
    with nogil:
        for i in range(offs.shape[0]):
            o = offs[i]
            for k in range(start[i]):
                g[i, k] = 0
            for k in range(stop[i], total):
                g[i, k] = 0
            for k in range(start[i], stop[i]):
                nb = rc[k + o]
                r = rc[k]
                g[i, k] = (nb > r * lo_f) & (nb < r * hi_f)


def to_cells(const float[:, :] per_row, const isize[::1] rid, float[:, ::1] out) -> None:
    """out[c, k] = per_row[c, rid[k]] (0 where rid[k] is no row).

    Args:
        per_row: (C, m) float32, any strides. rid: (total,) intp rows (m = none).
        out: (C, total) float32 output.
    """
    cdef isize nc = per_row.shape[0], m = per_row.shape[1], total = rid.shape[0], c, k, r
    with nogil:
        for k in range(total):
            r = rid[k]
            if r < m:
                for c in range(nc):
                    out[c, k] = per_row[c, r]
            else:
                for c in range(nc):
                    out[c, k] = 0.0


def window_sums(
    const float[:, ::1] ch, const u8[:, ::1] g, const isize[::1] offs, int n_h,
    isize h0, isize h1, isize v0, isize v1, float cw, float[:, ::1] hs, float[:, ::1] out,
) -> None:
    """Depth-gated separable window sums of (C, total) cell channels.

    ``hs = ch * cw``, then for k in [h0, h1) ``hs[k] += ch[k + o] * g[o][k]`` for the first
    ``n_h`` (horizontal) offsets in order; ``out = hs``, then for k in [v0, v1)
    ``out[k] += hs[k + o] * g[o][k]`` for the other (vertical) offsets in order.

    Args:
        ch: (C, total) float32 channels. g: (G, total) uint8 gates (see :func:`gates`).
        offs: (G,) intp offsets, horizontal first. n_h: how many are horizontal.
        h0, h1, v0, v1: cell ranges of the two passes. cw: float32 centre weight.
        hs: (C, total) float32 scratch (may be ``out`` when there is no vertical offset).
        out: (C, total) float32 output.
    """
    cdef isize nc = ch.shape[0], total = ch.shape[1], ng = offs.shape[0], c, k, i, o
    cdef const float* src
    cdef float* dst
    cdef float* res
    cdef const u8* gi
    with nogil:
        for c in range(nc):
            src = &ch[c, 0]
            dst = &hs[c, 0]
            for k in range(total):
                dst[k] = src[k] * cw
            for i in range(n_h):
                o = offs[i]
                gi = &g[i, 0]
                for k in range(h0, h1):
                    dst[k] = dst[k] + src[k + o] * <float>gi[k]
            if ng == n_h:
                continue
            res = &out[c, 0]
            for k in range(total):
                res[k] = dst[k]
            for i in range(n_h, ng):
                o = offs[i]
                gi = &g[i, 0]
                for k in range(v0, v1):
                    res[k] = res[k] + dst[k + o] * <float>gi[k]


def argmax_labels(
    const float[:, :] scores, const isize[::1] rows, const u32[::1] ids, u32[::1] out
) -> None:
    """out[i] = ids[argmax_c scores[c, rows[i]]] (the first on ties; a NaN wins from where
    it appears, like the numpy maximum chain of ``fused._argmax_rows``' reference).

    Args:
        scores: (K, X) float32, any strides. rows: (M,) intp columns. ids: (K,) uint32.
        out: (M,) uint32 output.
    """
    cdef isize nk = scores.shape[0], i, c, k, best
    cdef float top, v
    with nogil:
        for i in range(rows.shape[0]):
            k = rows[i]
            top = scores[0, k]
            best = 0
            for c in range(1, nk):
                v = scores[c, k]
                if v > top:
                    top = v
                    best = c
                elif v != v:
                    top = v
            out[i] = ids[best]


def labels_to_points(
    const u32[::1] row_lab, const isize[::1] rid, const isize[::1] cell_of,
    const float[::1] r_ext, const float[::1] rc, float jump, bint edges, u32[::1] out,
) -> None:
    """Per-point labels from per-row labels (see ``ImageNeighbourhood.labels_to_points``).

    A cell's label is its row's (0 without a row). Every point with a return takes its cell's
    label; with ``edges``, a point whose range fails its cell's gate (``|R - R_c| >= jump
    R_c``) takes the label of whichever of its cell and the two beside it has the closest
    range (empty cells never; the first on ties, the cell itself when all are empty).

    Args:
        row_lab: (m,) uint32 row labels. rid: (total,) intp row of every cell (m = none).
        cell_of: (N,) intp each point's inner cell (-1 for none). r_ext: (N + 1,) float32
            ranges (0 = no return). rc: (total,) float32 cell ranges. jump: float32 relative
            gate. out: (N,) uint32 output.
    """
    cdef isize n = cell_of.shape[0], m = row_lab.shape[0], p, q, j, best
    cdef float r, dc, d, dbest, rn
    with nogil:
        for p in range(n):
            q = cell_of[p]
            r = r_ext[p]
            if q < 0 or not (r > <float>0.0):
                out[p] = 0
                continue
            best = q
            dc = rc[q]
            if edges and fabsf(r - dc) >= jump * dc:
                # candidates in the order: the cell, the one before, the one after
                dbest = fabsf(r - dc) if dc > <float>0.0 else INFINITY
                for j in range(q - 1, q + 2, 2):
                    rn = rc[j]
                    d = fabsf(r - rn) if rn > <float>0.0 else INFINITY
                    if d < dbest:
                        dbest = d
                        best = j
            j = rid[best]
            out[p] = row_lab[j] if j < m else 0


# ---------------------------------------------------------------------------- projection
def valid_points(
    const float[:, :] xyz, const float[::1] r_ext, isize[::1] use, float[:, ::1] p,
    float[::1] sin_el,
) -> isize:
    """The points with a return, their coordinates and the sine of their elevation.

    use[u] = the u-th point p with r_ext[p] > 0; p[:, u] its x, y, z (m);
    sin_el[u] = ``clip(z / R, -1, 1)`` (NaN propagates, like np.clip).

    Args:
        xyz: (N, 3) float32 metres, any strides. r_ext: (N + 1,) float32 ranges (0 = none).
        use: (N,) intp output. p: (3, N) float32 output. sin_el: (N,) float32 output.
    Returns:
        U, the number of points written.
    """
    cdef isize n = xyz.shape[0], q, u = 0
    cdef float r, z
    with nogil:
        for q in range(n):
            r = r_ext[q]
            if r > <float>0.0:
                z = xyz[q, 2]
                use[u] = q
                p[0, u] = xyz[q, 0]
                p[1, u] = xyz[q, 1]
                p[2, u] = z
                sin_el[u] = _min(_max(z / r, <float>-1.0), <float>1.0)
                u += 1
    return u


def project_cells(
    const isize[::1] use, const float[::1] elev, const float[::1] bounds,
    const float[::1] az, float shift, float scale, isize wr, isize pr, isize pc,
    const isize[::1] pad, const isize[::1] canon, const float[::1] r_ext,
    isize[::1] cell_of, isize[::1] cells, float[::1] rc,
) -> None:
    """Cells of a projected scan: beam row from the elevation, azimuth bin, primary points.

    Row ``nb - searchsorted(bounds, elev)`` (nb = len(bounds); numpy's order: NaN after
    everything), column ``int((az + shift) * scale) mod wr``, cell ``(row + pr) * wp + pc +
    column``; the last point of a cell is its primary; wrapped padding cells repeat their
    inner cell; ``rc`` the primaries' ranges.

    Args:
        use: (U,) intp point of each projected entry. elev: (U,) float32 degrees.
        bounds: (B,) float32 ascending beam boundaries (degrees). az: (U,) float32 radians.
        shift: float32 radians. scale: float32 bins per radian. wr, pr, pc: azimuth bins,
            padding rows, padding columns. pad, canon: see ``_padding_maps``.
        r_ext: (N + 1,) float32 ranges. cell_of: (N,) intp output (-1 for points not in
        ``use``). cells: (total,) intp output (N = empty). rc: (total,) float32 output.
    """
    cdef isize n = cell_of.shape[0], u, q, lo, hi, mid, nb = bounds.shape[0], col, cell
    cdef isize wp = wr + 2 * pc, total = cells.shape[0]
    cdef float e
    with nogil:
        for q in range(n):
            cell_of[q] = -1
        for q in range(total):
            cells[q] = n
        for u in range(use.shape[0]):
            e = elev[u]
            if e != e:
                lo = nb
            else:
                # first index whose bound is >= e (searchsorted side="left")
                lo = 0
                hi = nb
                while lo < hi:
                    mid = (lo + hi) >> 1
                    if bounds[mid] < e:
                        lo = mid + 1
                    else:
                        hi = mid
            col = <isize>((az[u] + shift) * scale) % wr
            if col < 0:
                col = col + wr
            cell = (nb - lo + pr) * wp + pc + col
            q = use[u]
            cell_of[q] = cell
            cells[cell] = q
        for q in range(pad.shape[0]):
            cells[pad[q]] = cells[canon[pad[q]]]
        for q in range(total):
            rc[q] = r_ext[cells[q]]


# ---------------------------------------------------------------------------- features
def point_block(
    const isize[::1] pts, const float[:, :] xyz, const float[::1] rng,
    const float[::1] inten, const float[:, :] nrm, const float[:, :] bm, const u8[::1] nok,
    float near, float cos_min, float[:, ::1] prim, float[:, ::1] mat, const isize[::1] cols,
) -> None:
    """Gathers and point-wise features of the rows.

    prim rows (each (M,) float32): 0 x, 1 y, 2 z (m), 3 R (m), 4 ``1 + max(I, 0) R²``
    (ln gives log_irr), 5 the cosine whose ln log_rho subtracts (1 where ρ̂ is undefined),
    6 normal ok (0/1). Written to columns ``cols`` of ``mat`` (-1 = not wanted): 0
    cos_incidence ``min(|n·l|, 1)`` (0 without normal), 1 rho_defined ``(R > near) * ok``, 2
    normal_z ``|n_z| * ok``, 3 normal_ok, 4 sqrt_range ``sqrt(R)``.

    Args:
        pts: (M,) intp point of each row. xyz, nrm, bm: (N, 3) float32 points (m), normals,
            beams, any strides. rng, inten: (N,) float32 metres, reference counts.
        nok: (N,) uint8 normal ok. near: float32 metres. cos_min: float32 cos of the α cap.
        prim: (7, M) float32 output. mat: (M, F) float32 output (row-major). cols: (5,) intp.
    """
    cdef isize m = pts.shape[0], i, p
    cdef isize c_cos = cols[0], c_rho = cols[1], c_nz = cols[2], c_ok = cols[3], c_sr = cols[4]
    cdef float r, ok, ca, v, rho
    with nogil:
        for i in range(m):
            p = pts[i]
            r = rng[p]
            ok = <float>nok[p]
            prim[0, i] = xyz[p, 0]
            prim[1, i] = xyz[p, 1]
            prim[2, i] = xyz[p, 2]
            prim[3, i] = r
            v = _max0(inten[p])
            v = v * r
            v = v * r
            prim[4, i] = v + <float>1.0
            ca = nrm[p, 0] * bm[p, 0]
            ca = ca + nrm[p, 1] * bm[p, 1]
            ca = ca + nrm[p, 2] * bm[p, 2]
            ca = _min(fabsf(ca), <float>1.0) * ok
            rho = <float>(r > near) * ok
            v = _max(ca, cos_min) - <float>1.0
            prim[5, i] = v * rho + <float>1.0
            prim[6, i] = ok
            if c_cos >= 0:
                mat[i, c_cos] = ca
            if c_rho >= 0:
                mat[i, c_rho] = rho
            if c_nz >= 0:
                mat[i, c_nz] = fabsf(nrm[p, 2]) * ok
            if c_ok >= 0:
                mat[i, c_ok] = ok
            if c_sr >= 0:
                mat[i, c_sr] = sqrtf(r)


def log_columns(const float[:, ::1] prim, float[:, ::1] mat, isize c_li, isize c_lr) -> None:
    """mat[:, c_li] = log_irr = prim[4]; mat[:, c_lr] = log_rho = prim[4] - prim[5] (after
    numpy replaced prim rows 4 and 5 by their logarithms; -1 = column not wanted).

    Args:
        prim: (7, M) float32 (see :func:`point_block`). mat: (M, F) float32 output.
    """
    cdef isize m = prim.shape[1], i
    with nogil:
        for i in range(m):
            if c_li >= 0:
                mat[i, c_li] = prim[4, i]
            if c_lr >= 0:
                mat[i, c_lr] = prim[4, i] - prim[5, i]


cdef inline isize _cell(float v, float ext, float inv, isize side) noexcept nogil:
    # ((v + extent) * inv).astype(intp), clipped to [0, side - 1]
    cdef isize i = <isize>((v + ext) * inv)
    if i < 0:
        return 0
    return side - 1 if i > side - 1 else i


def ground_cells(
    const float[::1] px, const float[::1] py, const float[::1] z, float ext,
    float inv_f, isize side_f, float inv_c, isize side_c, isize ratio,
    float[::1] lo_f, float[::1] hi_f, float[::1] lo_c, float[::1] hi_c, float[::1] min3,
    isize[::1] coarse_of, isize[::1] kf, isize[::1] kc,
) -> None:
    """Lowest / highest z of the fine and coarse xy grid cells, and each row's cells.

    A point's cell: ``((x + ext) * inv)`` truncated and clipped per axis, flat ``ix * side +
    iy``; coarse cells are the fine ones divided by ``ratio`` when ``ratio > 0``, else
    computed with ``inv_c``.

    Args:
        px, py, z: (M,) float32 metres. ext: float32 grid half extent (m). inv_f, inv_c:
            float32 1 / cell size (1/m). side_f, side_c: cells per side.
        lo_f, hi_f: (side_f²,) float32 outputs; lo_c, hi_c, min3: (side_c²,) float32 outputs
            (lowest, highest z per cell, +inf / -inf when empty; the 3 x 3 minimum of lo_c).
        coarse_of: (side_f,) intp scratch (fine -> coarse index, a table: no integer
            division per point). kf, kc: (M,) intp outputs, each row's fine and coarse cell.
    """
    cdef isize m = px.shape[0], i, ix, iy, f, c, a, b, aa, bb
    cdef float zz, lo
    with nogil:
        for i in range(side_f * side_f):
            lo_f[i] = INFINITY
            hi_f[i] = -INFINITY
        for i in range(side_c * side_c):
            lo_c[i] = INFINITY
            hi_c[i] = -INFINITY
        if ratio > 0:
            for i in range(side_f):
                coarse_of[i] = i // ratio
        for i in range(m):
            zz = z[i]
            ix = _cell(px[i], ext, inv_f, side_f)
            iy = _cell(py[i], ext, inv_f, side_f)
            f = ix * side_f + iy
            lo_f[f] = _min(lo_f[f], zz)
            hi_f[f] = _max(hi_f[f], zz)
            if ratio > 0:
                c = coarse_of[ix] * side_c + coarse_of[iy]
            else:
                c = _cell(px[i], ext, inv_c, side_c) * side_c + _cell(py[i], ext, inv_c, side_c)
            lo_c[c] = _min(lo_c[c], zz)
            hi_c[c] = _max(hi_c[c], zz)
            kf[i] = f
            kc[i] = c
        for a in range(side_c):
            for b in range(side_c):
                lo = INFINITY
                for aa in range(max(a - 1, 0), min(a + 2, side_c)):
                    for bb in range(max(b - 1, 0), min(b + 2, side_c)):
                        lo = _min(lo, lo_c[aa * side_c + bb])
                min3[a * side_c + b] = lo


def ground_features(
    const float[::1] z, const isize[::1] kf, const isize[::1] kc, const float[::1] lo_f,
    const float[::1] hi_f, const float[::1] hi_c, const float[::1] min3, float g0,
    float[:, ::1] mat, const isize[::1] cols,
) -> None:
    """Height features of the rows from :func:`ground_cells`' grids.

    Columns ``cols`` of ``mat`` (-1 = not wanted): 0 height_fine ``sqrt(z - lo_f)``, 1
    height_coarse ``sqrt(z - min of the 3 x 3 coarse lo around)``, 2 below_top_fine ``sqrt(hi_f
    - z)``, 3 below_top_coarse ``sqrt(hi_c - z)`` (each max'ed with 0 first), 4
    height_above_sensor_ground ``z - g0``.

    Args:
        z: (M,) float32 metres. kf, kc: (M,) intp cells. lo_f, hi_f, hi_c, min3: the grids
            (float32 metres). g0: float32 ground level (m). mat: (M, F) float32 output.
        cols: (5,) intp.
    """
    cdef isize m = z.shape[0], i
    cdef isize c_hf = cols[0], c_hc = cols[1], c_tf = cols[2], c_tc = cols[3], c_g = cols[4]
    cdef float zz
    with nogil:
        for i in range(m):
            zz = z[i]
            if c_hf >= 0:
                mat[i, c_hf] = sqrtf(_max0(zz - lo_f[kf[i]]))
            if c_hc >= 0:
                mat[i, c_hc] = sqrtf(_max0(zz - min3[kc[i]]))
            if c_tf >= 0:
                mat[i, c_tf] = sqrtf(_max0(hi_f[kf[i]] - zz))
            if c_tc >= 0:
                mat[i, c_tc] = sqrtf(_max0(hi_c[kc[i]] - zz))
            if c_g >= 0:
                mat[i, c_g] = zz - g0


def default_channels(
    const float[::1] log_irr, const float[::1] z, const isize[::1] rid, float[:, ::1] out
) -> None:
    """The window channels 1, log_irr, log_irr², z, z² of every cell (0 without a row).

    Args:
        log_irr, z: (M,) float32 per row. rid: (total,) intp row of every cell (M = none).
        out: (5, total) float32 output.
    """
    cdef isize m = log_irr.shape[0], total = rid.shape[0], k, r
    cdef float l, h
    with nogil:
        for k in range(total):
            r = rid[k]
            if r < m:
                l = log_irr[r]
                h = z[r]
                out[0, k] = 1.0
                out[1, k] = l
                out[2, k] = l * l
                out[3, k] = h
                out[4, k] = h * h
            else:
                out[0, k] = 0.0
                out[1, k] = 0.0
                out[2, k] = 0.0
                out[3, k] = 0.0
                out[4, k] = 0.0


def window_stats(
    const float[:, ::1] s, const isize[::1] rows, float inv_size, float[::1] inv,
    float[:, ::1] mat, const isize[::1] cols,
) -> None:
    """Window statistics of the rows from the window sums of the channels 1, log_irr,
    log_irr², z, z² (rows 0-4 of ``s``).

    ``inv = 1 / max(count, 1)``; columns ``cols`` of ``mat`` (-1 = not wanted): 0
    win_intensity_mean, 1 win_intensity_std ``sqrt(max(E[l²] - E[l]², 0))``, 2 win_z_std
    ``sqrt(100 sqrt(max(E[z²] - E[z]², 0)))``, 3 win_fill ``count * inv_size``.

    Args:
        s: (C >= 5, total) float32 window sums. rows: (M,) intp cells of the rows.
        inv_size: float32 1 / window cells. inv: (M,) float32 output. mat: (M, F) float32
            output (row-major). cols: (4,) intp.
    """
    cdef isize i, k
    cdef isize c_m = cols[0], c_s = cols[1], c_z = cols[2], c_f = cols[3]
    cdef float cnt, iv, mi, mz, v
    with nogil:
        for i in range(rows.shape[0]):
            k = rows[i]
            cnt = s[0, k]
            iv = <float>1.0 / _max(cnt, <float>1.0)
            inv[i] = iv
            mi = s[1, k] * iv
            if c_m >= 0:
                mat[i, c_m] = mi
            if c_s >= 0:
                mat[i, c_s] = sqrtf(_max0(s[2, k] * iv - mi * mi))
            if c_z >= 0:
                mz = s[3, k] * iv
                v = sqrtf(_max0(s[4, k] * iv - mz * mz))
                mat[i, c_z] = sqrtf(v * <float>100.0)
            if c_f >= 0:
                mat[i, c_f] = cnt * inv_size
