"""Evaluation of a served profile on labelled scans (SPEC ``eval`` and its protocols)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from app.fitting.protocols import ProtocolScorer
from app.formats import read_labels, read_scan, semantic_ids


def evaluate_files(
    service: Any, sensor: str, files: Sequence[tuple[str, str]], *, min_range_m: float | None,
    protocol: str = "paper",
) -> dict[str, Any]:
    """Segment every (scan, labels) file pair with ``sensor`` and score it by ``protocol``
    (:mod:`app.fitting.protocols`: ``paper``, ``all-labelled``, ``semantickitti``).

    Predictions are made on the whole scan; ``min_range_m`` (None: every range) limits the
    scored points of the first two protocols. IoU in percent. Raises BadInput when a label
    file holds ids outside the protocol's ontology (before anything is segmented).
    """
    scorer = ProtocolScorer(protocol, min_range_m)
    pairs = []
    for scan_path, label_path in files:
        scan = read_scan(scan_path)
        gt = semantic_ids(read_labels(label_path, n_points=len(scan)))
        scorer.check_labels(gt)
        pairs.append((scan, gt))
    version = None
    for scan, gt in pairs:
        result, _ = service.segment(scan, sensor=sensor, intensity_scale=None)
        version = result.version
        scorer.add(gt, result.labels, result.features.rng)
    out = scorer.result()
    return {"sensor": sensor, "profile_version": version, **out}
