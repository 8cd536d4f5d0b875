"""Evaluation protocols (SPEC "Evaluation protocols"): exact counts on hand-made labels."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import InvalidParameter
from app.fitting.protocols import ProtocolScorer, ProtocolScorers

# ground truth (RELLIS ids), prediction, range (m)
GT = np.array([3, 3, 4, 23, 23, 0, 17, 31, 3], dtype=np.uint32)
PRED = np.array([3, 4, 4, 3, 23, 3, 17, 0, 3], dtype=np.uint32)
RNG = np.array([10, 10, 10, 10, 10, 10, 10, 10, 2.0], dtype=np.float32)


def test_paper_protocol_counts_the_five_classes_beyond_the_near_range() -> None:
    r = ProtocolScorer("paper", 6.0).add(GT, PRED, RNG).result()
    assert r["points"] == 5  # 3, 3, 4, 17, 31 beyond 6 m; concrete and void not scored
    assert r["iou"]["grass"] == 50.0  # TP 1, FN 1 (called tree)
    assert r["iou"]["tree"] == 50.0  # TP 1, FP 1 (the grass point)
    assert r["iou"]["person"] == 100.0
    assert r["iou"]["puddle"] == 0.0  # its only point got 0: a miss
    assert r["iou"]["bush"] is None  # absent from truth and prediction
    assert r["miou"] == pytest.approx((50 + 50 + 100 + 0) / 4, abs=0.01)


def test_all_labelled_counts_other_classes_as_false_positives() -> None:
    r = ProtocolScorer("all-labelled", 6.0).add(GT, PRED, RNG).result()
    assert r["points"] == 7  # + the two concrete points; void never
    assert r["iou"]["grass"] == pytest.approx(100 / 3, abs=0.01)  # + concrete called grass
    every_range = ProtocolScorer("all-labelled", None).add(GT, PRED, RNG).result()
    assert every_range["points"] == 8


def test_semantickitti_groups_and_every_range() -> None:
    gt = np.array([72, 72, 70, 71, 40, 30, 0, 1, 254], dtype=np.uint32)
    pred = np.array([3, 10, 4, 19, 3, 17, 3, 3, 8], dtype=np.uint32)
    rng = np.full(gt.size, 3.0, dtype=np.float32)  # near range: scored all the same
    r = ProtocolScorer("semantickitti").add(gt, pred, rng).result()
    assert r["points"] == 7  # unlabelled (0) and outlier (1) are not scored
    assert r["iou"]["vegetation"] == 100.0  # tree and bush both count as vegetation
    assert r["iou"]["terrain"] == pytest.approx(100 / 3, abs=0.01)  # 1 TP, 1 FN, 1 FP (road)
    assert r["iou"]["person"] == 50.0  # 30 right, 254 called vehicle


def test_labels_of_the_wrong_ontology_are_refused() -> None:
    with pytest.raises(InvalidParameter, match="SemanticKITTI"):
        ProtocolScorer("paper").check_labels(np.array([40, 48, 50], dtype=np.uint32))
    with pytest.raises(InvalidParameter, match="not SemanticKITTI ids"):
        ProtocolScorer("semantickitti").check_labels(np.array([3, 19, 31], dtype=np.uint32))
    with pytest.raises(InvalidParameter):
        ProtocolScorer("kitti")


def test_scorers_share_a_mask_without_changing_it() -> None:
    # one test mask for every protocol: a scorer that narrowed it in place would hide the
    # other classes from the all-labelled count (a bug seen while building this)
    mask = np.ones(GT.size, dtype=bool)
    r = ProtocolScorers(6.0).add(GT, PRED, RNG, mask).result()
    assert mask.all()
    assert r["all_ranges"]["points"] == 6 and r["all_labelled"]["points"] == 7
    assert np.asarray(r["paper_protocol"]["confusion"]).shape == (5, 6)
    assert np.asarray(r["all_labelled"]["confusion"]).shape == (6, 6)
