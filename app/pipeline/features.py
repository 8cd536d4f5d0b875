"""Per-point features of the fused classifier: calibrated intensity fused with local geometry.

Computed once per scan from the scan's points and its
:class:`~app.pipeline.segmenter.ScanFeatures` (the physics the paper path computes anyway:
intensity in reference-sensor counts, range, normals, beam vectors) and shared by the fused
model and the smoothing that follows it (:mod:`app.pipeline.fused`).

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

Feature catalogue (:data:`FEATURE_NAMES`; float32, defined for every cell holding a valid
point; I in reference counts, R in m, z in m in the sensor frame):

============================ ===========================================================
log_irr                      ln(1 + I R²): range-corrected intensity
log_rho                      log_irr - ln cos α with α = arccos|n·l| capped at
                             ``alpha_max_deg``: the paper's ρ̂ (eq. 3) with geometric α, where
                             it is defined (normal ok and R > ``near_range_m``); else log_irr
rho_defined                  1 where log_rho is ρ̂, else 0
cos_incidence                |n·l| (0 without a normal)
normal_z                     |n_z|: 1 on level ground, 0 on a vertical wall (0 without normal)
normal_ok                    1 where the point has a normal
sqrt_range                   sqrt(R / 1 m)
height_fine                  sqrt(z - lowest z of the point's fine xy cell)
height_coarse                sqrt(z - lowest z of the 3 x 3 coarse cells around the point)
below_top_fine               sqrt(highest z of the fine cell - z)
below_top_coarse             sqrt(highest z of the coarse cell - z)
height_above_sensor_ground   z - ground level under the sensor (m, signed): the median lowest
                             z of the coarse cells 3-20 m away, so it does not depend on how
                             high the sensor is mounted
win_intensity_mean           mean of log_irr over the window
win_intensity_std            standard deviation of log_irr over the window
win_z_std                    sqrt(std of z over the window / 1 cm)
win_range_std                sqrt(100 std(R) / R) over the window
win_normal_coherence         |mean normal| over the window's points with normals (1 on a
                             plane, lower on foliage)
win_fill                     window points used / window size (edges and holes lower it)
linearity                    (λ1 - λ2) / λ1 of the window covariance (λ1 >= λ2 >= λ3)
planarity                    (λ2 - λ3) / λ1
scattering                   λ3 / λ1 (all three 0 with fewer than 3 window points)
============================ ===========================================================

Logs and square roots are part of the definitions so that a network sees well-scaled inputs.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.pipeline.geometry import StaggerCache, ring_ranks
from app.pipeline.kernels import features as kern
from app.pipeline.scratch import Scratch, scratch
from app.scan import Grid

F32 = npt.NDArray[np.float32]
Bool = npt.NDArray[np.bool_]
Index = npt.NDArray[np.intp]
Labels = npt.NDArray[np.uint32]

#: Every feature this module can compute (see the module docstring).
FEATURE_NAMES: tuple[str, ...] = (
    "log_irr",
    "log_rho",
    "rho_defined",
    "cos_incidence",
    "normal_z",
    "normal_ok",
    "sqrt_range",
    "height_fine",
    "height_coarse",
    "below_top_fine",
    "below_top_coarse",
    "height_above_sensor_ground",
    "win_intensity_mean",
    "win_intensity_std",
    "win_z_std",
    "win_range_std",
    "win_normal_coherence",
    "win_fill",
    "linearity",
    "planarity",
    "scattering",
)

_GROUND = ("height_fine", "height_coarse", "below_top_fine", "below_top_coarse",
           "height_above_sensor_ground")
_SHAPE = ("linearity", "planarity", "scattering")

#: Features that place a point relative to the *sensor* rather than describe its surface:
#: range and height above the ground under the sensor. A model that reads them learns where
#: objects were in the scans it was fitted on, which does not carry over to a new scan
#: (DESIGN §7: 70.9 -> 48.9 mIoU on an unseen RELLIS scan with them, 66.8 -> 54.3 without).
POSITION_FEATURES: tuple[str, ...] = ("sqrt_range", "height_above_sensor_ground")

#: The default feature set of a fused model: the catalogue without the position features, the
#: covariance shape features, ``win_range_std`` and ``win_normal_coherence``. Chosen on the
#: protocols that measure transfer (``make feature-audit``: 8 held-out 45° blocks with a 3°
#: guard, every labelled class learned, coarse copies, smoothed, paper-protocol mIoU): RELLIS
#: OS1 blocks 38.28 (with the position features 37.50; whole catalogue 36.44, catalogue
#: without position 37.55); fitted on SemanticKITTI and run on the RELLIS scan 17.78 (3.30
#: with the position features, 4.72 whole catalogue, 19.09 catalogue without position, which
#: costs the shape features' time).
DEFAULT_FEATURES: tuple[str, ...] = tuple(
    n for n in FEATURE_NAMES
    if n not in (*POSITION_FEATURES, *_SHAPE, "win_range_std", "win_normal_coherence")
)
#: The whole catalogue without the position features: the HDL-64E's set (same audit, on
#: SemanticKITTI's held-out blocks: vegetation 61.44 IoU, terrain 12.15; the default set
#: 60.34 / 10.28; the whole catalogue 60.70 / 28.84, but its position features do not carry
#: over to another recording: 4.72 mIoU on the RELLIS scan against 19.09). The audit fits
#: with coarse copies; the HDL-64E ships without them (``coarse_copies_selection`` in its
#: report), and its held-out blocks then score 62.47 / 14.92.
TRANSFERABLE_FEATURES: tuple[str, ...] = tuple(
    n for n in FEATURE_NAMES if n not in POSITION_FEATURES
)


@dataclass(frozen=True)
class FeatureParams:
    """Parameters of the feature definitions (stored in every fused model's manifest).

    half_rows, half_cols: window half sizes in cells (rows = beams). target_cols: columns of
    the reduced range image (cells of several columns) or azimuth bins of a projection.
    max_range_jump: relative depth gate in (0, 1). knn, radius_m: k-nearest-neighbour windows
    (``unorganised="knn"``). fine_cell_m, coarse_cell_m, ground_extent_m: the xy grids of the
    height features (metres). near_range_m, alpha_max_deg: where ρ̂ is defined and the cap on
    α (degrees). unorganised: how an unorganised scan gets its windows.
    """

    half_rows: int = 2
    half_cols: int = 1
    target_cols: int = 512
    max_range_jump: float = 0.1
    knn: int = 15
    radius_m: float = 1.5
    fine_cell_m: float = 1.0
    coarse_cell_m: float = 4.0
    ground_extent_m: float = 120.0
    near_range_m: float = 6.0
    alpha_max_deg: float = 80.0
    unorganised: Literal["projection", "knn"] = "projection"

    def __post_init__(self) -> None:
        if not (0 <= self.half_rows <= 4 and 0 <= self.half_cols <= 8):
            raise InvalidParameter(
                f"window half sizes must be 0-4 rows and 0-8 columns, got {self.half_rows}, "
                f"{self.half_cols}"
            )
        if not (64 <= self.target_cols <= 8192):
            raise InvalidParameter(f"target_cols must be in 64..8192, got {self.target_cols}")
        if not (0 < self.max_range_jump < 1):
            raise InvalidParameter(f"max_range_jump must be in (0, 1), got {self.max_range_jump}")
        if not (1 <= self.knn <= 64):
            raise InvalidParameter(f"knn must be in 1..64, got {self.knn}")
        for name in ("radius_m", "fine_cell_m", "coarse_cell_m", "ground_extent_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InvalidParameter(f"{name} must be a positive number of metres, got {v}")
        if not (self.fine_cell_m <= self.coarse_cell_m <= self.ground_extent_m):
            raise InvalidParameter("cell sizes must satisfy fine <= coarse <= ground extent")
        if not (self.near_range_m >= 0 and 0 < self.alpha_max_deg < 90):
            raise InvalidParameter("near_range_m must be >= 0 and alpha_max_deg in (0, 90)")
        if self.unorganised not in ("projection", "knn"):
            raise InvalidParameter(
                f"unorganised must be 'projection' or 'knn', got {self.unorganised!r}"
            )

    @property
    def window_cells(self) -> int:
        """Cells of a full organised window."""
        return (2 * self.half_rows + 1) * (2 * self.half_cols + 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureParams:
        """Parse a manifest's parameters; InvalidParameter for unknown keys or bad values."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise InvalidParameter(f"unknown feature parameters {sorted(unknown)}")
        try:
            return cls(**d)
        except TypeError as exc:
            raise InvalidParameter(f"invalid feature parameters: {exc}") from exc


def check_feature_names(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` as a tuple when they are distinct catalogue entries, else InvalidParameter."""
    out = tuple(str(n) for n in names)
    unknown = [n for n in out if n not in FEATURE_NAMES]
    if unknown:
        raise InvalidParameter(f"unknown feature names {unknown}; see FEATURE_NAMES")
    if not out or len(set(out)) != len(out):
        raise InvalidParameter("feature names must be a non-empty list without repeats")
    return out


# ---------------------------------------------------------------------------- neighbourhoods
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
        shifts: (H,) destagger column shifts (see :class:`StaggerCache`).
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
    kern.point_ranges(np.ascontiguousarray(rng, dtype=np.float32), _u8(valid), r_ext)
    return r_ext


def _u8(mask: Bool) -> npt.NDArray[np.uint8]:
    """A bool array as contiguous uint8 (the kernels' bool memoryviews)."""
    return np.ascontiguousarray(mask, dtype=np.bool_).view(np.uint8)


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
    stagger: StaggerCache | None = None, phase: int = 0,
    shifts: npt.NDArray[np.int64] | None = None, ring: npt.ArrayLike | None = None,
) -> Neighbourhood:
    """Image windows for an organised scan (``grid`` set); otherwise the windows of a
    projection into a range image (``params.unorganised == "projection"``) or KD-tree windows.

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres. valid: (N,) bool.
        grid: the scan's range-image layout or None. params: feature parameters.
        stagger: shift cache to reuse between scans of one sensor (None: measure).
        phase: column grouping of an image (see :class:`ImageNeighbourhood`).
        shifts: (H,) destagger shifts already checked for this scan (the normals'): used
            as they are (no second check, 0.3 ms per OS1-64 scan).
        ring: (N,) ring id per point of an unorganised scan: the projection's rows (see
            :class:`ProjectedNeighbourhood`); None: rows from the elevation histogram.
    """
    if grid is not None:
        if shifts is None or shifts.shape != (grid.rows,):
            cache = stagger if stagger is not None else StaggerCache()
            shifts = cache.get(grid, xyz, valid)
        return ImageNeighbourhood(grid, rng, valid, params, shifts, phase)
    if params.unorganised == "projection":
        return ProjectedNeighbourhood(xyz, rng, valid, params, phase, ring)
    if phase:
        raise InvalidParameter("k-nearest-neighbour windows have a single phase (0)")
    return PointNeighbourhood(xyz, rng, valid, params)


# ---------------------------------------------------------------------------- features
@dataclass
class PointFeatures:
    """The feature matrix of one scan.

    matrix: (M, F) float32, one row per cell holding a valid point, columns in ``names``.
    rows: (M,) intp, the cell of each row (an index into ``neighbourhood.cells``).
    names: the F feature names. neighbourhood: the windows the features were computed on
    (reused by the smoothing). valid: (N,) bool, the points that get a label.
    row_of_cell: (total,) intp, the row of every cell (M for a cell without a row; a wrapped
    padding cell of an image holds the row of the inner cell it repeats).
    timing_ms: per-stage wall time in milliseconds.
    """

    matrix: F32
    rows: Index
    names: tuple[str, ...]
    neighbourhood: Neighbourhood
    valid: Bool
    row_of_cell: Index
    timing_ms: dict[str, float] = field(default_factory=dict)

    def to_cells(self, per_row: F32, out: F32 | None = None) -> F32:
        """(C, M) float32 per-row values (any strides) -> (C, total) cells (0 in cells without
        a row; the wrapped padding of an image filled in), into ``out`` when given."""
        shape = (per_row.shape[0], self.row_of_cell.shape[0])
        cells = np.empty(shape, dtype=np.float32) if out is None else out
        kern.to_cells(np.asarray(per_row, dtype=np.float32), self.row_of_cell, cells)
        return cells

    @property
    def points(self) -> Index:
        """(M,) point index of each row."""
        return self.neighbourhood.cells[self.rows]

    def labels_from_rows(self, row_labels: Labels) -> Labels:
        """(M,) per-row labels -> (N,) per-point labels (every valid point labelled, the
        secondary points of an image from their source cells; 0 where not valid)."""
        return self.neighbourhood.rows_to_points(row_labels, self.row_of_cell)


class Physics(Protocol):
    """What the features read from :class:`app.pipeline.segmenter.ScanFeatures`."""

    intensity: F32
    rng: F32
    valid: Bool
    normals: F32
    beams: F32
    normal_ok: Bool
    #: (H,) destagger shifts the normals used (organised scans), or None.
    shifts: npt.NDArray[np.int64] | None
    # Also read when present (getattr, so older physics objects still serve): ``ring``, (N,)
    # ring id per point of an unorganised scan (the projection's rows), or None.


@functools.lru_cache(maxsize=8)
def _ground_ring(side: int, cell: float, extent: float) -> Index:
    """Coarse grid cells (flat, ``side`` per axis of ``cell`` m over [-extent, extent)²) whose
    centres lie 3-20 m from the sensor."""
    centres = (np.arange(side, dtype=np.float32) + 0.5) * np.float32(cell) - np.float32(extent)
    d2 = centres[:, None] ** 2 + centres[None, :] ** 2
    ring = np.flatnonzero((d2 >= 9.0) & (d2 <= 400.0))
    ring.setflags(write=False)
    return ring


def _sensor_ground(lo_c: F32, side: int, cell: float, extent: float) -> float:
    """Ground level under the sensor (m): the median lowest z of the coarse grid cells whose
    centres lie 3-20 m from the sensor (0 when none holds a point). lo_c: (side²,) float32
    lowest z per coarse cell (m, +inf when empty)."""
    vals = lo_c[_ground_ring(side, cell, extent)]
    vals = vals[np.isfinite(vals)]
    return float(np.median(vals)) if vals.size else 0.0


def _eigen_shape(s: F32, inv: F32, ok: Bool) -> tuple[F32, F32, F32]:
    """Linearity, planarity, scattering from window moments (closed-form eigenvalues of the
    3x3 covariance, trigonometric method). s: (9, M) sums of x, y, z, xx, xy, xz, yy, yz, zz;
    inv: (M,) 1 / count; ok: (M,) at least 3 points."""
    mx, my, mz = s[0] * inv, s[1] * inv, s[2] * inv
    a = s[3] * inv - mx * mx
    d = s[4] * inv - mx * my
    e = s[5] * inv - mx * mz
    b = s[6] * inv - my * my
    f = s[7] * inv - my * mz
    c = s[8] * inv - mz * mz
    q = (a + b + c) / np.float32(3.0)
    aq, bq, cq = a - q, b - q, c - q
    p = np.sqrt(np.maximum(aq * aq + bq * bq + cq * cq + 2 * (d * d + e * e + f * f), 0) / 6)
    safe = np.where(p > 0, p, np.float32(1.0))
    ba, bb, bc, bd, be, bf = aq / safe, bq / safe, cq / safe, d / safe, e / safe, f / safe
    det = ba * (bb * bc - bf * bf) - bd * (bd * bc - bf * be) + be * (bd * bf - bb * be)
    phi = np.arccos(np.clip(det * np.float32(0.5), -1.0, 1.0)) / np.float32(3.0)
    l1 = q + 2 * p * np.cos(phi)
    l3 = np.maximum(q + 2 * p * np.cos(phi + np.float32(2 * math.pi / 3)), 0)
    l2 = np.maximum(3 * q - l1 - l3, l3)
    ok = ok & (l1 > 0)
    den = np.where(ok, l1, np.float32(1.0))
    z = np.float32(0.0)
    return (np.where(ok, (l1 - l2) / den, z).astype(np.float32),
            np.where(ok, (l2 - l3) / den, z).astype(np.float32),
            np.where(ok, l3 / den, z).astype(np.float32))


def compute_features(
    xyz: F32,
    physics: Physics,
    grid: Grid | None,
    params: FeatureParams = FeatureParams(),
    names: Sequence[str] = DEFAULT_FEATURES,
    *,
    stagger: StaggerCache | None = None,
    phase: int = 0,
) -> PointFeatures:
    """The feature matrix of a scan: one row per (inner) cell holding a valid point.

    Args:
        xyz: (N, 3) float32 metres, sensor frame (the scan's points).
        physics: the scan's :class:`~app.pipeline.segmenter.ScanFeatures` (intensity (N,) in
            reference counts, rng (N,) m, valid (N,) bool, normals and beams (N, 3) unit,
            normal_ok (N,) bool; ``ring`` (N,) ring ids or None, when it has one: the rows of
            an unorganised scan's projection).
        grid: the range-image layout of an organised scan, else None.
        params: feature parameters. names: the catalogue features to compute, in column order.
        stagger: destagger shift cache shared between scans (organised scans).
        phase: column grouping of an organised scan (0 when serving; the fit also trains on
            the other groupings, see :func:`phases`).
    Returns:
        :class:`PointFeatures`.
    """
    names = check_feature_names(names)
    want = set(names)
    x = np.asarray(xyz)
    n = x.shape[0]
    if x.ndim != 2 or x.shape[1] != 3:
        raise BadInput(f"xyz must have shape (N, 3), got {x.shape}")
    for arr, what in ((physics.rng, "rng"), (physics.valid, "valid"),
                      (physics.intensity, "intensity"), (physics.normal_ok, "normal_ok")):
        if arr.shape != (n,):
            raise BadInput(f"{what} must have one value per point ({n}), got {arr.shape}")
    timing: dict[str, float] = {}
    t = time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal t
        now = time.perf_counter()
        timing[stage] = timing.get(stage, 0.0) + (now - t) * 1e3
        t = now

    with np.errstate(invalid="ignore"):
        valid = physics.valid & np.isfinite(physics.intensity)
    nbh = make_neighbourhood(x, physics.rng, valid, grid, params, stagger, phase,
                             getattr(physics, "shifts", None), getattr(physics, "ring", None))
    rows, rid = nbh.row_maps()
    pts = nbh.cells[rows]
    m = rows.size
    lap("neighbourhood")

    col = {nm: i for i, nm in enumerate(names)}

    def cols(*wanted: str) -> Index:
        return np.array([col.get(nm, -1) for nm in wanted], dtype=np.intp)

    f32 = np.float32
    # Row-major (M, F) written directly by the kernels (one cache line per row at F = 16);
    # fresh, since it escapes. Everything else per scan lives in reused scratch.
    mat = np.empty((m, len(names)), dtype=np.float32)
    with scratch() as ws:
        # x, y, z, R, 1 + I R², the cosine log_rho divides by, normal ok (see point_block).
        prim = ws.get("prim", (7, m))
        nrm = np.asarray(physics.normals, dtype=np.float32)
        kern.point_block(
            pts, np.asarray(x, dtype=np.float32),
            np.ascontiguousarray(physics.rng, dtype=np.float32),
            np.ascontiguousarray(physics.intensity, dtype=np.float32), nrm,
            np.asarray(physics.beams, dtype=np.float32), _u8(physics.normal_ok),
            float(f32(params.near_range_m)),
            float(f32(math.cos(math.radians(params.alpha_max_deg)))),
            prim, mat, cols("cos_incidence", "rho_defined", "normal_z", "normal_ok",
                            "sqrt_range"),
        )
        px, py, z, r, nok = prim[0], prim[1], prim[2], prim[3], prim[6]
        lap("gather")

        # The logarithms stay in numpy (its SIMD log may differ from libm's by an ulp).
        log_irr = np.log(prim[4], out=prim[4])
        if "log_rho" in col:
            np.log(prim[5], out=prim[5])
        kern.log_columns(prim, mat, col.get("log_irr", -1), col.get("log_rho", -1))
        lap("pointwise")

        if want & set(_GROUND):
            _ground_features(ws, px, py, z, params, mat,
                             cols(*_GROUND), "height_above_sensor_ground" in col)
            lap("ground")

        if any(nm.startswith("win_") or nm in _SHAPE for nm in names):
            extra = want & {"win_range_std", "win_normal_coherence", *_SHAPE}
            if not extra:
                # the default channels straight into the cells (no per-row stack)
                cells = ws.get("cells", (5, rid.shape[0]))
                kern.default_channels(log_irr, z, rid, cells)
            else:
                chans = [np.ones(m, np.float32), log_irr, log_irr * log_irr, z, z * z]
                if "win_range_std" in want:
                    chans += [r, r * r]
                if "win_normal_coherence" in want:
                    nxyz = [np.take(nrm[:, i], pts) * nok for i in range(3)]
                    chans += [*nxyz, nok]
                if want & set(_SHAPE):
                    chans += [px, py, px * px, px * py, px * z, py * py, py * z]
                cells = ws.get("cells", (len(chans), rid.shape[0]))
                kern.to_cells(np.stack(chans), rid, cells)
            lap("window_cells")
            sums = nbh.window_sums(cells, out=ws.get("sums", cells.shape))
            lap("window")
            inv = ws.get("inv", (m,))
            kern.window_stats(
                sums, rows, float(f32(1.0 / nbh.window_size)), inv, mat,
                cols("win_intensity_mean", "win_intensity_std", "win_z_std", "win_fill"),
            )
            if extra:  # features off by default: numpy on the rows
                _extra_window_features(np.take(sums, rows, axis=1), inv, r, want, col, mat)
            lap("window_stats")
    return PointFeatures(mat, rows, names, nbh, valid, rid, timing)


def _ground_features(
    ws: Scratch, px: F32, py: F32, z: F32, params: FeatureParams, mat: F32, cols: Index,
    above_ground: bool,
) -> None:
    """The height features (columns ``cols`` of :data:`_GROUND` order, -1 = not wanted) of
    the rows into ``mat`` (M, F) float32, from their (M,) float32 x, y, z in metres."""
    f32 = np.float32
    e = params.ground_extent_m
    side_f = math.ceil(2 * e / params.fine_cell_m)
    side = math.ceil(2 * e / params.coarse_cell_m)
    ratio = params.coarse_cell_m / params.fine_cell_m
    # Coarse cells that are blocks of fine cells come from the fine ones (no float pass).
    block = int(ratio) if ratio == int(ratio) and side_f == side * int(ratio) else 0
    m = z.shape[0]
    lo_f, hi_f = ws.get("lo_f", (side_f * side_f,)), ws.get("hi_f", (side_f * side_f,))
    lo_c, hi_c = ws.get("lo_c", (side * side,)), ws.get("hi_c", (side * side,))
    min3 = ws.get("min3", (side * side,))
    kf, kc = ws.get("kf", (m,), np.intp), ws.get("kc", (m,), np.intp)
    kern.ground_cells(
        px, py, z, float(f32(e)), float(f32(1.0 / params.fine_cell_m)), side_f,
        float(f32(1.0 / params.coarse_cell_m)), side, block, lo_f, hi_f, lo_c, hi_c, min3,
        ws.get("coarse_of", (side_f,), np.intp), kf, kc,
    )
    g0 = f32(_sensor_ground(lo_c, side, params.coarse_cell_m, e)) if above_ground else f32(0)
    kern.ground_features(z, kf, kc, lo_f, hi_f, hi_c, min3, float(g0), mat, cols)


def _extra_window_features(
    s: F32, inv: F32, r: F32, want: set[str], col: dict[str, int], fm: F32
) -> None:
    """win_range_std, win_normal_coherence and the shape features into their columns of
    ``fm`` (M, F) float32, from (C, M) float32 window sums of the rows (channels in
    compute_features' order), inv (M,) 1 / max(count, 1) and r (M,) ranges in m."""
    zero, one = np.float32(0.0), np.float32(1.0)
    k = 5
    if "win_range_std" in want:
        mr = s[k] * inv
        sr = np.sqrt(np.maximum(s[k + 1] * inv - mr * mr, zero))
        fm[:, col["win_range_std"]] = np.sqrt(100 * sr / np.maximum(r, np.float32(1e-3)))
        k += 2
    if "win_normal_coherence" in want:
        nn = np.maximum(s[k + 3], one)
        fm[:, col["win_normal_coherence"]] = np.sqrt(
            s[k] * s[k] + s[k + 1] * s[k + 1] + s[k + 2] * s[k + 2]
        ) / nn
        k += 4
    if want & set(_SHAPE):
        mom = np.stack([s[k], s[k + 1], s[3], s[k + 2], s[k + 3], s[k + 4], s[k + 5],
                        s[k + 6], s[4]])
        for name, v in zip(_SHAPE, _eigen_shape(mom, inv, s[0] >= 3), strict=True):
            if name in col:
                fm[:, col[name]] = v
