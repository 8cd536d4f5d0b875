"""Nearest-mode classification: exact against brute force, ties, NaN, JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter
from app.pipeline.classify import ModeClassifier, ModeTable


def _table(
    modes: tuple[float, ...], space: str = "linear", ids: tuple[int, ...] | None = None
) -> ModeTable:
    ids = ids or tuple([3, 4, 17, 19, 31][: len(modes)])
    return ModeTable(
        class_ids=ids,
        names=tuple(f"c{i}" for i in ids),
        modes=modes,
        spreads=tuple(0.1 * m for m in modes),
        counts=tuple(100 for _ in modes),
        space=space,  # type: ignore[arg-type]
    )


def _brute_force(table: ModeTable, rho: np.ndarray) -> np.ndarray:
    """argmin over classes sorted by (mode, table position): the documented tie rule."""
    order = sorted(range(len(table.modes)), key=lambda i: (table.modes[i], i))
    modes = np.array([table.modes[i] for i in order])
    ids = np.array([table.class_ids[i] for i in order], dtype=np.uint32)
    r = rho.astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        if table.space == "log":
            # log 0 = -inf is infinitely far from every mode: argmin picks the lowest one
            d = np.abs(np.log(np.maximum(r, 0))[:, None] - np.log(modes)[None, :])
        else:
            d = np.abs(r[:, None] - modes[None, :])
    out = ids[np.argmin(d, axis=1)]
    out[~np.isfinite(r)] = 0
    return out


@pytest.mark.parametrize("space", ["linear", "log"])
def test_nearest_mode_matches_brute_force(space: str) -> None:
    table = _table((12_000.0, 30_000.0, 5_000.0, 21_000.0, 90_000.0), space)
    rng = np.random.default_rng(0)
    rho = np.exp(rng.uniform(np.log(100), np.log(1e6), 100_000)).astype(np.float32)
    got = ModeClassifier(table).predict(rho)
    assert got.dtype == np.uint32
    np.testing.assert_array_equal(got, _brute_force(table, rho))


def test_linear_and_log_spaces_differ_where_they_should() -> None:
    # between 1e4 and 1e5: linear midpoint 55,000, geometric 31,623
    rho = np.array([40_000.0], np.float32)
    assert ModeClassifier(_table((1e4, 1e5), "linear")).predict(rho)[0] == 3
    assert ModeClassifier(_table((1e4, 1e5), "log")).predict(rho)[0] == 4


def test_ties_go_to_the_lower_mode() -> None:
    lin = ModeClassifier(_table((200.0, 100.0), "linear"))  # class 4 has the lower mode
    got = lin.predict(np.array([150.0, np.nextafter(150.0, 200.0), 149.0], np.float64))
    assert got.tolist() == [4, 3, 4]
    log = ModeClassifier(_table((100.0, 400.0), "log"))  # geometric midpoint 200 exactly
    assert log.predict(np.array([200.0, 200.0001, 199.9999])).tolist() == [3, 4, 3]


def test_identical_modes_first_listed_wins() -> None:
    clf = ModeClassifier(_table((500.0, 500.0, 100.0)))
    assert clf.predict(np.array([400.0, 500.0, 900.0, 250.0])).tolist() == [3, 3, 3, 17]
    assert clf.classes_.tolist() == [17, 3]


def test_non_finite_and_non_positive_values() -> None:
    rho = np.array([np.nan, np.inf, -np.inf, 0.0, -5.0, 1e9], np.float32)
    lin = ModeClassifier(_table((100.0, 1_000.0))).predict(rho)
    assert lin.tolist() == [0, 0, 0, 3, 3, 4]
    log = ModeClassifier(_table((100.0, 1_000.0), "log")).predict(rho)
    assert log.tolist() == [0, 0, 0, 3, 3, 4]  # log 0 = -inf: nearest the lowest mode
    assert ModeClassifier(_table((1.0,))).predict(np.empty(0, np.float32)).shape == (0,)
    with pytest.raises(BadInput):
        ModeClassifier(_table((1.0,))).predict(np.zeros((2, 2)))


def test_table_order_does_not_matter() -> None:
    a = _table((12_000.0, 30_000.0, 5_000.0), ids=(3, 4, 17))
    b = ModeTable((17, 3, 4), ("c17", "c3", "c4"), (5_000.0, 12_000.0, 30_000.0),
                  (1.0, 1.0, 1.0), (1, 1, 1))
    rho = np.random.default_rng(1).uniform(0, 50_000, 10_000)
    np.testing.assert_array_equal(ModeClassifier(a).predict(rho), ModeClassifier(b).predict(rho))


def test_json_round_trip() -> None:
    t = _table((12_000.5, 30_000.25, 5_000.0), "log")
    back = ModeTable.from_dict(json.loads(json.dumps(t.to_dict(), allow_nan=False)))
    assert back == t
    assert back.mode_of(4) == 30_000.25


def test_malformed_and_invalid_tables() -> None:
    good = _table((1.0, 2.0)).to_dict()
    for broken in ({}, {**good, "modes": "x"}, {**good, "counts": [1.5, 2]},
                   {**good, "modes": ["a", 1.0]}):
        with pytest.raises(BadInput):
            ModeTable.from_dict(broken)
    for invalid in ({**good, "modes": [1.0]}, {**good, "class_ids": [3, 3]},
                    {**good, "space": "cubic"}, {**good, "modes": [float("nan"), 1.0]},
                    {**good, "space": "log", "modes": [0.0, 1.0]}, {**good, "class_ids": [0, 3]}):
        with pytest.raises(InvalidParameter):
            ModeTable.from_dict(invalid)
