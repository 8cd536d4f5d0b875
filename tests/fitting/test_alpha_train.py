"""α ground truth (paper eq. 6) and the numpy α network with its ONNX export."""

from __future__ import annotations

import json

import numpy as np
import onnx
import pytest

from app.errors import BadInput, InvalidParameter, NotFitted
from app.fitting.alpha_train import ONNX_OPSET, AlphaNetRegressor, alpha_ground_truth
from app.fitting.stats import RangeBinnedMax
from app.pipeline.alpha import ALPHA_FEATURES, AlphaModel

GAIN = 1.0e5
RHO = {3: 0.8, 4: 0.3}  # two classes of different reflectivity sharing every range bin


def _scene(seed: int, *, spread_in_bin: bool, n_per_bin: int = 12) -> dict[str, np.ndarray]:
    """Points of classes 3 and 4 in every 0.5 m bin of 6-60 m, I = g ρ cos α / R².

    Each (class, bin) has one head-on point (α = 0) at the bin's lower edge; the others have
    random α and either the same range (``spread_in_bin=False``) or a range anywhere in the bin.
    """
    rng = np.random.default_rng(seed)
    lows = np.arange(6.0, 60.0, 0.5)
    rows = []
    for cls in RHO:
        for lo in lows:
            alpha = np.concatenate([[0.0], rng.uniform(0.0, 1.4, n_per_bin - 1)])
            if spread_in_bin:
                r = np.concatenate([[lo], rng.uniform(lo, lo + 0.5, n_per_bin - 1)])
            else:
                r = np.full(n_per_bin, lo)
            rows.append(np.stack([alpha, r, np.full(n_per_bin, cls, dtype=float)], axis=1))
    a = np.concatenate(rows)
    perm = rng.permutation(a.shape[0])
    alpha, r, labels = a[perm, 0], a[perm, 1], a[perm, 2].astype(np.uint32)
    rho = np.vectorize(RHO.get)(labels)
    intensity = GAIN * rho * np.cos(alpha) / r**2
    return {"alpha": alpha, "rng": r, "labels": labels, "intensity": intensity}


def test_ground_truth_recovers_alpha_exactly_at_one_range_per_bin() -> None:
    s = _scene(0, spread_in_bin=False)
    # r = 6.0 points are not beyond the 6 m limit: move the first bin's points to 6.25 m
    s["rng"] = np.where(s["rng"] == 6.0, 6.25, s["rng"])
    s["intensity"] = GAIN * np.vectorize(RHO.get)(s["labels"]) * np.cos(s["alpha"]) / s["rng"] ** 2
    gt, mask = alpha_ground_truth(s["intensity"], s["rng"], s["labels"], {"grass": 3, "tree": 4})
    assert gt.dtype == np.float32 and mask.dtype == bool
    assert mask.all()
    np.testing.assert_allclose(gt, s["alpha"], atol=1e-6)
    # each bin's brightest point is the head-on one: α_gt = 0 exactly
    assert np.all(gt[s["alpha"] == 0.0] == 0.0)


def test_ground_truth_float32_inputs_error_bound() -> None:
    s = _scene(1, spread_in_bin=False)
    keep = s["rng"] > 6.0
    i32 = s["intensity"][keep].astype(np.float32)
    r32 = s["rng"][keep].astype(np.float32)
    gt, mask = alpha_ground_truth(i32, r32, s["labels"][keep], [3, 4])
    assert mask.all()
    # float32 intensities: the ratio carries ~2 ulp, so cos α_gt is within 5e-7 of cos α
    cos_err = np.abs(np.cos(gt.astype(np.float64)) - np.cos(s["alpha"][keep]))
    assert cos_err.max() < 5e-7


def test_ground_truth_within_bin_range_bias_is_the_stated_one() -> None:
    s = _scene(2, spread_in_bin=True)
    keep = s["rng"] > 6.0  # drops only the head-on points of the 6.0 m bin ...
    keep &= ~((s["rng"] >= 6.0) & (s["rng"] < 6.5))  # ... so drop that whole bin
    i, r, lab, alpha = (s[k][keep] for k in ("intensity", "rng", "labels", "alpha"))
    gt, mask = alpha_ground_truth(i, r, lab, [3, 4])
    assert mask.all()
    lower_edge = np.floor(r / 0.5) * 0.5
    # brightest point: head-on at the lower edge -> cos α_gt = cos α (R_lo / R)²
    expected_cos = np.cos(alpha) * (lower_edge / r) ** 2
    np.testing.assert_allclose(np.cos(gt.astype(np.float64)), expected_cos, atol=1e-6)
    assert np.max(np.abs(gt - alpha)) > 0.05  # the bias is real ...
    # ... and the range-compensated variant removes it
    gt_c, mask_c = alpha_ground_truth(i, r, lab, [3, 4], range_compensate=True)
    assert mask_c.all()
    np.testing.assert_allclose(gt_c, alpha, atol=1e-6)


def test_ground_truth_mask() -> None:
    r = np.array([5.0, 6.0, 6.1, 6.2, 6.3, 6.4, 6.45, 59.9, 60.0, 61.0, 6.2, 10.1])
    lab = np.array([3, 3, 3, 3, 3, 3, 3, 3, 3, 3, 4, 3], dtype=np.uint32)
    inten = np.array([9, 9, 10, 5, 2, np.nan, 1, 3, 3, 3, 4, 7], dtype=np.float64)
    gt, mask = alpha_ground_truth(inten, r, lab, [3, 4], min_points_per_bin=4)
    # bin [6.0, 6.5) of class 3 has 5 usable points (6.0 is not > 6 m; NaN is unusable);
    # 59.9 is alone in its bin; 60 and 61 are outside; the tree point and the 10.1 m point are
    # alone in their bins
    assert mask.tolist() == [False, False, True, True, True, False, True] + [False] * 5
    np.testing.assert_allclose(gt[mask], np.arccos([1.0, 0.5, 0.2, 0.1]), atol=1e-6)
    assert np.isnan(gt[~mask]).all()
    with pytest.raises(InvalidParameter):
        alpha_ground_truth(inten, r, lab, [3], min_range_m=10.0, max_range_m=5.0)
    with pytest.raises(BadInput):
        alpha_ground_truth(inten, r[:3], lab, [3])


def test_ground_truth_with_reference_maxima_equals_the_pooled_computation() -> None:
    s = _scene(3, spread_in_bin=True)
    n = s["rng"].size
    halves = [slice(0, n // 2), slice(n // 2, n)]
    ref = RangeBinnedMax(0.5, 60.0, [3, 4])
    for h in halves:
        win = (s["rng"][h] > 6.0) & (s["rng"][h] < 60.0)
        ref.update(s["intensity"][h][win], s["rng"][h][win], s["labels"][h][win])
    pooled, pooled_mask = alpha_ground_truth(s["intensity"], s["rng"], s["labels"], [3, 4])
    for h in halves:
        part, part_mask = alpha_ground_truth(
            s["intensity"][h], s["rng"][h], s["labels"][h], [3, 4], reference=ref
        )
        np.testing.assert_array_equal(part_mask, pooled_mask[h])
        np.testing.assert_array_equal(part, pooled[h])
    with pytest.raises(InvalidParameter):
        alpha_ground_truth(s["intensity"], s["rng"], s["labels"], [3, 17], reference=ref)
    with pytest.raises(InvalidParameter):
        alpha_ground_truth(
            s["intensity"], s["rng"], s["labels"], [3], bin_width_m=1.0, reference=ref
        )


# ---------------------------------------------------------------------------- network
Trained = tuple[AlphaNetRegressor, np.ndarray, np.ndarray]


def _mae(net: AlphaNetRegressor, x: np.ndarray, y: np.ndarray) -> float:
    """Mean absolute error (radians) of the network's α on ``(x, y)``."""
    return float(np.mean(np.abs(net.predict(x).astype(np.float64) - y)))


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=1, keepdims=True)


def _geometric_rows(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows [n, l] with n oriented to the sensor and the exact α = arccos |n·l|."""
    rng = np.random.default_rng(seed)
    beams = _unit(rng.normal(size=(n, 3)))
    normals = _unit(rng.normal(size=(n, 3)))
    normals[np.sum(normals * beams, axis=1) > 0] *= -1
    x = np.hstack([normals, beams]).astype(np.float32)
    y = np.arccos(np.abs(np.sum(normals * beams, axis=1)))
    return x, y


@pytest.fixture(scope="module")
def trained() -> Trained:
    x, y = _geometric_rows(20_000, 0)
    return AlphaNetRegressor(epochs=30, seed=0).fit(x, y), x, y


def test_network_learns_arccos_of_the_dot_product(trained: Trained) -> None:
    net, _, _ = trained
    x_test, y_test = _geometric_rows(5_000, 1)
    mae = _mae(net, x_test, y_test)
    assert mae < 0.03, mae  # 1.7°; the constant (median) model scores ~0.3 rad
    assert net.n_features_in_ == 6
    assert len(net.loss_curve_) == 30 and net.loss_curve_[-1] < 0.2 * net.loss_curve_[0]
    pred = net.predict(x_test)
    assert pred.dtype == np.float32 and pred.min() >= 0.0 and pred.max() <= np.float32(np.pi / 2)
    # the AlphaPredictor form (normals, beams) gives the same numbers
    np.testing.assert_array_equal(net.predict(x_test[:, :3], x_test[:, 3:]), pred)


def test_network_is_deterministic_given_the_seed() -> None:
    x, y = _geometric_rows(2_000, 2)
    a = AlphaNetRegressor(epochs=3, seed=7).fit(x, y)
    b = AlphaNetRegressor(epochs=3, seed=7).fit(x, y)
    c = AlphaNetRegressor(epochs=3, seed=8).fit(x, y)
    for (wa, ba), (wb, bb) in zip(a.weights_, b.weights_, strict=True):
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba, bb)
    assert not np.array_equal(a.weights_[0][0], c.weights_[0][0])
    assert a.loss_curve_ == b.loss_curve_
    assert a.weights_sha256() == b.weights_sha256() != c.weights_sha256()


def test_sample_weight_zero_rows_do_not_count() -> None:
    x, y = _geometric_rows(8_000, 3)
    noisy = y.copy()
    noisy[4_000:] = np.pi / 2 - noisy[4_000:]  # wrong targets, given weight 0
    w = np.r_[np.ones(4_000), np.zeros(4_000)]
    net = AlphaNetRegressor(epochs=30, seed=0).fit(x, noisy, sample_weight=w)
    x_test, y_test = _geometric_rows(3_000, 4)
    assert _mae(net, x_test, y_test) < 0.05


def test_network_validation() -> None:
    x, y = _geometric_rows(100, 5)
    with pytest.raises(NotFitted):
        AlphaNetRegressor().predict(x)
    with pytest.raises(BadInput):
        AlphaNetRegressor().fit(x[:, :5], y)
    with pytest.raises(BadInput):
        AlphaNetRegressor().fit(x, y[:10])
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(BadInput):
        AlphaNetRegressor().fit(bad, y)
    with pytest.raises(InvalidParameter):
        AlphaNetRegressor(hidden=(0,)).fit(x, y)
    with pytest.raises(InvalidParameter):
        AlphaNetRegressor(activation="sigmoid").fit(x, y)  # type: ignore[arg-type]
    with pytest.raises(BadInput):
        AlphaNetRegressor(epochs=1).fit(x, y, sample_weight=-np.ones(100))


def test_tanh_network_trains_and_exports() -> None:
    x, y = _geometric_rows(3_000, 6)
    net = AlphaNetRegressor(hidden=(16,), activation="tanh", epochs=5).fit(x, y)
    model = AlphaModel.from_bytes(net.to_onnx({}))
    got = model.predict(x[:, :3], x[:, 3:])
    np.testing.assert_allclose(got, net.predict(x), atol=1e-5)


def test_onnx_export_matches_predict_and_keeps_the_manifest(trained: Trained) -> None:
    net, _, _ = trained
    extra = {
        "training_data": {"scans": ["synthetic"], "points": 20_000},
        "metrics": {"heldout_mae_rad": 0.02},
        "input": {"features": ["something", "else"]},  # cannot override the contract
    }
    blob = net.to_onnx(extra)
    proto = onnx.load_from_string(blob)
    onnx.checker.check_model(proto, full_check=True)
    assert proto.opset_import[0].version == ONNX_OPSET
    assert [i.name for i in proto.graph.input] == ["nl"]
    assert [o.name for o in proto.graph.output] == ["alpha"]
    assert {op.op_type for op in proto.graph.node} == {"MatMul", "Add", "Relu", "Clip", "Squeeze"}

    model = AlphaModel.from_bytes(blob)
    x_test, _ = _geometric_rows(10_000, 7)
    got = model.predict(x_test[:, :3], x_test[:, 3:])
    assert got.shape == (10_000,) and got.dtype == np.float32
    np.testing.assert_allclose(got, net.predict(x_test), atol=1e-5)

    m = model.manifest
    assert m["training_data"] == extra["training_data"]
    assert m["metrics"]["heldout_mae_rad"] == 0.02
    assert m["metrics"]["train_mae_rad"] == net.loss_curve_[-1]
    assert m["input"]["features"] == list(ALPHA_FEATURES)
    assert m["input"]["normal_orientation"] == "towards-sensor"
    assert m["output"]["units"] == "rad" and m["output"]["shape"] == ["N"]
    assert m["weights_sha256"] == net.weights_sha256()
    assert m["architecture"]["layers"] == [6, 32, 32, 1]
    assert json.loads(json.dumps(m)) == m


def test_onnx_export_rejects_unserialisable_manifest(trained: Trained) -> None:
    net, _, _ = trained
    with pytest.raises(InvalidParameter):
        net.to_onnx({"metrics": {"mae": float("nan")}})
    with pytest.raises(NotFitted):
        AlphaNetRegressor().to_onnx({})
