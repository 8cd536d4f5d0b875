"""The fused network estimator, its training rows and its manifest."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter, NotFitted
from app.fitting.fused_train import (
    FusedConfig,
    FusedMLPClassifier,
    fit_fused,
    fused_manifest,
    training_rows,
)
from app.pipeline.alpha import GeometricAlpha
from app.pipeline.features import PointFeatures, compute_features
from app.pipeline.fused import FUSED_FORMAT, OTHER_ID
from app.pipeline.segmenter import Segmenter
from app.profiles import PAPER_CLASSES, builtin_profiles
from tests.simulator import OUSTER_LIKE_GAIN, Plane, default_scene, simulate

PROFILE = builtin_profiles()["ouster-os1-64"]


def blobs(n: int = 900, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Three well separated classes in 4 dimensions (one has a constant feature)."""
    gen = np.random.default_rng(seed)
    y = np.repeat([3, 4, 17], n // 3)
    centres = {3: [0, 0, 5, 1], 4: [4, 0, 5, 1], 17: [0, 4, 5, 1]}
    x = np.asarray([centres[c] for c in y], dtype=np.float64)
    x[:, :2] += gen.normal(scale=0.5, size=(y.size, 2))
    return x.astype(np.float32), y


def test_estimator_learns_separable_classes() -> None:
    x, y = blobs()
    est = FusedMLPClassifier(hidden=(8,), epochs=20, seed=1).fit(x, y)
    np.testing.assert_array_equal(est.classes_, [3, 4, 17])
    p = est.predict_proba(x)
    assert p.shape == (900, 3) and p.dtype == np.float32
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-5)
    assert np.mean(est.predict(x) == y) > 0.97
    # a constant column has no spread: standardised with scale 1, never divided by 0
    assert est.scale_[2] == 1.0 and np.isfinite(est.coefs_[0]).all()


def test_fit_is_deterministic_for_a_seed() -> None:
    x, y = blobs()
    a = FusedMLPClassifier(hidden=(8,), epochs=5, seed=2).fit(x, y)
    b = FusedMLPClassifier(hidden=(8,), epochs=5, seed=2).fit(x, y)
    assert a.weights_sha256() == b.weights_sha256()


def test_estimator_contract_errors() -> None:
    x, y = blobs()
    with pytest.raises(NotFitted):
        FusedMLPClassifier().predict_proba(x)
    with pytest.raises(InvalidParameter, match="at least 2 classes"):
        FusedMLPClassifier(epochs=1).fit(x, np.full(y.size, 3))
    bad = x.copy()
    bad[0, 0] = np.nan
    with pytest.raises(BadInput):
        FusedMLPClassifier(epochs=1).fit(bad, y)
    with pytest.raises(InvalidParameter):
        FusedMLPClassifier(hidden=(0,)).fit(x, y)
    with pytest.raises(InvalidParameter):
        FusedMLPClassifier(class_weight_power=2.0).fit(x, y)
    est = FusedMLPClassifier(hidden=(4,), epochs=1).fit(x, y)
    with pytest.raises(BadInput):
        est.predict_proba(x[:, :3])


def test_class_weights_lift_a_rare_class() -> None:
    gen = np.random.default_rng(5)
    y = np.r_[np.full(3000, 3), np.full(60, 17)]
    x = np.where(y[:, None] == 3, 0.0, 1.2) + gen.normal(size=(y.size, 2))
    recall = []
    for power in (0.0, 1.0):
        est = FusedMLPClassifier(hidden=(8,), epochs=15, class_weight_power=power).fit(x, y)
        recall.append(np.mean(est.predict(x[y == 17]) == 17))
    assert recall[1] > recall[0] + 0.2


@pytest.fixture(scope="module")
def scene_features() -> tuple[PointFeatures, np.ndarray]:
    # The default scene plus a concrete slab (RELLIS 23): a labelled class outside the five.
    planes = [*default_scene(), Plane((0.0, 0.0, 1.0), -1.69, 0.3, 23,
                                      ((3.0, 9.0), (-9.0, -3.0), (-1.8, -1.6)))]
    sim = simulate(planes, cols=512, gain=OUSTER_LIKE_GAIN)
    phys = Segmenter(PROFILE, GeometricAlpha(), None).features(sim.scan)
    cfg = FusedConfig()
    return compute_features(sim.scan.xyz, phys, phys.grid, cfg.params, cfg.features), sim.labels


def test_training_rows_of_every_labelled_class_or_the_five(
    scene_features: tuple[PointFeatures, np.ndarray],
) -> None:
    pf, labels = scene_features
    everything = np.ones(labels.size, dtype=bool)
    x5, y5 = training_rows(pf, labels, everything, FusedConfig(classes="paper"))
    assert set(np.unique(y5)) == set(PAPER_CLASSES.values())
    assert x5.shape == (y5.size, len(FusedConfig().features))
    _, ya = training_rows(pf, labels, everything, FusedConfig())  # default: every class
    n_concrete = int(np.sum(labels[pf.points] == 23))
    assert n_concrete > 50
    assert np.sum(ya == 23) == n_concrete  # concrete is learned as concrete, not "other"
    assert OTHER_ID not in ya
    assert ya.size == y5.size + n_concrete
    # a mask keeps only its points
    half = np.zeros(labels.size, dtype=bool)
    half[: labels.size // 2] = True
    _, yh = training_rows(pf, labels, half, FusedConfig())
    assert 0 < yh.size < ya.size
    with pytest.raises(BadInput):
        training_rows(pf, labels[:10], everything, FusedConfig())


def test_classes_with_too_few_rows_are_not_learned() -> None:
    x, y = blobs(3000)
    y = y.copy()
    y[:30] = 23  # 30 rows of concrete: under min_class_rows
    est = fit_fused([(x, y)], FusedConfig(hidden=(4,), epochs=2, min_class_rows=100,
                                          features=("log_irr", "sqrt_range", "normal_z",
                                                    "win_fill")))
    assert 23 not in est.classes_
    assert est.class_counts_.sum() == int(np.sum(y != 23))
    with pytest.raises(InvalidParameter):
        fit_fused([(x[:50], y[:50])], FusedConfig(min_class_rows=100))


def test_fit_fused_caps_rows_per_class_and_writes_a_manifest() -> None:
    x, y = blobs(3000)
    cfg = FusedConfig(hidden=(4,), epochs=2, max_rows_per_class=100,
                      features=("log_irr", "sqrt_range", "normal_z", "win_fill"))
    est = fit_fused([(x, y)], cfg)
    assert est.class_counts_.tolist() == [100, 100, 100]  # 100 rows of each class
    assert len(est.loss_curve_) == 2  # epochs
    m = fused_manifest(est, cfg, training_data=["blobs"], metrics={"x": 1})
    assert m["format"] == FUSED_FORMAT
    assert m["features"]["names"] == list(cfg.features)
    assert m["class_ids"] == [3, 4, 17] and m["class_names"] == ["grass", "tree", "person"]
    assert m["input"]["shape"] == ["N", 4] and m["output"]["shape"] == ["N", 3]
    assert m["training"]["max_rows_per_class"] == 100
    assert m["weights_sha256"] == est.weights_sha256()
    with pytest.raises(InvalidParameter):
        fit_fused([], cfg)
    with pytest.raises(InvalidParameter, match="none of the uploaded points"):
        fit_fused([(x[:0], y[:0])], cfg)


def test_side_by_side_network_computes_the_members_mean() -> None:
    """Two hidden layers, three members: the merged network's output is their mean."""
    from app.fitting.fused_train import _side_by_side

    gen = np.random.default_rng(3)
    shapes = [(5, 4), (4, 3), (3, 2)]
    coefs = [[gen.normal(size=s) for s in shapes] for _ in range(3)]
    biases = [[gen.normal(size=s[1]) for s in shapes] for _ in range(3)]
    x = gen.normal(size=(50, 5))

    def run(ws: list[np.ndarray], bs: list[np.ndarray]) -> np.ndarray:
        h = x
        for i, (w, b) in enumerate(zip(ws, bs, strict=True)):
            h = h @ w + b
            if i < len(ws) - 1:
                h = np.maximum(h, 0.0)
        return h

    merged_w, merged_b = _side_by_side(coefs, biases)
    assert [w.shape for w in merged_w] == [(5, 12), (12, 9), (9, 2)]
    want = np.mean([run(c, b) for c, b in zip(coefs, biases, strict=True)], axis=0)
    np.testing.assert_allclose(run(merged_w, merged_b), want, atol=1e-12)


@pytest.mark.parametrize("labels", [[3, 4, 17], [3, 4]])
def test_members_are_the_seeds_in_a_row_and_export_as_one_network(
        labels: list[int]) -> None:
    """members=3, seed 5: the logits are the mean of the networks of seeds 5, 6 and 7
    (multi-class and binary), and the ONNX graph computes them."""
    from app.pipeline.fused import FusedModel

    x, y = blobs()
    keep = np.isin(y, labels)
    x, y = x[keep], y[keep]
    ens = FusedMLPClassifier(hidden=(8,), epochs=5, seed=5, members=3).fit(x, y)
    singles = [FusedMLPClassifier(hidden=(8,), epochs=5, seed=s).fit(x, y) for s in (5, 6, 7)]
    want = np.mean([m.predict_logits(x) for m in singles], axis=0)
    np.testing.assert_allclose(ens.predict_logits(x), want, atol=1e-5)
    assert ens.coefs_[0].shape == (4, 24)
    probs = ens.predict_proba(x)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    cfg = FusedConfig(features=("log_irr", "log_rho", "normal_z", "height_fine"), hidden=(8,),
                      members=3)
    manifest = fused_manifest(ens, cfg, training_data=["blobs"])
    assert manifest["architecture"]["layers"] == [4, 24, len(labels)]
    onnx_model = FusedModel.from_bytes(ens.to_onnx(manifest))
    np.testing.assert_allclose(onnx_model.predict_proba(x), probs, atol=1e-4)
    with pytest.raises(InvalidParameter, match="members"):
        FusedConfig(members=0)
