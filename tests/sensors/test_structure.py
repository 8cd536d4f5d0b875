"""The structure measurement's return mask is exactly "finite range > 0" without the ranges."""

from __future__ import annotations

import numpy as np

from app.sensors.structure import _has_return, _ranges


def test_returns_are_the_points_with_a_finite_positive_range() -> None:
    gen = np.random.default_rng(0)
    xyz = gen.normal(size=(20_000, 3)).astype(np.float32)
    xyz[::7] = 0  # no return
    xyz[1::11, 1] = np.nan
    xyz[2::13, 2] = np.inf
    xyz[3::17] = np.float32(3e38)  # squares overflow float32, not float64
    xyz[4::19] = (np.float32(1e-45), 0, 0)  # a subnormal coordinate is still a return
    r = _ranges(xyz)
    expect = np.isfinite(r) & (r > 0)
    np.testing.assert_array_equal(_has_return(xyz), expect)
    assert 0 < expect.sum() < len(xyz)
