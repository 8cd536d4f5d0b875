"""The compiled feature and smoothing kernels give the same bits as the numpy code they replaced.

The reference below is the numpy implementation the served code had before the kernels of
``app/pipeline/kernels/features.pyx`` (primary cells, depth gates, banded window sums,
gathers, point-wise and ground features, window statistics, argmax, labels to points),
kept verbatim in straightforward numpy. Only what the kernels did not replace is shared with
the app: the cached index maps of the padded image (``_image_layout``, ``_padding_maps``),
the beam finder of projected scans and the k-nearest-neighbour windows.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from app.pipeline.alpha import GeometricAlpha
from app.pipeline.features import (
    DEFAULT_FEATURES,
    FEATURE_NAMES,
    PROJECTION_PHASES,
    FeatureParams,
    PointFeatures,
    beam_rows,
    column_stride,
    compute_features,
    phases,
)
from app.pipeline.features import compute as FC
from app.pipeline.features import neighbourhoods as FN
from app.pipeline.fused import SmoothingParams, best_class, smooth_labels
from app.pipeline.geometry import grid_shifts
from app.pipeline.segmenter import ScanFeatures, Segmenter
from app.profiles import builtin_profiles
from app.scan import Grid, Scan
from app.store import ModelStore
from tests.conftest import REPO
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate, unorganised

F32 = npt.NDArray[np.float32]
Index = npt.NDArray[np.intp]
STORE = REPO / "model_store"
OS1 = builtin_profiles()["ouster-os1-64"]
VLP = builtin_profiles()["velodyne-vlp32c"]
DEFAULT_PARAMS = FeatureParams()


# ---------------------------------------------------------------------------- reference
class RefImage:
    """Reference depth-gated windows of an organised scan (numpy, banded like before)."""

    band = 8192

    def __init__(
        self, grid: Grid, rng: F32, valid: np.ndarray, params: FeatureParams,
        shifts: np.ndarray, phase: int = 0,
    ) -> None:
        stride = column_stride(grid.cols, params.target_cols)
        self.lay: Any = FN._image_layout(
            grid, tuple(int(v) for v in shifts), stride, params.half_rows,
            max(params.half_cols, 2), phase,
        )
        lay = self.lay
        n = grid.size
        r_ext = np.zeros(n + 1, dtype=np.float32)
        np.multiply(rng, valid, out=r_ext[:n])
        np.fmax(r_ext, np.float32(0.0), out=r_ext)
        cells = lay.members[0].copy()
        for k in range(1, lay.stride):
            empty = r_ext[cells] <= 0
            cells += (lay.members[k] - cells) * empty
        self._finish(params, n, r_ext, cells)

    def _finish(self, params: FeatureParams, n: int, r_ext: F32, cells: Index) -> None:
        self.hr, self.hc = params.half_rows, params.half_cols
        self.n_points = n
        self.window_size = params.window_cells
        self.r_ext = r_ext
        self.cells = cells
        self.inner = self.lay.inner
        self.rc = r_ext[cells]
        j = np.float32(params.max_range_jump)
        self.jump = j
        self.lo = self.rc * (np.float32(1.0) - j)
        self.hi = self.rc * (np.float32(1.0) + j)
        self.gates: dict[int, F32] = {}

    def gate(self, off: int, a: int, b: int) -> F32:
        nb = self.rc[a + off : b + off]
        g = np.greater(nb, self.lo[a:b])
        g &= np.less(nb, self.hi[a:b])
        return g.astype(np.float32)

    def all_gates(self) -> dict[int, F32]:
        if self.gates:
            return self.gates
        lay = self.lay
        h0, h1 = lay.pc, lay.total - lay.pc
        for dc in (*range(1, self.hc + 1), *range(-self.hc, 0)):
            self.gates[dc] = self.gate(dc, h0, h1)
        v0, v1 = lay.pr * lay.wp, (lay.pr + lay.h) * lay.wp
        for dr in (*range(1, self.hr + 1), *range(-self.hr, 0)):
            self.gates[dr * lay.wp] = self.gate(dr * lay.wp, v0, v1)
        return self.gates

    def window_sums(self, channels: F32, centre_weight: float = 1.0) -> F32:
        ch = np.asarray(channels, dtype=np.float32)
        lay = self.lay
        gates = self.all_gates()
        h0, h1 = lay.pc, lay.total - lay.pc
        hsum = ch * np.float32(centre_weight)
        tmp = np.empty((ch.shape[0], self.band), dtype=np.float32)
        for a in range(h0, h1, self.band):
            b = min(h1, a + self.band)
            acc, t = hsum[:, a:b], tmp[:, : b - a]
            for dc in (*range(1, self.hc + 1), *range(-self.hc, 0)):
                np.multiply(ch[:, a + dc : b + dc], gates[dc][a - h0 : b - h0], out=t)
                acc += t
        if self.hr == 0:
            return hsum
        out = hsum.copy()
        v0, v1 = lay.pr * lay.wp, (lay.pr + lay.h) * lay.wp
        for a in range(v0, v1, self.band):
            b = min(v1, a + self.band)
            acc, t = out[:, a:b], tmp[:, : b - a]
            for dr in (*range(1, self.hr + 1), *range(-self.hr, 0)):
                off = dr * lay.wp
                np.multiply(hsum[:, a + off : b + off], gates[off][a - v0 : b - v0], out=t)
                acc += t
        return out

    def fill_padding(self, cells: np.ndarray) -> None:
        pad = self.lay.pad
        cells[..., pad] = cells[..., self.lay.canon[pad]]

    def labels_to_points(self, cell_labels: np.ndarray) -> np.ndarray:
        lay = self.lay
        n = self.n_points
        lab = np.array(cell_labels, dtype=np.uint32)
        self.fill_padding(lab)
        out = np.take(lab, lay.cell_of)
        r = self.r_ext[:n]
        out *= r > 0
        if lay.stride == 1:
            return out
        d_cell = np.take(self.rc, lay.cell_of)
        edge = np.abs(r - d_cell) >= self.jump * d_cell
        edge &= r > 0
        hits = np.flatnonzero(edge)
        if hits.size:
            cell = lay.cell_of[hits]
            cand = np.stack([cell, cell - 1, cell + 1])
            rcand = self.rc[cand]
            d = np.abs(r[hits][None, :] - rcand)
            d[rcand <= 0] = np.inf
            best = np.take_along_axis(cand, np.argmin(d, axis=0)[None, :], axis=0)[0]
            out[hits] = lab[best]
        return out


class RefProjected(RefImage):
    """Reference projection of an unorganised scan into a range image."""

    def __init__(
        self, xyz: F32, rng: F32, valid: np.ndarray, params: FeatureParams, phase: int = 0
    ) -> None:
        n = xyz.shape[0]
        r_ext = np.zeros(n + 1, dtype=np.float32)
        np.multiply(rng, valid, out=r_ext[:n])
        np.fmax(r_ext, np.float32(0.0), out=r_ext)
        use = np.flatnonzero(r_ext[:n] > 0)
        p = xyz[use].astype(np.float32, copy=False)
        r = r_ext[use]
        elev = np.degrees(np.arcsin(np.clip(p[:, 2] / r, -1.0, 1.0))).astype(np.float32)
        rows, h = beam_rows(elev)
        wr = int(params.target_cols)
        az = np.arctan2(p[:, 1], p[:, 0])
        shift = np.float32(np.pi + 2 * np.pi * phase / (PROJECTION_PHASES * wr))
        cols = ((az + shift) * np.float32(wr / (2 * np.pi))).astype(np.intp)
        cols %= wr
        pr, pc = params.half_rows, max(params.half_cols, 2)
        wp = wr + 2 * pc
        cell = (rows + pr) * wp + pc + cols
        cell_of = np.full(n, -1, dtype=np.intp)
        cell_of[use] = cell
        lay = FN._ProjectedLayout(h, wr, pr, pc, cell_of)
        cells = np.full(lay.total, n, dtype=np.intp)
        cells[cell] = use
        cells[lay.pad] = cells[lay.canon[lay.pad]]
        self.lay = lay
        self._finish(params, n, r_ext, cells)


def ref_neighbourhood(
    xyz: F32, rng: F32, valid: np.ndarray, grid: Grid | None, params: FeatureParams,
    phase: int,
) -> Any:
    if grid is not None:
        shifts = grid_shifts(grid, xyz, valid)
        return RefImage(grid, rng, valid, params, shifts, phase)
    if params.unorganised == "projection":
        return RefProjected(xyz, rng, valid, params, phase)
    return FN.PointNeighbourhood(xyz, rng, valid, params)  # not replaced by a kernel


def ref_grid_xy(x: F32, y: F32, cell: float, extent: float) -> tuple[Index, Index, int]:
    side = math.ceil(2 * extent / cell)
    inv = np.float32(1.0 / cell)
    ix = ((x + np.float32(extent)) * inv).astype(np.intp)
    iy = ((y + np.float32(extent)) * inv).astype(np.intp)
    np.clip(ix, 0, side - 1, out=ix)
    np.clip(iy, 0, side - 1, out=iy)
    return ix, iy, side


def ref_cell_extremes(ix: Index, iy: Index, side: int, z: F32) -> tuple[Index, F32, F32]:
    k = ix * side
    k += iy
    lo = np.full(side * side, np.inf, dtype=np.float32)
    hi = np.full(side * side, -np.inf, dtype=np.float32)
    np.minimum.at(lo, k, z)
    np.maximum.at(hi, k, z)
    return k, lo, hi


def ref_min3x3(grid: F32, side: int) -> F32:
    p = np.full((side + 2, side + 2), np.inf, dtype=np.float32)
    p[1:-1, 1:-1] = grid.reshape(side, side)
    rows = np.minimum(np.minimum(p[:-2], p[1:-1]), p[2:])
    return np.minimum(np.minimum(rows[:, :-2], rows[:, 1:-1]), rows[:, 2:]).ravel()


def ref_sensor_ground(lo_c: F32, side: int, cell: float, extent: float) -> float:
    centres = (np.arange(side, dtype=np.float32) + 0.5) * np.float32(cell) - np.float32(extent)
    d2 = centres[:, None] ** 2 + centres[None, :] ** 2
    ring = ((d2 >= 9.0) & (d2 <= 400.0)).ravel()
    vals = lo_c[ring]
    vals = vals[np.isfinite(vals)]
    return float(np.median(vals)) if vals.size else 0.0


class RefFeatures:
    """What the reference computes: matrix, rows, the windows and the row of every cell."""

    def __init__(self, matrix: F32, rows: Index, nbh: Any, rid: Index) -> None:
        self.matrix, self.rows, self.nbh, self.rid = matrix, rows, nbh, rid


def ref_compute_features(
    xyz: F32, physics: Any, grid: Grid | None, params: FeatureParams = DEFAULT_PARAMS,
    names: Sequence[str] = DEFAULT_FEATURES, phase: int = 0,
) -> RefFeatures:
    names = tuple(names)
    want = set(names)
    x = np.asarray(xyz)
    with np.errstate(invalid="ignore"):
        valid = physics.valid & np.isfinite(physics.intensity)
    nbh = ref_neighbourhood(x, physics.rng, valid, grid, params, phase)
    inner = nbh.inner
    rows = inner[nbh.rc[inner] > 0]
    pts = nbh.cells[rows]
    m = rows.size
    rid = np.full(nbh.cells.shape[0], m, dtype=np.intp)
    rid[rows] = np.arange(m, dtype=np.intp)

    def take(a: np.ndarray) -> F32:
        return np.take(a, pts).astype(np.float32, copy=False)

    px, py, z = take(x[:, 0]), take(x[:, 1]), take(x[:, 2])
    r = take(physics.rng)
    inten = take(physics.intensity)
    nrm = physics.normals
    nx, ny, nz = take(nrm[:, 0]), take(nrm[:, 1]), take(nrm[:, 2])
    bm = physics.beams
    nok = np.take(physics.normal_ok, pts).astype(np.float32)
    fm = np.empty((len(names), m), dtype=np.float32)
    cols = {nm: fm[i] for i, nm in enumerate(names)}
    zero, one = np.float32(0.0), np.float32(1.0)

    def out(name: str) -> F32:
        return cols[name] if name in cols else np.empty(m, dtype=np.float32)

    irr = np.maximum(inten, zero)
    irr *= r
    irr *= r
    irr += one
    log_irr = np.log(irr, out=out("log_irr"))
    cos_a = out("cos_incidence")
    np.multiply(nx, take(bm[:, 0]), out=cos_a)
    cos_a += ny * take(bm[:, 1])
    cos_a += nz * take(bm[:, 2])
    np.abs(cos_a, out=cos_a)
    np.minimum(cos_a, one, out=cos_a)
    cos_a *= nok
    if want & {"log_rho", "rho_defined"}:
        rho_ok = out("rho_defined")
        np.greater(r, np.float32(params.near_range_m), out=rho_ok)
        rho_ok *= nok
        c = np.maximum(cos_a, np.float32(math.cos(math.radians(params.alpha_max_deg))))
        c -= one
        c *= rho_ok
        c += one
        np.log(c, out=c)
        np.subtract(log_irr, c, out=out("log_rho"))
    if "normal_z" in cols:
        np.abs(nz, out=cols["normal_z"])
        cols["normal_z"] *= nok
    if "normal_ok" in cols:
        cols["normal_ok"][...] = nok
    if "sqrt_range" in cols:
        np.sqrt(r, out=cols["sqrt_range"])

    if want & set(FC.GROUND_FEATURES):
        e = params.ground_extent_m
        ix, iy, side_f = ref_grid_xy(px, py, params.fine_cell_m, e)
        kf, lo_f, hi_f = ref_cell_extremes(ix, iy, side_f, z)
        ratio = params.coarse_cell_m / params.fine_cell_m
        side = math.ceil(2 * e / params.coarse_cell_m)
        if ratio == int(ratio) and side_f == side * int(ratio):
            ix //= int(ratio)
            iy //= int(ratio)
        else:
            ix, iy, side = ref_grid_xy(px, py, params.coarse_cell_m, e)
        kc, lo_c, hi_c = ref_cell_extremes(ix, iy, side, z)
        for name, v in (("height_fine", z - lo_f[kf]), ("below_top_fine", hi_f[kf] - z),
                        ("height_coarse", z - ref_min3x3(lo_c, side)[kc]),
                        ("below_top_coarse", hi_c[kc] - z)):
            if name in cols:
                np.sqrt(np.maximum(v, zero, out=v), out=cols[name])
        if "height_above_sensor_ground" in cols:
            g0 = np.float32(ref_sensor_ground(lo_c, side, params.coarse_cell_m, e))
            np.subtract(z, g0, out=cols["height_above_sensor_ground"])

    if any(nm.startswith("win_") or nm in FC.SHAPE_FEATURES for nm in names):
        chans = [np.ones(m, np.float32), log_irr, log_irr * log_irr, z, z * z]
        if "win_range_std" in want:
            chans += [r, r * r]
        if "win_normal_coherence" in want:
            chans += [nx * nok, ny * nok, nz * nok, nok]
        if want & set(FC.SHAPE_FEATURES):
            chans += [px, py, px * px, px * py, px * z, py * py, py * z]
        ext = np.zeros((len(chans), m + 1), dtype=np.float32)
        for i, ch in enumerate(chans):
            ext[i, :m] = ch
        cells = np.take(ext, rid, axis=1)
        nbh.fill_padding(cells)
        s = np.take(nbh.window_sums(cells), rows, axis=1)
        cnt = s[0]
        inv = one / np.maximum(cnt, one)
        mean_i = s[1] * inv
        if "win_intensity_mean" in cols:
            cols["win_intensity_mean"][...] = mean_i
        if "win_intensity_std" in cols:
            v = s[2] * inv - mean_i * mean_i
            np.sqrt(np.maximum(v, zero, out=v), out=cols["win_intensity_std"])
        if "win_z_std" in cols:
            mz = s[3] * inv
            v = s[4] * inv - mz * mz
            np.sqrt(np.maximum(v, zero, out=v), out=v)
            v *= np.float32(100.0)
            np.sqrt(v, out=cols["win_z_std"])
        if "win_fill" in cols:
            np.multiply(cnt, np.float32(1.0 / nbh.window_size), out=cols["win_fill"])
        k = 5
        if "win_range_std" in want:
            mr = s[k] * inv
            sr = np.sqrt(np.maximum(s[k + 1] * inv - mr * mr, zero))
            cols["win_range_std"][...] = np.sqrt(100 * sr / np.maximum(r, np.float32(1e-3)))
            k += 2
        if "win_normal_coherence" in want:
            nn = np.maximum(s[k + 3], one)
            cols["win_normal_coherence"][...] = np.sqrt(
                s[k] * s[k] + s[k + 1] * s[k + 1] + s[k + 2] * s[k + 2]
            ) / nn
            k += 4
        if want & set(FC.SHAPE_FEATURES):
            mom = np.stack([s[k], s[k + 1], s[3], s[k + 2], s[k + 3], s[k + 4], s[k + 5],
                            s[k + 6], s[4]])
            lin, pla, sca = FC._eigen_shape(mom, inv, cnt >= 3)
            for name, v in (("linearity", lin), ("planarity", pla), ("scattering", sca)):
                if name in cols:
                    cols[name][...] = v
    return RefFeatures(np.ascontiguousarray(fm.T), rows, nbh, rid)


def ref_argmax_rows(scores: F32) -> Index:
    best = np.zeros(scores.shape[1], dtype=np.intp)
    top = scores[0].copy()
    for k in range(1, scores.shape[0]):
        better = scores[k] > top
        np.maximum(top, scores[k], out=top)
        best += (k - best) * better
    return best


def ref_smooth_labels(
    scores: F32, feats: RefFeatures, class_ids: tuple[int, ...], smoothing: SmoothingParams
) -> np.ndarray:
    nbh = feats.nbh
    ids = np.asarray(class_ids, dtype=np.uint32)

    def to_cells(per_row: F32) -> F32:
        ext = np.zeros((per_row.shape[0], feats.rows.size + 1), dtype=np.float32)
        ext[:, : feats.rows.size] = per_row
        cells = np.take(ext, feats.rid, axis=1)
        nbh.fill_padding(cells)
        return cells

    if smoothing.passes == 0:
        best = ref_argmax_rows(scores.T)
    else:
        cells = to_cells(scores.T)
        for i in range(smoothing.passes):
            if i:
                nbh.fill_padding(cells)
            cells = nbh.window_sums(cells, centre_weight=smoothing.centre_weight)
        best = ref_argmax_rows(np.take(cells, feats.rows, axis=1))
    ext = np.zeros(feats.rows.size + 1, dtype=np.uint32)
    ext[: feats.rows.size] = ids[best]
    cell_labels = np.take(ext, feats.rid)
    if isinstance(nbh, RefImage):
        return nbh.labels_to_points(cell_labels)
    # k-nearest-neighbour windows: every cell is its point
    out = np.asarray(cell_labels[: nbh.n_points], dtype=np.uint32).copy()
    out *= nbh.rc[: nbh.n_points] > 0
    return out


# ---------------------------------------------------------------------------- helpers
IDS = (3, 4, 17, 19, 31)


def physics_of(scan: Scan, profile: Any) -> ScanFeatures:
    return Segmenter(profile, GeometricAlpha(), None).features(scan, geometric_alpha=True)


def kitti(path: Path) -> Scan:
    rows = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return Scan(rows[:, :3], rows[:, 3])


def fake_scores(pf: PointFeatures, k: int = len(IDS), seed: int = 0) -> F32:
    """Class scores with structure (a linear map of the features) and random noise, so that
    the smoothing really changes labels."""
    g = np.random.default_rng(seed)
    w = g.normal(size=(pf.matrix.shape[1], k)).astype(np.float32)
    noise = g.normal(size=(pf.matrix.shape[0], k)).astype(np.float32)
    return np.ascontiguousarray(pf.matrix @ w + 2 * noise, dtype=np.float32)


def assert_same(
    xyz: F32, phys: Any, grid: Grid | None, params: FeatureParams = DEFAULT_PARAMS,
    names: Sequence[str] = DEFAULT_FEATURES, phase: int = 0,
    scores: F32 | None = None, smoothings: Sequence[SmoothingParams] = (SmoothingParams(),),
    ids: tuple[int, ...] = IDS,
) -> PointFeatures:
    """Served features and smoothing = reference, bit for bit; returns the served features."""
    pf = compute_features(xyz, phys, grid, params, names, phase=phase)
    ref = ref_compute_features(xyz, phys, grid, params, names, phase)
    np.testing.assert_array_equal(pf.rows, ref.rows)
    np.testing.assert_array_equal(pf.points, ref.nbh.cells[ref.rows])
    assert pf.matrix.flags.c_contiguous and pf.matrix.dtype == np.float32
    np.testing.assert_array_equal(pf.matrix, ref.matrix)
    np.testing.assert_array_equal(pf.matrix.view(np.uint32), ref.matrix.view(np.uint32))
    sc = fake_scores(pf) if scores is None else scores
    for sm in smoothings:
        got = smooth_labels(sc, pf, ids, sm)
        exp = ref_smooth_labels(sc, ref, ids, sm)
        np.testing.assert_array_equal(got, exp)
    return pf


ALL_SMOOTHINGS = (
    SmoothingParams(passes=0), SmoothingParams(), SmoothingParams(passes=3, centre_weight=0.0),
)


# ---------------------------------------------------------------------------- simulated
@pytest.fixture(scope="module")
def organised() -> tuple[Scan, ScanFeatures]:
    sim = simulate(default_scene(), gain=OUSTER_LIKE_GAIN, noise_range_m=0.02, seed=3,
                   noise_intensity=0.05)
    return sim.scan, physics_of(sim.scan, OS1)


@pytest.fixture(scope="module")
def projected() -> tuple[Scan, ScanFeatures]:
    u = unorganised(simulate(default_scene(), rows=32, cols=1800, gain=OUSTER_LIKE_GAIN,
                             noise_range_m=0.02, elevation_deg=(-25.0, 15.0), seed=4))
    return u.scan, physics_of(u.scan, VLP)


def test_simulated_organised_scan_default_features(organised: Any) -> None:
    scan, phys = organised
    assert phys.grid is not None
    pf = assert_same(scan.xyz, phys, phys.grid, smoothings=ALL_SMOOTHINGS)
    assert pf.matrix.shape[0] > 20000


def test_simulated_organised_scan_every_feature_and_phase(organised: Any) -> None:
    scan, phys = organised
    for phase in phases(phys.grid, FeatureParams()):
        assert_same(scan.xyz, phys, phys.grid, names=FEATURE_NAMES, phase=phase,
                    smoothings=(SmoothingParams(passes=2),))


@pytest.mark.parametrize(
    "params",
    [
        FeatureParams(half_rows=0, half_cols=3, target_cols=2048),  # stride 1, no vertical
        FeatureParams(half_rows=3, half_cols=0, target_cols=1024, max_range_jump=0.3),
        FeatureParams(fine_cell_m=1.5, coarse_cell_m=5.0, ground_extent_m=50.0),  # no blocks
        FeatureParams(half_rows=1, half_cols=2, target_cols=256, near_range_m=0.0),
    ],
)
def test_simulated_scans_other_parameters(organised: Any, projected: Any,
                                          params: FeatureParams) -> None:
    scan, phys = organised
    assert_same(scan.xyz, phys, phys.grid, params, FEATURE_NAMES, smoothings=ALL_SMOOTHINGS)
    scan, phys = projected
    assert_same(scan.xyz, phys, None, params, FEATURE_NAMES,
                smoothings=(SmoothingParams(passes=2, centre_weight=3.0),))


def test_simulated_projected_scan(projected: Any) -> None:
    scan, phys = projected
    assert phys.grid is None
    for phase in range(PROJECTION_PHASES):
        assert_same(scan.xyz, phys, None, names=DEFAULT_FEATURES, phase=phase,
                    smoothings=ALL_SMOOTHINGS)
    assert_same(scan.xyz, phys, None, names=FEATURE_NAMES)


def test_simulated_knn_windows(projected: Any) -> None:
    scan, phys = projected
    params = FeatureParams(unorganised="knn")
    assert_same(scan.xyz, phys, None, params, FEATURE_NAMES, smoothings=ALL_SMOOTHINGS)


def test_feature_subsets_in_any_order(organised: Any) -> None:
    scan, phys = organised
    for names in (("win_fill",), ("log_rho", "height_coarse"),
                  ("scattering", "log_irr", "below_top_fine", "win_normal_coherence"),
                  tuple(reversed(FEATURE_NAMES))):
        assert_same(scan.xyz, phys, phys.grid, names=names, smoothings=())


def test_best_class_is_numpy_argmax() -> None:
    g = np.random.default_rng(0)
    scores = g.random((6, 1000)).astype(np.float32)
    scores[:, :10] = 0.5  # ties: the first row wins
    ids = (7, 3, 9, 1, 4, 2)
    np.testing.assert_array_equal(best_class(scores, ids),
                                  np.asarray(ids, np.uint32)[np.argmax(scores, axis=0)])
    np.testing.assert_array_equal(best_class(scores, ids),
                                  np.asarray(ids, np.uint32)[ref_argmax_rows(scores)])
    strided = np.asfortranarray(scores)  # any strides
    np.testing.assert_array_equal(best_class(strided, ids), best_class(scores, ids))


def test_window_sums_equal_the_reference_on_random_channels(organised: Any) -> None:
    """Any channel values (negative, large, NaN in empty cells) on every cell, padding too."""
    scan, phys = organised
    pf = compute_features(scan.xyz, phys, phys.grid)
    ref = ref_compute_features(scan.xyz, phys, phys.grid)
    g = np.random.default_rng(5)
    ch = (g.normal(size=(3, pf.row_of_cell.size)) * 1e3).astype(np.float32)
    ch[:, pf.neighbourhood.rc == 0] = np.nan  # gated out everywhere but where they are
    for cw in (0.0, 1.0, 2.5):
        got = pf.neighbourhood.window_sums(ch, centre_weight=cw)
        exp = ref.nbh.window_sums(ch, centre_weight=cw)
        np.testing.assert_array_equal(got, exp)


# ---------------------------------------------------------------------------- real scans
def real_scan_same(scan: Scan, profile: str, organised: bool) -> None:
    if not (STORE / profile / "ACTIVE").exists():
        pytest.skip("the repository model store is not built (make model-store)")
    seg = Segmenter.from_dir(STORE / profile / str(ModelStore(STORE).active_version(profile)))
    assert seg.fused is not None
    clf = seg.fused
    phys = seg.features(scan, geometric_alpha=True)
    assert (phys.grid is not None) == organised
    pf = compute_features(scan.xyz, phys, phys.grid, clf.params, clf.names)
    logits = clf.model.predict_logits(pf.matrix)
    assert_same(scan.xyz, phys, phys.grid, clf.params, clf.names, scores=logits,
                smoothings=(clf.smoothing, SmoothingParams(passes=0),
                            SmoothingParams(passes=2, centre_weight=1.0)),
                ids=clf.class_ids)
    # the served classifier (the same code) labels every valid point
    labels, _, _ = clf.predict(scan.xyz, phys, phys.grid)
    ref = ref_compute_features(scan.xyz, phys, phys.grid, clf.params, clf.names)
    np.testing.assert_array_equal(
        labels, ref_smooth_labels(logits, ref, clf.class_ids, clf.smoothing)
    )
    assert np.count_nonzero(labels) == np.count_nonzero(phys.valid)
    for phase in phases(phys.grid, clf.params):
        assert_same(scan.xyz, phys, phys.grid, clf.params, FEATURE_NAMES, phase=phase,
                    smoothings=())


@pytest.mark.data
def test_real_os1_scan(rellis_os1: tuple[Path, Path]) -> None:
    real_scan_same(kitti(rellis_os1[0]), "ouster-os1-64", organised=True)


@pytest.mark.data
def test_real_vlp_scan(rellis_vlp: tuple[Path, Path]) -> None:
    real_scan_same(kitti(rellis_vlp[0]), "velodyne-vlp32c", organised=False)


# ---------------------------------------------------------------------------- new kernels
def test_projection_beam_search_is_numpy_searchsorted() -> None:
    """project_cells' beam rows: numpy's searchsorted (left side, NaN after everything),
    including values on, below and above the bounds."""
    from app.pipeline.kernels import features as kern

    bounds = np.array([-10.0, -5.0, -5.0, 0.0, 2.5], dtype=np.float32)
    elev = np.array([-20, -10, -7, -5, -4.9, 0, 1, 2.5, 3, 90, np.nan, -np.inf, np.inf],
                    dtype=np.float32)
    u = elev.size
    n = u + 3  # three points not projected
    use = np.arange(3, n, dtype=np.intp)
    wr, pr, pc = 64, 2, 2
    h = bounds.size + 1
    lay = FN._ProjectedLayout(h, wr, pr, pc, np.empty(n, np.intp))
    az = np.linspace(-np.pi, np.pi, u, endpoint=False).astype(np.float32)
    r_ext = np.arange(1, n + 2, dtype=np.float32)
    r_ext[n] = 0
    cell_of = np.empty(n, np.intp)
    cells = np.empty(lay.total, np.intp)
    rc = np.empty(lay.total, np.float32)
    shift, scale = np.float32(np.pi), np.float32(wr / (2 * np.pi))
    kern.project_cells(use, elev, bounds, az, float(shift), float(scale), wr, pr, pc,
                       lay.pad, lay.canon, r_ext, cell_of, cells, rc)
    rows = bounds.size - np.searchsorted(bounds, elev)
    cols = ((az + shift) * scale).astype(np.intp) % wr
    wp = wr + 2 * pc
    exp_cell = (rows + pr) * wp + pc + cols
    np.testing.assert_array_equal(cell_of[3:], exp_cell)
    np.testing.assert_array_equal(cell_of[:3], -1)
    exp_cells = np.full(lay.total, n, dtype=np.intp)
    exp_cells[exp_cell] = use
    exp_cells[lay.pad] = exp_cells[lay.canon[lay.pad]]
    np.testing.assert_array_equal(cells, exp_cells)
    np.testing.assert_array_equal(rc, r_ext[exp_cells])


def test_valid_points_clip_like_numpy() -> None:
    from app.pipeline.kernels import features as kern

    g = np.random.default_rng(2)
    xyz4 = g.normal(size=(500, 4)).astype(np.float32)
    xyz = xyz4[:, :3]  # strided, like a KITTI scan's view
    r_ext = np.zeros(501, np.float32)
    r_ext[:500] = np.abs(g.normal(size=500)).astype(np.float32)  # often < |z|: clipped
    r_ext[::7] = 0
    xyz4[5, 2] = np.nan
    use = np.empty(500, np.intp)
    p = np.empty((3, 500), np.float32)
    s = np.empty(500, np.float32)
    u = kern.valid_points(xyz, r_ext, use, p, s)
    exp_use = np.flatnonzero(r_ext[:500] > 0)
    assert u == exp_use.size
    np.testing.assert_array_equal(use[:u], exp_use)
    np.testing.assert_array_equal(p[:, :u], xyz[exp_use].T)
    exp = np.clip(xyz[exp_use, 2] / r_ext[exp_use], -1.0, 1.0)
    np.testing.assert_array_equal(s[:u].view(np.uint32), exp.view(np.uint32))


def test_window_labels_are_argmax_of_window_sums(organised: Any, projected: Any) -> None:
    for (scan, phys), params in ((organised, DEFAULT_PARAMS), (projected, DEFAULT_PARAMS),
                                 (projected, FeatureParams(unorganised="knn"))):
        pf = compute_features(scan.xyz, phys, phys.grid, params)
        nbh = pf.neighbourhood
        cells = pf.to_cells(fake_scores(pf).T)
        for cw in (0.0, 2.0):
            got = nbh.window_labels(cells, pf.rows, np.asarray(IDS, np.uint32), cw)
            sums = np.take(nbh.window_sums(cells, cw), pf.rows, axis=1)
            np.testing.assert_array_equal(got, np.asarray(IDS, np.uint32)[ref_argmax_rows(sums)])


def test_scratch_reuse_never_leaks_into_results(organised: Any, projected: Any) -> None:
    """Results that escape do not alias the reused scratch: featurising other scans
    afterwards (also from other threads at the same time) leaves them unchanged."""
    from concurrent.futures import ThreadPoolExecutor

    scans = [(organised[0].xyz, organised[1], organised[1].grid),
             (projected[0].xyz, projected[1], None)]
    first = [compute_features(x, ph, gr) for x, ph, gr in scans]
    kept = [pf.matrix.copy() for pf in first]
    labels = [smooth_labels(fake_scores(pf), pf, IDS, SmoothingParams()) for pf in first]
    with ThreadPoolExecutor(4) as ex:
        again = list(ex.map(lambda i: compute_features(*scans[i % 2]), range(8)))
        relab = list(ex.map(
            lambda i: smooth_labels(fake_scores(again[i]), again[i], IDS, SmoothingParams()),
            range(8)))
    for i, pf in enumerate(again):
        np.testing.assert_array_equal(pf.matrix, kept[i % 2])
        np.testing.assert_array_equal(relab[i], labels[i % 2])
    for pf, mat in zip(first, kept, strict=True):
        np.testing.assert_array_equal(pf.matrix, mat)
        assert not np.shares_memory(pf.matrix, again[0].matrix)
