"""Mergeable statistics: exact maxima/counts, exact merges, JSON round trips."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter
from app.fitting.stats import ClassHistograms, RangeBinnedMax, class_index, log_edges


def _random_points(seed: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    values = rng.uniform(0, 800, n).astype(np.float32)
    ranges = rng.uniform(-1, 70, n).astype(np.float32)  # some below 0 and beyond r_max
    labels = rng.choice(np.array([0, 3, 4, 17, 19, 31, 99], dtype=np.uint32), n)
    values[rng.random(n) < 0.01] = np.nan
    return values, ranges, labels


def test_class_index_maps_ids_and_rejects_others() -> None:
    labels = np.array([3, 4, 0, 31, 2**31 + 3, 17, 4], dtype=np.uint32)
    idx = class_index(labels, (31, 3, 4, 17))
    assert idx.tolist() == [1, 2, -1, 0, -1, 3, 2]


def test_range_binned_max_hand_example() -> None:
    s = RangeBinnedMax(0.5, 2.0, {"grass": 3, "tree": 4})
    assert s.n_bins == 4
    np.testing.assert_array_equal(s.centers, [0.25, 0.75, 1.25, 1.75])
    values = np.array([10, 20, 5, 7, 100, 1, 50, np.nan, 8], dtype=np.float32)
    rng = np.array([0.1, 0.4, 0.5, 0.99, 1.2, 1.9, 2.0, 0.3, 0.6], dtype=np.float32)
    labels = np.array([3, 3, 3, 4, 17, 4, 3, 3, 4], dtype=np.uint32)
    s.update(values, rng, labels)
    # grass: bin0 {10, 20} (NaN ignored), bin1 {5} (0.5 is the start of bin 1); 2.0 is outside
    np.testing.assert_array_equal(s.maxima(3), [20, 5, np.nan, np.nan])
    np.testing.assert_array_equal(s.class_counts(3), [2, 1, 0, 0])
    # tree: bin1 {7, 8}, bin3 {1}; class 17 is not binned
    np.testing.assert_array_equal(s.maxima(4), [np.nan, 8, np.nan, 1])
    np.testing.assert_array_equal(s.counts, [[2, 1, 0, 0], [0, 2, 0, 1]])
    np.testing.assert_allclose(s.argmax_ranges(3), [0.4, 0.5, np.nan, np.nan], rtol=1e-7)
    np.testing.assert_allclose(s.argmax_ranges(4), [np.nan, 0.6, np.nan, 1.9], rtol=1e-7)
    # a tie with the current maximum keeps the nearer point; a new maximum moves it
    s.update(np.array([20.0, 20.0, 9.0]), np.array([0.05, 0.45, 0.55]), np.array([3, 3, 4]))
    np.testing.assert_allclose(s.argmax_ranges(3)[:2], [0.05, 0.5], rtol=1e-7)
    np.testing.assert_allclose(s.argmax_ranges(4)[1], 0.55, rtol=1e-7)
    with pytest.raises(InvalidParameter, match="17"):
        s.maxima(17)


def test_range_binned_max_merge_equals_concatenated_update() -> None:
    v, r, lab = _random_points(0, 30_000)
    whole = RangeBinnedMax(0.5, 60.0, [3, 4, 17, 19, 31]).update(v, r, lab)
    parts = [RangeBinnedMax(0.5, 60.0, [3, 4, 17, 19, 31]) for _ in range(3)]
    cuts = [0, 7_000, 7_001, 30_000]
    for p, a, b in zip(parts, cuts[:-1], cuts[1:], strict=True):
        p.update(v[a:b], r[a:b], lab[a:b])
    before = parts[0].counts, parts[0].all_maxima
    merged = parts[0].merge(parts[1]).merge(parts[2])
    np.testing.assert_array_equal(merged.all_maxima, whole.all_maxima)  # NaN == NaN here
    np.testing.assert_array_equal(merged.counts, whole.counts)
    for c in (3, 4, 17, 19, 31):
        np.testing.assert_array_equal(merged.argmax_ranges(c), whole.argmax_ranges(c))
    # merging in the other order gives the same statistic
    rev = parts[2].merge(parts[1]).merge(parts[0])
    np.testing.assert_array_equal(rev.all_maxima, whole.all_maxima)
    np.testing.assert_array_equal(rev.argmax_ranges(4), whole.argmax_ranges(4))
    kept = np.isin(lab, [3, 4, 17, 19, 31]) & (r >= 0) & (r < 60) & np.isfinite(v)
    assert whole.counts.sum() == kept.sum()
    # merge returns a new statistic and leaves its inputs alone
    np.testing.assert_array_equal(parts[0].counts, before[0])
    np.testing.assert_array_equal(parts[0].all_maxima, before[1])


def test_range_binned_max_json_round_trip() -> None:
    v, r, lab = _random_points(1, 5_000)
    s = RangeBinnedMax(1.0, 60.0, {"grass": 3, "tree": 4}).update(v, r, lab)
    text = json.dumps(s.to_dict(), allow_nan=False)  # JSON-safe: no NaN/inf tokens
    back = RangeBinnedMax.from_dict(json.loads(text))
    np.testing.assert_array_equal(back.all_maxima, s.all_maxima)
    np.testing.assert_array_equal(back.counts, s.counts)
    np.testing.assert_array_equal(back.argmax_ranges(4), s.argmax_ranges(4))
    assert back.class_ids == (3, 4) and back.bin_width_m == 1.0 and back.n_bins == 60


def test_range_binned_max_rejects_bad_input() -> None:
    s = RangeBinnedMax(1.0, 10.0, [3])
    with pytest.raises(BadInput):
        s.update(np.zeros(3), np.zeros(2), np.zeros(3, dtype=np.uint32))
    with pytest.raises(BadInput):
        s.update(np.zeros(3), np.zeros(3), np.zeros(3, dtype=np.float32))
    with pytest.raises(InvalidParameter):
        RangeBinnedMax(0.0, 10.0, [3])
    with pytest.raises(InvalidParameter):
        s.merge(RangeBinnedMax(0.5, 10.0, [3]))
    with pytest.raises(BadInput):
        RangeBinnedMax.from_dict({"kind": "range_binned_max", "bin_width_m": 1.0})
    bad = s.to_dict()
    bad["counts"] = [[1, 2]]
    with pytest.raises(BadInput):
        RangeBinnedMax.from_dict(bad)


def test_class_histograms_match_numpy_histogram() -> None:
    rng = np.random.default_rng(2)
    values = np.exp(rng.uniform(np.log(50), np.log(2e7), 20_000))
    labels = rng.choice(np.array([3, 4, 5], dtype=np.uint32), values.size)
    edges = log_edges(1e2, 1e7, 64)
    h = ClassHistograms(edges, {"grass": 3, "tree": 4}).update(values, labels)
    for c in (3, 4):
        v = values[labels == c]
        expected, _ = np.histogram(v, bins=edges)
        np.testing.assert_array_equal(h.counts(c), expected)
        assert h.outside(c) == int(((v < edges[0]) | (v > edges[-1])).sum())
        assert h.total(c) == expected.sum()


def test_class_histograms_edges_and_non_finite() -> None:
    h = ClassHistograms([1.0, 2.0, 4.0], [3])
    h.update(np.array([1.0, 1.999, 2.0, 4.0, 4.0001, 0.5, np.nan, np.inf]), np.full(8, 3))
    assert h.counts(3).tolist() == [2, 2]  # right edge 4.0 belongs to the last bin
    assert h.outside(3) == 2  # 4.0001 and 0.5; NaN and +inf are not values at all
    with pytest.raises(InvalidParameter):
        ClassHistograms([1.0, 1.0, 2.0], [3])


def test_class_histograms_merge_and_json_round_trip() -> None:
    rng = np.random.default_rng(3)
    values = rng.lognormal(9, 1, 10_000)
    labels = rng.choice(np.array([3, 4, 17], dtype=np.uint32), values.size)
    whole = ClassHistograms(log_edges(1e2, 1e7, 128), [3, 4, 17]).update(values, labels)
    a = ClassHistograms(log_edges(1e2, 1e7, 128), [3, 4, 17]).update(values[:3333], labels[:3333])
    b = ClassHistograms(log_edges(1e2, 1e7, 128), [3, 4, 17]).update(values[3333:], labels[3333:])
    merged = a.merge(b)
    back = ClassHistograms.from_dict(json.loads(json.dumps(merged.to_dict(), allow_nan=False)))
    for c in (3, 4, 17):
        np.testing.assert_array_equal(merged.counts(c), whole.counts(c))
        np.testing.assert_array_equal(back.counts(c), whole.counts(c))
        assert back.outside(c) == whole.outside(c)
    with pytest.raises(InvalidParameter):
        a.merge(ClassHistograms(log_edges(1e2, 1e7, 64), [3, 4, 17]))
    with pytest.raises(BadInput):
        ClassHistograms.from_dict({"kind": "class_histograms", "edges": "x"})
