"""The feature matrix of a scan (:func:`compute_features`): the catalogue's features
(:mod:`app.pipeline.features.catalogue`) of every cell holding a valid point, over the windows
of :mod:`app.pipeline.features.neighbourhoods`.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
import numpy.typing as npt

from app.errors import BadInput
from app.pipeline.features.catalogue import (
    DEFAULT_FEATURES,
    GROUND_FEATURES,
    SHAPE_FEATURES,
    FeatureParams,
    check_feature_names,
)
from app.pipeline.features.neighbourhoods import Neighbourhood, make_neighbourhood
from app.pipeline.kernels import as_u8
from app.pipeline.kernels import features as kern
from app.pipeline.scratch import Scratch, scratch
from app.scan import Grid

F32 = npt.NDArray[np.float32]
Bool = npt.NDArray[np.bool_]
Index = npt.NDArray[np.intp]
Labels = npt.NDArray[np.uint32]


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
    nbh = make_neighbourhood(x, physics.rng, valid, grid, params, phase,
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
            np.asarray(physics.beams, dtype=np.float32), as_u8(physics.normal_ok),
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

        if want & set(GROUND_FEATURES):
            _ground_features(ws, px, py, z, params, mat,
                             cols(*GROUND_FEATURES), "height_above_sensor_ground" in col)
            lap("ground")

        if any(nm.startswith("win_") or nm in SHAPE_FEATURES for nm in names):
            extra = want & {"win_range_std", "win_normal_coherence", *SHAPE_FEATURES}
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
                if want & set(SHAPE_FEATURES):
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
    """The height features (columns ``cols`` of :data:`GROUND_FEATURES` order, -1 = not wanted) of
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
    if want & set(SHAPE_FEATURES):
        mom = np.stack([s[k], s[k + 1], s[3], s[k + 2], s[k + 3], s[k + 4], s[k + 5],
                        s[k + 6], s[4]])
        for name, v in zip(SHAPE_FEATURES, _eigen_shape(mom, inv, s[0] >= 3), strict=True):
            if name in col:
                fm[:, col[name]] = v
