"""The compiled grid check statistics (app/pipeline/kernels/checks.pyx) against the numpy
form the service used before (kept here as the reference)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from app.pipeline.geometry import grid_is_plausible
from app.pipeline.geometry.estimate import grid_sample, rows_form_image
from app.pipeline.geometry.stagger import _row_medians
from app.pipeline.kernels.checks import row_elevation_medians, sweep_coherence
from app.scan import Grid
from tests.conftest import RELLIS_OS1_SCAN
from tests.simulator import default_scene, simulate

F32 = npt.NDArray[np.float32]


def ref_row_stats(xyz: F32, grid: Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    stride = max(1, grid.cols // 128)
    sub = grid.to_image(xyz)[:, ::stride].astype(np.float64)
    with np.errstate(invalid="ignore"):
        r = np.sqrt(np.einsum("...i,...i->...", sub, sub))
        v = np.isfinite(r) & (r > 0)
        el = np.arcsin(np.clip(np.where(v, sub[..., 2] / np.where(v, r, 1.0), 0.0), -1, 1))
    med, counts = _row_medians(el, v)
    spread, _ = _row_medians(np.abs(el - med[:, None]), v)
    return med, spread, counts


def served_row_stats(xyz: F32, grid: Grid) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    med = np.empty(grid.rows)
    spread = np.empty(grid.rows)
    counts = np.empty(grid.rows, dtype=np.int64)
    row_elevation_medians(xyz, grid_sample(grid), med, spread, counts)
    return med, spread, counts


def scans() -> list[tuple[str, F32]]:
    out = [("sim", simulate(default_scene(), seed=1).scan.xyz)]
    for path in (RELLIS_OS1_SCAN,):
        if path.exists():
            out.append(("rellis", np.fromfile(path, "<f4").reshape(-1, 4)[:, :3]))
    return out


@pytest.mark.parametrize("order", ["column-major", "beam-major"])
@pytest.mark.parametrize("rows,cols", [(64, 2048), (128, 1024), (32, 4096), (64, 1024)])
def test_row_stats_equal_the_numpy_form(order: str, rows: int, cols: int) -> None:
    g = np.random.default_rng(rows + cols)
    for name, xyz in scans():
        x = xyz.copy()
        if len(x) != rows * cols:
            x = np.resize(x, (rows * cols, 3))
        x[g.choice(len(x), 500)] = np.nan
        x[g.choice(len(x), 500)] = np.inf
        x[g.choice(len(x), 500)] = 0.0
        grid = Grid(rows, cols, order)  # type: ignore[arg-type]
        for got, want in zip(served_row_stats(x, grid), ref_row_stats(x, grid), strict=True):
            # glibc asin and numpy's float64 arcsin may differ in the last bit of an
            # elevation (~1e-17 rad): deviations of exact simulated rows (~1e-9) show it.
            np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15, equal_nan=True,
                                       err_msg=name)


def test_plausibility_decisions_are_unchanged() -> None:
    xyz = simulate(default_scene(), seed=3).scan.xyz
    good = Grid(64, 2048, "column-major")
    assert grid_is_plausible(xyz, good)
    assert not grid_is_plausible(xyz, Grid(64, 2048, "beam-major"))
    assert not grid_is_plausible(xyz[::-1].copy(), good)
    empty_rows = xyz.copy()
    empty_rows[:] = 0.0
    assert not grid_is_plausible(empty_rows, good)
    m, s, c = served_row_stats(empty_rows, good)
    assert (c == 0).all() and np.isnan(m).all() and np.isnan(s).all()


def full_check(xyz: F32, grid: Grid) -> bool:
    """grid_is_plausible's rule on every row (no early stop), as the service had it."""
    return rows_form_image(*served_row_stats(xyz, grid))


@pytest.mark.parametrize("order", ["column-major", "beam-major"])
@pytest.mark.parametrize("rows,cols", [(64, 2048), (128, 1024), (32, 4096), (16, 8192)])
def test_stopping_at_the_first_rising_row_keeps_every_decision(
    order: str, rows: int, cols: int
) -> None:
    g = np.random.default_rng(7)
    for name, xyz in scans():
        assert len(xyz) == rows * cols
        grid = Grid(rows, cols, order)  # type: ignore[arg-type]
        variants = {"as is": xyz, "reversed": xyz[::-1].copy(),
                    "rows swapped": grid.to_flat(grid.to_image(xyz)[::-1]),
                    "shuffled": xyz[g.permutation(len(xyz))]}
        for what, x in variants.items():
            assert grid_is_plausible(x, grid) == full_check(x, grid), (name, what)


def test_stopping_reports_the_rows_measured() -> None:
    xyz = simulate(default_scene(), seed=3).scan.xyz
    grid = Grid(64, 2048, "column-major")
    med, spread = np.empty(64), np.empty(64)
    counts = np.empty(64, dtype=np.int64)
    idx = grid_sample(grid)
    assert row_elevation_medians(xyz, idx, med, spread, counts, 0.0, 4) == 64
    upside_down = np.ascontiguousarray(idx[::-1])
    assert row_elevation_medians(xyz, upside_down, med, spread, counts, 0.0, 4) == 2


def test_row_elevations_equal_the_numpy_form() -> None:
    """structure.row_elevations (compiled) against the numpy form it replaced."""
    from app.sensors.structure import ROW_MIN_RANGE_M, row_elevations

    def numpy_form(xyz: F32, grid: Grid) -> np.ndarray:
        stride = max(1, grid.cols // 128)
        img = grid.to_image(np.asarray(xyz))[:, ::stride].astype(np.float64)
        with np.errstate(invalid="ignore", over="ignore"):
            r = np.sqrt(np.sum(img * img, axis=2))
            el = np.degrees(np.arcsin(np.clip(img[..., 2] / np.where(r > 0, r, np.nan), -1, 1)))
        el[~(np.isfinite(r) & (r > ROW_MIN_RANGE_M))] = np.nan
        out = np.full(grid.rows, np.nan)
        have = np.isfinite(el).sum(axis=1) >= 2
        out[have] = np.nanmedian(el[have], axis=1)
        return out

    g = np.random.default_rng(3)
    for name, xyz in scans():
        x = xyz.copy()
        x[g.choice(len(x), 2000)] = np.nan
        x[: len(x) // 3] *= 0.01  # a third of the points within 2 m: left out
        for grid in (Grid(64, 2048, "column-major"), Grid(128, 1024, "beam-major")):
            np.testing.assert_allclose(row_elevations(x, grid), numpy_form(x, grid),
                                       rtol=1e-12, atol=1e-12, equal_nan=True, err_msg=name)
        dark = np.zeros_like(x)
        dark[0] = (10, 0, 1)  # one return: no row has two
        assert np.isnan(row_elevations(dark, Grid(64, 2048, "column-major"))).all()


def test_sweep_coherence_equals_the_numpy_form() -> None:
    """The compiled sweep against the same sums in numpy complex arithmetic, on scans in and
    out of column order, with NaN, infinite and near points among the samples."""
    from app.pipeline.geometry.estimate import _SWEEP_MIN_RANGE_M, _column_angles

    def numpy_form(xyz: F32, grid: Grid) -> tuple[float, int]:
        stride = max(1, grid.cols // 128)
        img = grid.to_image(np.asarray(xyz))[:, ::stride].astype(np.float64)
        with np.errstate(invalid="ignore", over="ignore"):
            z = img[..., 0] + 1j * img[..., 1]
            mag = np.abs(z)
            use = np.isfinite(mag) & (mag > _SWEEP_MIN_RANGE_M)
        u = z[use] / mag[use]
        phi = 2 * np.pi * np.arange(0, grid.cols, stride) / grid.cols
        turn = np.broadcast_to(np.exp(1j * phi), use.shape)[use]
        n = int(use.sum())
        return max(abs((u * turn).sum()), abs((u / turn).sum())) / n, n

    g = np.random.default_rng(5)
    for name, xyz in scans():
        x = xyz.copy()
        x[g.choice(len(x), 2000)] = np.nan
        x[g.choice(len(x), 50)] = np.inf
        x[: len(x) // 5] *= 0.05  # near points: left out
        for grid in (Grid(64, 2048, "column-major"), Grid(128, 1024, "beam-major")):
            for label, pts in (("ordered", x), ("permuted", x[g.permutation(len(x))])):
                got = sweep_coherence(pts, grid_sample(grid), *_column_angles(grid.cols),
                                      _SWEEP_MIN_RANGE_M)
                want = numpy_form(pts, grid)
                assert got[1] == want[1], (name, grid, label)
                np.testing.assert_allclose(got[0], want[0], rtol=1e-9, err_msg=f"{name} {label}")
    dark = np.zeros((64 * 2048, 3), np.float32)
    coherence, n = sweep_coherence(dark, grid_sample(Grid(64, 2048)), *_column_angles(2048), 1.0)
    assert n == 0 and np.isnan(coherence)
    with pytest.raises(ValueError, match="one value per sampled column"):
        sweep_coherence(dark, grid_sample(Grid(64, 2048)), *_column_angles(100), 1.0)
