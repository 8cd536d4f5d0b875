"""The neighbourhoods (windows) the fused features and the smoothing are computed on.

Every feature is defined the same way on organised and unorganised scans; only the
*neighbourhood* differs (:class:`Neighbourhood`):

* organised scans (range images): the destaggered range image, reduced to at most
  ``target_cols`` columns by keeping one point per group of ``stride`` adjacent columns (the
  *primary* point, the group's first with a return; 2048-column OS1 scans: 4 columns per
  cell, 0.7°), and a depth-gated window of ``(2 half_rows + 1) x (2 half_cols + 1)`` cells
  summed separably (along the beam, then across beams). A neighbour counts only if
  ``|R_nb - R_c| < max_range_jump * R_c`` (the vertical pass gates each row's horizontal sum
  by that row's centre), so a window does not mix a person with the tree behind it. No
  search: fixed offsets in a padded 1-D image, summed by compiled kernels. The other
  points of a cell (*secondary* points) take its label after classification, unless their
  range fails the cell's depth gate: then that of the cell beside it whose range is closest
  (:meth:`ImageNeighbourhood.rows_to_points`).
* unorganised scans (Velodyne), by default (``unorganised="projection"``): projected into a
  range image whose rows are the sensor's beams — its rings when the scan has them (a
  ``ring`` field, or rings recovered from the point order), else found from the elevation
  histogram (:func:`beam_rows`) — and whose columns are ``target_cols`` azimuth bins; then
  exactly the organised windows (:class:`ProjectedNeighbourhood`). ``unorganised="knn"``:
  every valid point is a cell, its window its ``knn`` nearest neighbours within ``radius_m``
  (open3d KD-tree) with the same depth gate (:class:`PointNeighbourhood`). Measured on the RELLIS
  VLP-32C scan (37k points): projection ~7 ms, k-nearest neighbours ~140 ms (the search);
  see ``app.fitting.build_store`` for their validation scores.

Training also featurises every other grouping of a scan (:func:`phases`: the other columns
of a cell as primaries, shifted azimuth bins), so every labelled point is a training row.
"""

from __future__ import annotations

import functools
from typing import Protocol

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.pipeline.features.catalogue import FeatureParams
from app.pipeline.geometry import grid_shifts, ring_ranks
from app.pipeline.kernels import as_u8
from app.pipeline.kernels import features as kern
from app.pipeline.scratch import scratch
from app.scan import Grid

F32 = npt.NDArray[np.float32]
Bool = npt.NDArray[np.bool_]
Index = npt.NDArray[np.intp]
Labels = npt.NDArray[np.uint32]


class Neighbourhood(Protocol):
    """Cells (image cells or points) of a scan and their depth-gated windows.

    ``cells`` (total,) holds the point index of each cell (``n_points`` = empty cell),
    ``inner`` the cells that are not padding (each point is represented at most once there),
    ``rc`` (total,) each cell's range (0 for an empty cell); ``row_maps`` gives the cells of the
    feature rows (inner cells holding a valid point) and the row of every cell;
    ``window_sums`` sums each cell's window (itself included) of (C, total) channels, zero
    outside the scan (``window_labels``: the largest channel of those sums at given cells);
    ``rows_to_points`` turns per-row labels into a label for every valid
    point (0 for the others).
    """

    n_points: int
    cells: Index
    inner: Index
    rc: F32
    window_size: int

    def row_maps(self) -> tuple[Index, Index]: ...
    def window_sums(
        self, channels: F32, centre_weight: float = 1.0, out: F32 | None = None
    ) -> F32: ...
    def window_labels(
        self, channels: F32, rows: Index, ids: Labels, centre_weight: float = 1.0
    ) -> Labels: ...
    def fill_padding(self, cells: np.ndarray) -> None: ...
    def rows_to_points(self, row_labels: Labels, row_of_cell: Index) -> Labels: ...


class _ImageLayout:
    """Index maps of a reduced, destaggered, padded range image flattened row by row.

    The reduced image has H rows and ``wr = W // stride`` columns; cell (r, c') stands for the
    destaggered columns ``c' * stride + phase ... c' * stride + phase + stride - 1`` (mod W) of
    row r (``phase`` != 0 only to augment training data: another grouping of the columns, as if
    the scan had started ``phase`` columns later). It is padded
    with ``pc`` wrapped columns on each side (a full 360° turn) and ``pr`` empty rows above and
    below: ``wp = wr + 2 pc`` cells per row, ``total = (H + 2 pr) * wp``. ``members`` (stride,
    total) gives the point index of each member of each cell (N = none); neighbour (dr, dc) of
    cell q is cell ``q + dr * wp + dc``.
    """

    def __init__(
        self, grid: Grid, shifts: tuple[int, ...], stride: int, pr: int, pc: int,
        phase: int = 0,
    ) -> None:
        h, w, n = grid.rows, grid.cols, grid.size
        wr = w // stride
        idx = grid.to_image(np.arange(n, dtype=np.intp))
        s = np.asarray(shifts, dtype=np.intp)
        members = np.full((stride, h + 2 * pr, wr + 2 * pc), n, dtype=np.intp)
        base = np.arange(-pc, wr + pc, dtype=np.intp) % wr * stride + phase
        for k in range(stride):
            # Destagger (see geometry.stagger_shifts): D[r, c] = X[r, (c + shift[r]) % W].
            cols = (base[None, :] + k + s[:, None]) % w
            members[k, pr : pr + h] = np.take_along_axis(idx, cols, axis=1)
        self.h, self.wr, self.pr, self.pc, self.stride = h, wr, pr, pc, stride
        self.wp = wr + 2 * pc
        self.total = (h + 2 * pr) * self.wp
        self.members = members.reshape(stride, self.total)
        self.members.setflags(write=False)
        self.inner, self.canon, self.pad = _padding_maps(h, wr, pr, pc)
        # Point -> its inner cell (every point is a member of exactly one).
        cell_of = np.full(n, -1, dtype=np.intp)
        for k in range(stride):
            cell_of[self.members[k, self.inner]] = self.inner
        self.cell_of = cell_of
        self.cell_of.setflags(write=False)



def phases(grid: Grid | None, params: FeatureParams) -> range:
    """The cell groupings a scan is featurised with for training: ``range(stride)`` column
    groupings of an image, ``range(PROJECTION_PHASES)`` bin offsets of a projected scan, a
    single one for k-nearest-neighbour windows."""
    if grid is not None:
        return range(column_stride(grid.cols, params.target_cols))
    return range(PROJECTION_PHASES if params.unorganised == "projection" else 1)


def column_stride(cols: int, target_cols: int) -> int:
    """Columns per cell: the largest divisor s of ``cols`` with ``cols / s >= target_cols``
    (1 if none): 2048 -> 4, 1024 -> 2, 512 -> 1 for the default 512 target."""
    best = 1
    for s in range(2, cols // max(target_cols, 1) + 1):
        if cols % s == 0:
            best = s
    return best


@functools.lru_cache(maxsize=32)
def _padding_maps(h: int, wr: int, pr: int, pc: int) -> tuple[Index, Index, Index]:
    """(inner, canon, pad) of a padded image of h x wr cells (see :class:`_ImageLayout`):
    the cells that are not padding, the inner cell every cell stands for (padding columns
    wrap around, padding rows stand for themselves) and the wrapped padding cells."""
    wp = wr + 2 * pc
    total = (h + 2 * pr) * wp
    mask = np.zeros((h + 2 * pr, wp), dtype=np.bool_)
    mask[pr : pr + h, pc : pc + wr] = True
    inner = np.flatnonzero(mask)
    rr, cc = np.divmod(np.arange(total, dtype=np.intp), wp)
    in_rows = (rr >= pr) & (rr < pr + h)
    canon = np.where(in_rows, rr * wp + pc + (cc - pc) % wr, np.arange(total))
    pad = np.flatnonzero(in_rows & ((cc < pc) | (cc >= pc + wr)))
    for a in (inner, canon, pad):
        a.setflags(write=False)
    return inner, canon, pad


@functools.lru_cache(maxsize=16)
def _image_layout(
    grid: Grid, shifts: tuple[int, ...], stride: int, pr: int, pc: int, phase: int = 0
) -> _ImageLayout:
    # Scans of one sensor share grid and stagger: the index maps are built once.
    return _ImageLayout(grid, shifts, stride, pr, pc, phase)


class ImageNeighbourhood:
    """Depth-gated windows of an organised scan (see the module docstring).

    Args:
        grid: the scan's layout. rng: (N,) float32 metres, 0 (or anything) where not valid.
        valid: (N,) bool usable returns. params: window sizes, target columns, depth gate.
        shifts: (H,) destagger column shifts (see :func:`grid_shifts`).
        phase: column grouping offset in [0, stride) (training-data augmentation; 0 serves).
    """

    def __init__(
        self, grid: Grid, rng: F32, valid: Bool, params: FeatureParams,
        shifts: npt.NDArray[np.int64], phase: int = 0,
    ) -> None:
        stride = column_stride(grid.cols, params.target_cols)
        if not 0 <= phase < stride:
            raise InvalidParameter(f"phase must be in [0, {stride}), got {phase}")
        self.lay = _image_layout(
            grid, tuple(int(v) for v in shifts), stride, params.half_rows,
            max(params.half_cols, 2), phase,
        )
        lay = self.lay
        self.n_points = grid.size
        # Primary point of a cell: its first member with a return (empty cells: N).
        r_ext = _point_ranges(rng, valid)
        cells = np.empty(lay.total, dtype=np.intp)
        rc = np.empty(lay.total, dtype=np.float32)
        kern.primary_cells(lay.members, r_ext, cells, rc)
        self._init_windows(params, r_ext, cells, rc)

    def _init_windows(self, params: FeatureParams, r_ext: F32, cells: Index, rc: F32) -> None:
        """Window parameters and per-scan state shared with :class:`ProjectedNeighbourhood`
        (r_ext (N + 1,) float32 point ranges, cells (total,) intp primaries, rc their ranges).
        """
        self.hr, self.hc = params.half_rows, params.half_cols
        self.window_size = params.window_cells
        self._r_ext = r_ext
        self.cells = cells
        self.inner = self.lay.inner
        self.rc = rc
        j = np.float32(params.max_range_jump)
        self._jump = j
        self._lo_f, self._hi_f = np.float32(1.0) - j, np.float32(1.0) + j
        self._gates: tuple[Index, npt.NDArray[np.uint8]] | None = None

    def row_maps(self) -> tuple[Index, Index]:
        """((M,) intp cells holding a valid point, in cell order; (total,) intp the row of
        every cell: M for none, a wrapped padding cell the row of the inner cell it repeats)."""
        lay = self.lay
        rows = np.empty(self.inner.size, dtype=np.intp)
        rid = np.empty(lay.total, dtype=np.intp)
        m = kern.row_maps(self.inner, self.rc, lay.pad, lay.canon, rows, rid)
        return rows[:m], rid

    def _all_gates(self) -> tuple[Index, npt.NDArray[np.uint8]]:
        """(G,) offsets (horizontal ones first, in summation order) and (G, total) uint8 gates
        over the cells each is used on (computed once per scan: features and smoothing share
        them)."""
        if self._gates is None:
            lay = self.lay
            hz = (*range(1, self.hc + 1), *range(-self.hc, 0))
            vt = tuple(dr * lay.wp for dr in (*range(1, self.hr + 1), *range(-self.hr, 0)))
            h0, h1 = lay.pc, lay.total - lay.pc
            v0, v1 = lay.pr * lay.wp, (lay.pr + lay.h) * lay.wp
            offs = np.array((*hz, *vt), dtype=np.intp)
            start = np.array([h0] * len(hz) + [v0] * len(vt), dtype=np.intp)
            stop = np.array([h1] * len(hz) + [v1] * len(vt), dtype=np.intp)
            g = np.empty((offs.size, lay.total), dtype=np.uint8)
            kern.gates(self.rc, float(self._lo_f), float(self._hi_f), offs, start, stop, g)
            self._gates = (offs, g)
        return self._gates

    def window_sums(
        self, channels: F32, centre_weight: float = 1.0, out: F32 | None = None
    ) -> F32:
        """Gated window sums of (C, total) cell channels; returns (C, total) float32 (``out``
        when given, which must not be ``channels``).

        Every cell first sums the cells of its own row within ±half_cols that pass its
        depth gate, then the row sums of the rows within ±half_rows whose centre cell passes
        its gate. The centre counts ``centre_weight`` times (float32 arithmetic: ``c w``, then
        ``+ c[dc] g`` for dc = 1..hc, -hc..-1, then the rows likewise).
        """
        ch = np.ascontiguousarray(channels, dtype=np.float32)
        lay = self.lay
        offs, g = self._all_gates()
        res = np.empty_like(ch) if out is None else out
        with scratch() as ws:
            hs = res if self.hr == 0 else ws.get("hs", ch.shape)
            kern.window_sums(
                ch, g, offs, 2 * self.hc, lay.pc, lay.total - lay.pc, lay.pr * lay.wp,
                (lay.pr + lay.h) * lay.wp, float(np.float32(centre_weight)), hs, res,
            )
        return res

    def window_labels(
        self, channels: F32, rows: Index, ids: Labels, centre_weight: float = 1.0
    ) -> Labels:
        """(M,) uint32 ``ids[argmax_c]`` of the window sums of (K, total) float32 scores
        ``channels`` at the cells ``rows`` (M,) intp (the first on ties; a NaN wins from where
        it appears); ``ids`` (K,) uint32. The sums live in scratch: they do not escape."""
        out = np.empty(rows.size, dtype=np.uint32)
        with scratch() as ws:
            sums = self.window_sums(channels, centre_weight, out=ws.get("lab", channels.shape))
            kern.argmax_labels(sums, rows, np.ascontiguousarray(ids, dtype=np.uint32), out)
        return out

    def fill_padding(self, cells: np.ndarray) -> None:
        """Copy the inner cells' values (..., total) into the wrapped padding columns."""
        pad = self.lay.pad
        cells[..., pad] = cells[..., self.lay.canon[pad]]

    def rows_to_points(self, row_labels: Labels, row_of_cell: Index) -> Labels:
        """(M,) uint32 per-row labels -> (N,) per-point labels (``row_of_cell`` (total,) intp
        from :meth:`row_maps`).

        Every member of a cell first takes the cell's label (the primary point's). A
        secondary member whose range fails its cell's depth gate (it lies across a depth edge
        from the primary) takes instead the label of whichever of its own cell and the two
        beside it in its row has the closest range (empty cells never). Points without a
        return get 0.
        """
        lay = self.lay
        out = np.empty(self.n_points, dtype=np.uint32)
        kern.labels_to_points(
            np.ascontiguousarray(row_labels, dtype=np.uint32), row_of_cell, lay.cell_of,
            self._r_ext, self.rc, float(self._jump), lay.stride != 1, out,
        )
        return out


def _point_ranges(rng: F32, valid: Bool) -> F32:
    """(N + 1,) float32 point ranges: ``rng`` (N,) m where ``valid`` (N,) and > 0, else 0
    (NaN included); 0 in the extra slot N, the empty cell's point."""
    r_ext = np.empty(valid.shape[0] + 1, dtype=np.float32)
    kern.point_ranges(np.ascontiguousarray(rng, dtype=np.float32), as_u8(valid), r_ext)
    return r_ext


#: Azimuth-bin offsets a projected scan is also featurised with for training (see phases).
PROJECTION_PHASES = 3


class _ProjectedLayout:
    """The padded-image attributes of :class:`_ImageLayout` for a projected scan: h elevation
    rows (beams) x wr azimuth columns; ``cell_of`` (N,) each valid point's inner cell (-1 for
    the others); ``stride`` 0: cells hold any number of points."""

    def __init__(self, h: int, wr: int, pr: int, pc: int, cell_of: Index) -> None:
        self.h, self.wr, self.pr, self.pc, self.stride = h, wr, pr, pc, 0
        self.wp = wr + 2 * pc
        self.total = (h + 2 * pr) * self.wp
        self.inner, self.canon, self.pad = _padding_maps(h, wr, pr, pc)
        self.cell_of = cell_of


def beam_rows(elevation_deg: F32, min_gap_deg: float = 0.15) -> tuple[Index, int]:
    """Beam (row) of every point of a spinning multi-beam scan, from its elevation alone.

    The beams are the peaks of the elevation histogram (0.05° bins, at least 10 points and
    0.1 % of the points, peaks closer than ``min_gap_deg`` merged); each point joins the
    nearest peak. Rows are numbered top-down (row 0 = highest beam), like a range image.
    Measured on the RELLIS VLP-32C scan: 32 peaks, the sensor's 32 beams.

    Args:
        elevation_deg: (M,) float32 degrees. min_gap_deg: smallest beam spacing to resolve.
    Returns:
        ((M,) intp rows, number of rows); a single row when no peak is found.
    """
    m = elevation_deg.size
    if m == 0:
        return np.zeros(0, dtype=np.intp), 1
    c = _beam_centres(elevation_deg, min_gap_deg)
    if c is None:
        return np.zeros(m, dtype=np.intp), 1
    up = np.searchsorted(_beam_bounds(c), elevation_deg)  # 0 = lowest beam
    return (c.size - 1 - up).astype(np.intp), int(c.size)


def _beam_bounds(c: F32) -> F32:
    """(B - 1,) float32 boundaries (degrees) between the (B,) float32 beam centres ``c``."""
    return 0.5 * (c[1:] + c[:-1])


def _beam_centres(elevation_deg: F32, min_gap_deg: float) -> F32 | None:
    """(B,) float32 ascending elevations (degrees) of the beams :func:`beam_rows` finds in
    (M > 0,) float32 elevations, None when there is no peak."""
    m = elevation_deg.size
    width = np.float32(0.05)
    lo = np.float32(np.floor(float(elevation_deg.min())) - 1.0)
    b = ((elevation_deg - lo) / width).astype(np.intp)
    hist = np.bincount(b, minlength=int(b.max()) + 3).astype(np.float64)  # zero margin on top
    sm = np.convolve(hist, [1.0, 2.0, 1.0], mode="same")
    thr = max(10.0, 1e-3 * m) * 2
    interior = sm[1:-1]
    peak = np.flatnonzero((interior >= sm[:-2]) & (interior > sm[2:]) & (interior >= thr)) + 1
    if peak.size == 0:
        return None
    centres = lo + (peak.astype(np.float32) + np.float32(0.5)) * width
    keep = [0]
    for i in range(1, centres.size):  # merge peaks closer than the gap (at most ~128 peaks)
        if centres[i] - centres[keep[-1]] < min_gap_deg:
            if sm[peak[i]] > sm[peak[keep[-1]]]:
                keep[-1] = i
        else:
            keep.append(i)
    return centres[keep]


class ProjectedNeighbourhood(ImageNeighbourhood):
    """Depth-gated windows of an unorganised spinning-LiDAR scan, projected into a range
    image: rows are its beams, columns ``target_cols`` azimuth bins.

    The beams are the scan's rings when it has them (``ring``: a driver's ``ring`` field, or
    rings recovered from a laser-major point order,
    :func:`app.sensors.velodyne.rings_from_order`), ranked by mean elevation; otherwise
    the peaks of the elevation histogram (:func:`beam_rows`). The histogram cannot resolve
    an HDL-64E: on SemanticKITTI seq00 its rings are 0.23-0.67° apart while a ring's
    elevation varies by about 1° around the turn (median over rings of the spread of its
    45° sector medians, returns beyond 4 m), so it finds 91-93 rows on frames 0-2 for the
    64 lasers; the rings give the 64.

    Each cell's primary point is one of its points (the last in scan order); the others are
    secondary points, labelled like the secondary points of an organised scan. Windows, gates,
    smoothing and labelling are :class:`ImageNeighbourhood`'s, so the features mean the same
    on both kinds of scan (about 0.7° wide cells on both: 2048/4 Ouster columns, 512 bins).

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres. valid: (N,) bool.
        params: window sizes, ``target_cols`` (azimuth bins) and the depth gate.
        phase: bins shifted by ``phase / PROJECTION_PHASES`` of a bin (training-data
            augmentation, like the column groupings of an organised scan; 0 serves).
        ring: optional (N,) ring id per point (any integer values; only those of the points
            with a return are read). None, or ids that are not small non-negative integers:
            rows from the elevation histogram.
    """

    def __init__(
        self, xyz: F32, rng: F32, valid: Bool, params: FeatureParams, phase: int = 0,
        ring: npt.ArrayLike | None = None,
    ) -> None:
        if not 0 <= phase < PROJECTION_PHASES:
            raise InvalidParameter(f"phase must be in [0, {PROJECTION_PHASES}), got {phase}")
        n = xyz.shape[0]
        r_ext = _point_ranges(rng, valid)
        wr = int(params.target_cols)
        pr, pc = params.half_rows, max(params.half_cols, 2)
        with scratch() as ws:
            use = ws.get("use", (n,), np.intp)
            p = ws.get("p", (3, n))
            elev = ws.get("elev", (n,))
            u = kern.valid_points(np.asarray(xyz, dtype=np.float32), r_ext, use, p, elev)
            use, p, elev = use[:u], p[:, :u], elev[:u]
            # The transcendentals stay in numpy (contiguous float32 in and out, like the
            # reference's): elevation in degrees, azimuth in radians.
            ranked = _ring_rows(ring, n, use, elev) if ring is not None and u else None
            if ranked is not None:
                # The kernel places a point by searching its "elevation" among the row
                # bounds: a beam index 0..B-1 (0 = lowest) as the elevation and bounds
                # halfway between indices give row B-1-index, the kernel unchanged.
                elev[:] = ranked[0]
                h = ranked[1]
                bounds = np.arange(h - 1, dtype=np.float32) + np.float32(0.5)
            else:
                np.degrees(np.arcsin(elev, out=elev), out=elev)
                c = _beam_centres(elev, 0.15) if u else None
                h = 1 if c is None else int(c.size)
                bounds = np.zeros(0, np.float32) if c is None else _beam_bounds(c)
            az = np.arctan2(p[1], p[0], out=ws.get("az", (u,)))
            # phase p shifts the bins by p / PROJECTION_PHASES of a bin (training augmentation)
            shift = np.float32(np.pi + 2 * np.pi * phase / (PROJECTION_PHASES * wr))
            cell_of = np.empty(n, dtype=np.intp)
            lay = _ProjectedLayout(h, wr, pr, pc, cell_of)
            cells = np.empty(lay.total, dtype=np.intp)
            rc = np.empty(lay.total, dtype=np.float32)
            kern.project_cells(
                use, elev, bounds, az, float(shift), float(np.float32(wr / (2 * np.pi))), wr,
                pr, pc, lay.pad, lay.canon, r_ext, cell_of, cells, rc,
            )
        self.lay = lay  # type: ignore[assignment]
        self.n_points = n
        self._init_windows(params, r_ext, cells, rc)


def _ring_rows(
    ring: npt.ArrayLike, n: int, use: Index, sin_el: F32
) -> tuple[Index, int] | None:
    """((U,) intp beam index, 0 = lowest, of the points ``use`` (U,) intp; number of beams)
    from ``ring`` (N,) ids ranked by the mean of ``sin_el`` (U,) float32 = z / R, or None
    when ``ring`` has the wrong shape or its ids are not small non-negative integers
    (:func:`app.pipeline.geometry.ring_ranks`)."""
    r = np.asarray(ring)
    if r.shape != (n,):
        raise BadInput(f"ring must have one value per point ({n}), got shape {r.shape}")
    return ring_ranks(r[use], sin_el)


class PointNeighbourhood:
    """Depth-gated k-nearest-neighbour windows of an unorganised scan (cells = points + one
    empty cell at index N).

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres. valid: (N,) bool.
        params: ``knn`` (the point itself included), ``radius_m``, ``max_range_jump``.
    """

    def __init__(self, xyz: F32, rng: F32, valid: Bool, params: FeatureParams) -> None:
        n = xyz.shape[0]
        k = int(params.knn)
        self.n_points = n
        self.window_size = k
        self.cells = np.arange(n + 1, dtype=np.intp)
        self.inner = np.arange(n, dtype=np.intp)
        use = np.flatnonzero(valid)
        nb = np.full((n + 1, k), n, dtype=np.intp)  # n = the empty cell
        if use.size:
            # Imported here: open3d costs ~1 s at import and only these windows (clouds
            # without beams) need it (see geometry.unorganised_normals).
            import open3d as o3d

            pts = o3d.core.Tensor.from_numpy(np.ascontiguousarray(xyz[use], dtype=np.float32))
            nns = o3d.core.nns.NearestNeighborSearch(pts)
            # k-nearest search plus a distance cut: open3d's tensor hybrid search measured
            # ~90x slower (6 s against 67 ms on the 37k-point VLP-32C scan).
            nns.knn_index()
            found, d2 = nns.knn_search(pts, min(k, use.size))
            local = found.numpy().astype(np.intp)
            far = d2.numpy() > np.float32(params.radius_m) ** 2
            local[far] = -1
            nb[use, : local.shape[1]] = np.where(local >= 0, use[np.maximum(local, 0)], n)
        r = np.zeros(n + 1, dtype=np.float32)
        np.copyto(r[:n], rng, where=valid)
        self.rc = r
        j = np.float32(params.max_range_jump)
        rc = r[:, None]
        rn = r[nb]
        self.gate = ((rn > rc * (1 - j)) & (rn < rc * (1 + j))).astype(np.float32)
        self.nb = nb
        # Column 0 of a k-nearest search is the query point itself (distance 0).
        self.self_col = 0

    def window_sums(
        self, channels: F32, centre_weight: float = 1.0, out: F32 | None = None
    ) -> F32:
        """Gated sums over each point's neighbours (itself included, ``centre_weight``
        times): (C, N + 1) -> (C, N + 1) float32 (``out`` when given)."""
        ch = np.asarray(channels, dtype=np.float32)
        w = self.gate
        if centre_weight != 1.0:
            w = w.copy()
            w[:, self.self_col] *= np.float32(centre_weight)
        out = np.empty_like(ch) if out is None else out
        for i in range(ch.shape[0]):
            out[i] = np.einsum("nk,nk->n", ch[i][self.nb], w)
        return out

    def window_labels(
        self, channels: F32, rows: Index, ids: Labels, centre_weight: float = 1.0
    ) -> Labels:
        """(M,) uint32 ``ids[argmax_c]`` of the window sums of (K, N + 1) float32 scores at
        the cells ``rows`` (M,) intp (the first on ties; a NaN wins from where it appears);
        ``ids`` (K,) uint32."""
        out = np.empty(rows.size, dtype=np.uint32)
        kern.argmax_labels(self.window_sums(channels, centre_weight), rows,
                           np.ascontiguousarray(ids, dtype=np.uint32), out)
        return out

    def row_maps(self) -> tuple[Index, Index]:
        """((M,) intp the cells (points) holding a valid point; (N + 1,) intp the row of every
        cell, M for none)."""
        rows = self.inner[self.rc[self.inner] > 0]
        rid = np.full(self.cells.shape[0], rows.size, dtype=np.intp)
        rid[rows] = np.arange(rows.size, dtype=np.intp)
        return rows, rid

    def fill_padding(self, cells: np.ndarray) -> None:
        """Nothing to do: point cells have no padding."""

    def rows_to_points(self, row_labels: Labels, row_of_cell: Index) -> Labels:
        """(M,) per-row labels -> (N,): every cell is its point (0 where invalid);
        ``row_of_cell`` (N + 1,) from :meth:`row_maps`."""
        ext = np.zeros(row_labels.shape[0] + 1, dtype=np.uint32)
        ext[:-1] = row_labels
        out = np.take(ext, row_of_cell[: self.n_points])
        out *= self.rc[: self.n_points] > 0
        return out


def make_neighbourhood(
    xyz: F32, rng: F32, valid: Bool, grid: Grid | None, params: FeatureParams,
    phase: int = 0,
    shifts: npt.NDArray[np.int64] | None = None, ring: npt.ArrayLike | None = None,
) -> Neighbourhood:
    """Image windows for an organised scan (``grid`` set); otherwise the windows of a
    projection into a range image (``params.unorganised == "projection"``) or KD-tree windows.

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres. valid: (N,) bool.
        grid: the scan's range-image layout or None. params: feature parameters.
        phase: column grouping of an image (see :class:`ImageNeighbourhood`).
        shifts: (H,) destagger shifts already measured on this scan (the normals'): used
            as they are (None: measured here, 0.77 ms per OS1-64 scan).
        ring: (N,) ring id per point of an unorganised scan: the projection's rows (see
            :class:`ProjectedNeighbourhood`); None: rows from the elevation histogram.
    """
    if grid is not None:
        if shifts is None or shifts.shape != (grid.rows,):
            shifts = grid_shifts(grid, xyz, valid)
        return ImageNeighbourhood(grid, rng, valid, params, shifts, phase)
    if params.unorganised == "projection":
        return ProjectedNeighbourhood(xyz, rng, valid, params, phase, ring)
    if phase:
        raise InvalidParameter("k-nearest-neighbour windows have a single phase (0)")
    return PointNeighbourhood(xyz, rng, valid, params)
