"""The structure measurement counts exactly the points with a finite range > 0, without
computing the ranges."""

from __future__ import annotations

import numpy as np

from app.pipeline.kernels.checks import count_returns
from app.sensors.structure import _ranges


def test_returns_are_the_points_with_a_finite_positive_range() -> None:
    gen = np.random.default_rng(0)
    xyz = gen.normal(size=(20_000, 3)).astype(np.float32)
    xyz[::7] = 0  # no return
    xyz[1::11, 1] = np.nan
    xyz[2::13, 2] = np.inf
    xyz[3::17] = np.float32(3e38)  # squares overflow float32, not float64
    xyz[4::19] = (np.float32(1e-45), 0, 0)  # a subnormal coordinate is still a return
    xyz[5::23] = (0, -0.0, np.float32(-1e-45))
    r = _ranges(xyz)
    expect = np.isfinite(r) & (r > 0)
    assert count_returns(xyz) == int(expect.sum())
    assert 0 < expect.sum() < len(xyz)
    # A strided view (the xyz columns of an (N, 4) file) counts the same.
    wide = np.zeros((len(xyz), 4), np.float32)
    wide[:, :3] = xyz
    assert count_returns(wide[:, :3]) == int(expect.sum())
    assert count_returns(np.zeros((0, 3), np.float32)) == 0
