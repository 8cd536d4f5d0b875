"""The compiled grid check statistics (app/pipeline/kernels/checks.pyx) against the numpy
form the service used before (kept here as the reference)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import pytest

from app.pipeline.geometry import grid_is_plausible
from app.pipeline.geometry.estimate import _grid_sample
from app.pipeline.geometry.stagger import _row_medians
from app.pipeline.kernels.checks import row_elevation_medians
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
    row_elevation_medians(xyz, _grid_sample(grid), med, spread, counts)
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
