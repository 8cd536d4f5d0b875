"""The fused classifier: ONNX round trip, contract checks, smoothing, the segmenter path."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.errors import BadInput, ModelLoadError, NotFitted
from app.fitting.fused_train import (
    FusedConfig,
    FusedMLPClassifier,
    fit_fused,
    fused_manifest,
    training_rows,
)
from app.pipeline.alpha import GeometricAlpha
from app.pipeline.classify import ModeTable
from app.pipeline.features import FeatureParams, PointFeatures, compute_features
from app.pipeline.fused import (
    FusedClassifier,
    FusedModel,
    SmoothingParams,
    best_class,
    point_confidence,
    smooth_labels,
    softmax,
)
from app.pipeline.segmenter import (
    ALPHA_FILE,
    FUSED_FILE,
    MODES_FILE,
    PROFILE_FILE,
    ScanFeatures,
    Segmenter,
)
from app.profiles import PAPER_CLASSES, builtin_profiles
from tests.simulator import OUSTER_LIKE_GAIN, SimulatedScan, default_scene, simulate

PROFILE = builtin_profiles()["ouster-os1-64"]
IDS = tuple(PAPER_CLASSES.values())
TINY = FusedConfig(hidden=(8,), epochs=3, max_rows_per_class=3000, min_class_rows=20)


@pytest.fixture(scope="module")
def sim() -> SimulatedScan:
    return simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, noise_range_m=0.01)


@pytest.fixture(scope="module")
def phys(sim: SimulatedScan) -> ScanFeatures:
    return Segmenter(PROFILE, GeometricAlpha(), None).features(sim.scan)


@pytest.fixture(scope="module")
def feats(sim: SimulatedScan, phys: ScanFeatures) -> PointFeatures:
    return compute_features(sim.scan.xyz, phys, phys.grid, TINY.params, TINY.features)


@pytest.fixture(scope="module")
def model(feats: PointFeatures, sim: SimulatedScan) -> FusedMLPClassifier:
    rows = training_rows(feats, sim.labels, np.ones(len(sim.scan), dtype=bool), TINY)
    return fit_fused([rows], TINY)


def onnx_bytes(model: FusedMLPClassifier, cfg: FusedConfig = TINY) -> bytes:
    return model.to_onnx(fused_manifest(model, cfg, training_data=["simulated"]))


def test_onnx_round_trip_equals_the_estimator(
    model: FusedMLPClassifier, feats: PointFeatures
) -> None:
    onnx_model = FusedModel.from_bytes(onnx_bytes(model))
    assert onnx_model.class_ids == IDS
    assert onnx_model.names == TINY.features
    assert onnx_model.params == TINY.params
    np.testing.assert_allclose(onnx_model.predict_proba(feats.matrix),
                               model.predict_proba(feats.matrix), atol=1e-4)
    np.testing.assert_allclose(onnx_model.predict_logits(feats.matrix),
                               model.predict_logits(feats.matrix), atol=1e-4)


def test_binary_model_round_trip() -> None:
    gen = np.random.default_rng(3)
    x = gen.normal(size=(600, len(TINY.features))).astype(np.float32)
    y = np.where(x[:, 0] + 0.3 * x[:, 1] > 0, 3, 4)
    est = FusedMLPClassifier(hidden=(6,), epochs=5).fit(x, y)
    onnx_model = FusedModel.from_bytes(onnx_bytes(est))
    assert onnx_model.class_ids == (3, 4)
    np.testing.assert_allclose(onnx_model.predict_proba(x), est.predict_proba(x), atol=1e-4)
    np.testing.assert_array_equal(onnx_model.predict_logits(x)[:, 0], 0.0)


def test_broken_models_are_refused(model: FusedMLPClassifier) -> None:
    with pytest.raises(ModelLoadError):
        FusedModel.from_bytes(b"not an onnx model")
    manifest = fused_manifest(model, TINY, training_data=[])
    bad = dict(manifest, features={"names": ["log_irr", "nonsense"], "params": {}})
    with pytest.raises(ModelLoadError, match="manifest"):
        FusedModel.from_bytes(model.to_onnx(bad))
    wrong_width = dict(manifest, features=dict(manifest["features"], names=["log_irr"]))
    with pytest.raises(ModelLoadError, match="input"):
        FusedModel.from_bytes(model.to_onnx(wrong_width))
    with pytest.raises(ModelLoadError):
        FusedModel.from_bytes(model.to_onnx(dict(manifest, format="something else")))
    loaded = FusedModel.from_bytes(model.to_onnx(manifest))
    with pytest.raises(BadInput):
        loaded.predict_proba(np.zeros((3, 2), dtype=np.float32))


def test_best_class_matches_numpy_argmax() -> None:
    scores = np.random.default_rng(0).random((6, 1000)).astype(np.float32)
    scores[:, :10] = 0.5  # ties: the first row wins, like np.argmax
    ids = (5, 0, 9, 3, 2, 8)
    np.testing.assert_array_equal(
        best_class(scores, ids), np.asarray(ids, dtype=np.uint32)[np.argmax(scores, axis=0)]
    )


def test_smoothing_is_a_vote_of_log_probabilities(
    model: FusedMLPClassifier, feats: PointFeatures
) -> None:
    """Summing logits equals summing log-probabilities (a per-row constant apart)."""
    logits = model.predict_logits(feats.matrix)
    logp = np.log(np.maximum(model.predict_proba(feats.matrix), 1e-30))
    sp = SmoothingParams(passes=1)
    a = smooth_labels(logits, feats, IDS, sp)
    b = smooth_labels(logp, feats, IDS, sp)
    assert np.mean(a == b) > 0.999


def test_smoothing_removes_isolated_label_noise(
    feats: PointFeatures, sim: SimulatedScan, phys: ScanFeatures
) -> None:
    gen = np.random.default_rng(0)
    truth = sim.labels[feats.points]
    proba = (truth[:, None] == np.asarray(IDS)[None, :]).astype(np.float32)
    flip = gen.random(truth.size) < 0.05
    wrong = (np.argmax(proba, axis=1) + gen.integers(1, len(IDS), truth.size)) % len(IDS)
    proba[flip] = np.eye(len(IDS), dtype=np.float32)[wrong[flip]]
    raw = smooth_labels(proba, feats, IDS, SmoothingParams(passes=0))
    smooth = smooth_labels(proba, feats, IDS, SmoothingParams(passes=1, centre_weight=2.0))
    v = phys.valid
    err_raw = np.mean(raw[v] != sim.labels[v])
    err_smooth = np.mean(smooth[v] != sim.labels[v])
    assert err_raw > 0.04
    assert err_smooth < 0.1 * err_raw
    # the flipped rows themselves are put right
    fixed = smooth[feats.points[flip]] == truth[flip]
    assert fixed.mean() > 0.95


def test_classifier_labels_every_valid_point(
    model: FusedMLPClassifier, sim: SimulatedScan, phys: ScanFeatures
) -> None:
    clf = FusedClassifier.from_model(FusedModel.from_bytes(onnx_bytes(model)))
    labels, confidence, timing = clf.predict(sim.scan.xyz, phys, phys.grid)
    assert confidence is None  # not asked for, not computed
    assert set(timing) == {"features", "fused_model", "smoothing"}
    assert np.all(np.isin(labels[phys.valid], IDS))
    assert np.all(labels[~phys.valid] == 0)
    near = phys.valid & (phys.rng <= 6.0)
    assert near.sum() > 1000 and np.all(labels[near] != 0)


def test_confidence_is_the_top_probability_of_the_row_a_point_takes_its_label_from(
    model: FusedMLPClassifier, sim: SimulatedScan, phys: ScanFeatures, feats: PointFeatures,
) -> None:
    logits = model.predict_logits(feats.matrix)
    conf = point_confidence(logits, feats)
    assert np.all(np.isnan(conf[~phys.valid]))
    assert np.all((conf[phys.valid] >= 1.0 / len(IDS) - 1e-6) & (conf[phys.valid] <= 1.0))
    # routed exactly like the labels: each point's confidence is its label's row's top
    # probability, so the unsmoothed labels are the argmax of that same row
    top = softmax(logits)
    best = np.asarray(IDS, dtype=np.uint32)[np.argmax(top, axis=1)]
    routed = feats.labels_from_rows(best)
    unsmoothed = smooth_labels(logits, feats, IDS, SmoothingParams(0))
    np.testing.assert_array_equal(routed, unsmoothed)
    # secondary points (4 columns per cell at 2048 columns) carry their cell's confidence
    assert np.unique(conf[phys.valid]).size < int(phys.valid.sum())


def test_min_confidence_labels_the_unsure_points_zero(
    model: FusedMLPClassifier, sim: SimulatedScan, phys: ScanFeatures,
) -> None:
    clf = FusedClassifier.from_model(FusedModel.from_bytes(onnx_bytes(model)))
    base, conf, _ = clf.predict(sim.scan.xyz, phys, phys.grid, want_confidence=True)
    assert conf is not None
    thr = float(np.nanmedian(conf[phys.valid]))
    cut, conf2, timing = clf.predict(sim.scan.xyz, phys, phys.grid, min_confidence=thr)
    assert "confidence" in timing and conf2 is not None
    unsure = phys.valid & (conf < thr)
    assert unsure.sum() > 100
    assert np.all(cut[unsure] == 0)
    np.testing.assert_array_equal(cut[~unsure], base[~unsure])


def _version_files(model: FusedMLPClassifier, classifier: str) -> dict[str, bytes]:
    from app.fitting.alpha_train import AlphaNetRegressor

    gen = np.random.default_rng(0)
    b = gen.normal(size=(300, 3))
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    net = AlphaNetRegressor(hidden=(4,), epochs=1).fit(np.hstack([-b, b]), np.zeros(300))
    table = ModeTable(IDS, tuple(PAPER_CLASSES), (1e4, 2e4, 3e4, 4e4, 5e4), (1.0,) * 5,
                      (10,) * 5)
    profile = PROFILE.model_copy(update={"classifier": classifier})
    return {
        PROFILE_FILE: profile.model_dump_json().encode(),
        ALPHA_FILE: net.to_onnx(),
        MODES_FILE: json.dumps(table.to_dict()).encode(),
        FUSED_FILE: onnx_bytes(model),
    }


def test_segmenter_with_fused_classifier_labels_near_range_too(
    model: FusedMLPClassifier, sim: SimulatedScan
) -> None:
    seg = Segmenter.from_files(_version_files(model, "fused"))
    assert seg.classifier_kind == "fused"
    res = seg.segment(sim.scan)
    f = res.features
    assert np.all(res.labels[f.valid] != 0)
    near = f.valid & (f.rng <= PROFILE.near_range_m)
    assert near.sum() > 1000
    assert {"features", "fused_model", "smoothing"} <= set(f.timing_ms)
    # the fused path calibrates with geometric α (it never runs the α network)
    assert f.alpha_source == "geometric"
    np.testing.assert_allclose(
        f.alpha[f.selected],
        GeometricAlpha().predict(f.normals[f.selected], f.beams[f.selected]), atol=1e-6)
    # the paper path stays available and leaves the near range unlabelled
    paper = seg.segment(sim.scan, classifier="modes")
    assert paper.features.alpha_source == "model"
    assert np.all(paper.labels[near] == 0)
    assert np.any(paper.labels[f.selected] != 0)


def test_version_selecting_fused_needs_the_model(model: FusedMLPClassifier) -> None:
    files = _version_files(model, "fused")
    del files[FUSED_FILE]
    with pytest.raises(ModelLoadError, match=FUSED_FILE):
        Segmenter.from_files(files)
    seg = Segmenter.from_files(dict(_version_files(model, "modes"), **{}))
    assert seg.classifier_kind == "modes" and seg.fused is not None
    modes_only = _version_files(model, "modes")
    del modes_only[FUSED_FILE]
    seg = Segmenter.from_files(modes_only)
    with pytest.raises(NotFitted):
        seg.segment(simulate(default_scene(), cols=512).scan, classifier="fused")


def test_feature_parameters_travel_with_the_model(model: FusedMLPClassifier) -> None:
    cfg = FusedConfig(hidden=(8,), epochs=3, params=FeatureParams(half_rows=1, knn=9),
                      smoothing=SmoothingParams(passes=2, centre_weight=3.0))
    loaded = FusedModel.from_bytes(model.to_onnx(fused_manifest(model, cfg, training_data=[])))
    assert loaded.params == cfg.params
    assert loaded.smoothing == cfg.smoothing
    clf = FusedClassifier.from_model(loaded)
    assert clf.params.half_rows == 1 and clf.smoothing.passes == 2
