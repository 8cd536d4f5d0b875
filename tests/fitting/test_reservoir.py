"""Bottom-k row samples: bounded, exact under any split and merge order, reproducible."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import InvalidParameter
from app.fitting.reservoir import RowSample, row_keys


def _batch(seed: int, n: int, n_subsets: int = 3) -> tuple[np.ndarray, ...]:
    gen = np.random.default_rng(seed)
    x = gen.normal(size=(n, 4)).astype(np.float32)
    y = gen.choice([3, 4, 17], size=n, p=[0.6, 0.3, 0.1]).astype(np.int64)
    keys = row_keys(f"scan-{seed}", 0, 0, n)
    member = gen.integers(0, 2 ** n_subsets, size=n).astype(np.uint32)
    return x, y, keys, member


def _one(batches: list[tuple[np.ndarray, ...]], cap: int) -> RowSample:
    x, y, k, m = (np.concatenate(parts) for parts in zip(*batches, strict=True))
    return RowSample.of_rows(cap, 3, x, y, k, m)


def test_any_split_and_merge_order_gives_the_sample_of_all_rows() -> None:
    batches = [_batch(s, n) for s, n in enumerate([500, 80, 1200, 3, 640])]
    whole = _one(batches, cap=150)
    parts = [RowSample.of_rows(150, 3, *b) for b in batches]
    forward = RowSample.empty(150, 3, 4)
    for p in parts:
        forward.merge(p)
    backward = RowSample.empty(150, 3, 4).merge(*reversed([RowSample.of_rows(150, 3, *b)
                                                          for b in batches]))
    for s in range(3):
        xw, yw = whole.subset(s)
        for other in (forward, backward):
            xo, yo = other.subset(s)
            np.testing.assert_array_equal(yo, yw)
            np.testing.assert_array_equal(xo, xw)
        assert whole.seen_counts(s) == forward.seen_counts(s) == backward.seen_counts(s)


def test_each_subset_keeps_the_capacity_smallest_keys_per_class() -> None:
    x, y, keys, member = _batch(1, 5000)
    sample = RowSample.of_rows(100, 3, x, y, keys, member)
    for s in range(3):
        xs, ys = sample.subset(s)
        inside = (member >> s) & 1 == 1
        for c in (3, 4, 17):
            rows = np.flatnonzero(inside & (y == c))
            expect = rows[np.argsort(keys[rows])][:100]
            assert int((ys == c).sum()) == min(100, rows.size)
            np.testing.assert_array_equal(np.sort(xs[ys == c][:, 0]), np.sort(x[expect, 0]))
            assert sample.seen_counts(s)[c] == rows.size
    # stored once even when several subsets keep a row: at most cap x classes x subsets
    assert sample.y.size <= 100 * 3 * 3


def test_keys_depend_on_content_seed_and_grouping_only() -> None:
    np.testing.assert_array_equal(row_keys("abc", 0, 1, 10), row_keys("abc", 0, 1, 10))
    assert not np.array_equal(row_keys("abc", 0, 1, 10), row_keys("abd", 0, 1, 10))
    assert not np.array_equal(row_keys("abc", 0, 1, 10), row_keys("abc", 1, 1, 10))
    assert not np.array_equal(row_keys("abc", 0, 1, 10), row_keys("abc", 0, 2, 10))
    k = row_keys("abc", 0, 0, 100_000)
    assert np.unique(k).size == k.size


def test_round_trip_through_arrays() -> None:
    sample = RowSample.of_rows(50, 3, *_batch(4, 900))
    back = RowSample.from_arrays(sample.to_arrays("p_"), "p_")
    for s in range(3):
        np.testing.assert_array_equal(back.subset(s)[0], sample.subset(s)[0])
        assert back.seen_counts(s) == sample.seen_counts(s)


def test_shapes_are_checked() -> None:
    x, y, k, m = _batch(0, 10)
    with pytest.raises(InvalidParameter):
        RowSample.of_rows(5, 3, x, y[:-1], k, m)
    with pytest.raises(InvalidParameter):
        RowSample.of_rows(5, 2, x, y, k, m | np.uint32(4))  # a bit beyond 2 subsets
    with pytest.raises(InvalidParameter):
        RowSample.empty(5, 3, 4).merge(RowSample.empty(6, 3, 4))
    with pytest.raises(InvalidParameter):
        RowSample.empty(0, 3, 4)
