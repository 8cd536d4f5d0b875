"""``make feature-audit``: every candidate feature set of the fused model on the transfer protocols.

    python -m app.fitting.feature_audit --data ../shared/data --out bench/feature_audit.json

How ``app.pipeline.features.DEFAULT_FEATURES`` and ``TRANSFERABLE_FEATURES`` were chosen. For
each set, with the shipped fused configuration otherwise:

* ``os1_blocks``: held-out blocks of RELLIS-3D ``os1/000001`` (paper and all-labelled mIoU);
  ``os1_blocks_coarser``: the same blocks sampled as at 2 and 3 times their range (paper);
* ``kitti_blocks``: held-out blocks of SemanticKITTI ``seq00`` frames 0-2 (SemanticKITTI groups);
* ``kitti_to_os1``: a model fitted on the three KITTI frames, run on the OS1 scan (another
  recording and sensor; paper protocol);
* ``os1_to_kitti``: the reverse (SemanticKITTI groups).

Selection rule (applied by hand when the defaults were set, recorded here): the set with the
best OS1 blocks that does not lose on ``kitti_to_os1``; for the HDL-64E the best KITTI blocks.
The coarse copies (``FusedConfig.coarse_copies``, set ``default, no coarse copies`` without
them): kept where they do not lose on ``os1_blocks`` and gain on ``os1_blocks_coarser``.

``--models`` (``make model-audit``, bench/model_audit.json) runs the same protocols on the
default features with one setting of the fused configuration changed at a time
(:data:`MODEL_SETS`: class weights, weight decay, width, rows per class, smoothing passes,
coarse copies) and on two more seeds, which say how far a change must move a number before it
is more than the seed's luck. The same rule applies.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.datasets import semantickitti
from app.errors import LidarSegError
from app.fitting.build_store import KITTI_FRAMES, OS1_LABELS, OS1_SCAN, kitti_q_fitter, load_pairs
from app.fitting.fused_stream import FusedPlan, fit_fused_streaming
from app.fitting.fused_train import FusedConfig, fit_fused
from app.fitting.labelled import (
    BLOCKS,
    LabelledScan,
    coarse_copies,
    fold_rows,
    fused_labels,
    geometric_segmenter,
    point_features,
    prepare,
)
from app.fitting.protocols import ProtocolScorers
from app.fitting.refit import fit_q
from app.fitting.scans import uploaded_items
from app.formats import semantic_ids
from app.pipeline.features import (
    DEFAULT_FEATURES,
    FEATURE_NAMES,
    POSITION_FEATURES,
    TRANSFERABLE_FEATURES,
    FeatureParams,
)
from app.pipeline.fused import SmoothingParams
from app.pipeline.segmenter import Segmenter
from app.profiles import builtin_profiles

#: The default features fitted without coarse copies (``FusedConfig.coarse_copies``), to
#: measure what the copies do.
NO_COPIES = "default, no coarse copies"

#: The candidate sets: name -> feature names.
FEATURE_SETS: dict[str, tuple[str, ...]] = {
    "default": DEFAULT_FEATURES,
    "default+position": (*DEFAULT_FEATURES, *POSITION_FEATURES),
    "catalogue": FEATURE_NAMES,
    "catalogue-position (transferable)": TRANSFERABLE_FEATURES,
    NO_COPIES: DEFAULT_FEATURES,
}

#: The model candidates (``--models``): the default features, one :class:`FusedConfig` setting
#: changed from the shipped one each (name -> overrides); the seeds measure the noise.
MODEL_SETS: dict[str, dict[str, Any]] = {
    "default": {},
    "seed 1": {"seed": 1},
    "seed 2": {"seed": 2},
    "class weights ^0.25": {"class_weight_power": 0.25},
    "class weights ^1 (balanced)": {"class_weight_power": 1.0},
    "l2 1e-3": {"l2": 1e-3},
    "64 hidden units": {"hidden": (64,)},
    "24,000 rows per class": {"max_rows_per_class": 24000},
    "2 smoothing passes": {"smoothing": SmoothingParams(passes=2)},
    "coarse copies 2x and 3x": {"coarse_copies": (2, 3)},
}


def _cross(model_cfg: FusedConfig, train: Sequence[LabelledScan],
           test: Sequence[LabelledScan], near_range_m: float, seg: Segmenter) -> dict[str, Any]:
    """Fit on every labelled point of ``train`` (and their coarse copies, made by ``seg``, the
    training scans' segmenter), score on ``test`` (features of the test scans computed with
    the model's own parameters, as a shipped model would)."""
    train = [*train, *(c for d in train for c in coarse_copies(d, seg, model_cfg.coarse_copies))]
    everything = [np.ones(len(d.scan), dtype=bool) for d in train]
    model = fit_fused(fold_rows(point_features(train, model_cfg), train, everything, model_cfg),
                      model_cfg)
    scorer = ProtocolScorers(near_range_m, any(d.truth is not None for d in test))
    for group, d in zip(point_features(test, model_cfg), test, strict=True):
        labels, _ = fused_labels(model, group[0], model_cfg.smoothing)
        scorer.add(d.labels, labels, d.features.rng, truth=d.truth)
    return {k: {"miou": v["miou"], "iou": v["iou"]} for k, v in scorer.result().items()}


def _describe(value: Any) -> Any:
    """A configuration override as JSON (tuples as lists, smoothing as its fields)."""
    if isinstance(value, SmoothingParams):
        return value.to_dict()
    return list(value) if isinstance(value, tuple) else value


def audit(data: Path, sets: Sequence[str] = tuple(FEATURE_SETS),
          models: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, Any]:
    """The four protocols for every named feature set, or with ``models`` for every named
    configuration override of the default features (see the module docstring)."""
    candidates: dict[str, tuple[tuple[str, ...], Mapping[str, Any]]] = (
        {name: (FEATURE_SETS[name], {}) for name in sets} if models is None
        else {name: (DEFAULT_FEATURES, over) for name, over in models.items()})
    profiles = builtin_profiles()
    ouster, hdl = profiles["ouster-os1-64"], profiles["velodyne-hdl64e"]
    (os_scan, os_labels), = load_pairs([(str(data / OS1_SCAN), str(data / OS1_LABELS))])
    kitti = load_pairs([(str(data / f"{f}.bin"), str(data / f"{f}.label")) for f in KITTI_FRAMES])
    q_sets = [(os_scan, os_labels, s, semantickitti.to_rellis(semantic_ids(lab)))
              for s, lab in kitti]
    q = fit_q(ouster, hdl, q_sets, kitti_q_fitter()).q_
    os_data = prepare(ouster, [(os_scan, os_labels)], [OS1_SCAN])
    k_data = prepare(hdl, kitti, list(KITTI_FRAMES), q=q, ontology="semantickitti")
    os_items = uploaded_items([(os_scan, os_labels)], [OS1_SCAN])
    k_items = uploaded_items(kitti, list(KITTI_FRAMES))
    out: dict[str, Any] = {"computed_on": {
        "os1_blocks": "held-out blocks of RELLIS-3D os1/000001",
        "os1_blocks_coarser": "the same held-out blocks with every 2nd / 3rd beam and 2 / 3 "
        "times wider cells (objects sampled as at 2 / 3 times their range), paper protocol",
        "kitti_blocks": "held-out blocks of SemanticKITTI seq00 frames 0-2",
        "kitti_to_os1": "fitted on SemanticKITTI seq00 frames 0-2, scored on RELLIS os1/000001",
        "os1_to_kitti": "fitted on RELLIS os1/000001, scored on SemanticKITTI seq00 0-2",
    }, "sets": {}}
    for name, (names, over) in candidates.items():
        copies: tuple[int, ...] = () if name == NO_COPIES else FusedConfig().coarse_copies
        cfg = FusedConfig(**{"features": names, "coarse_copies": copies, **over})
        kcfg = FusedConfig(**{"features": names, "params": FeatureParams(target_cols=1024),
                              "coarse_copies": copies, **over})
        val_os = fit_fused_streaming(FusedPlan(ouster, None, cfg, BLOCKS), os_items,
                                     final=False).validation
        v_os = val_os["fused_smoothed"]
        v_k = fit_fused_streaming(FusedPlan(hdl, q, kcfg, BLOCKS, "semantickitti"), k_items,
                                  final=False).validation["fused_smoothed"]
        out["sets"][name] = {
            "features": list(names),
            **({"config": {k: _describe(v) for k, v in over.items()}} if models is not None
               else {}),
            "os1_blocks": {k: v_os[k]["miou"] for k in ("paper_protocol", "all_labelled")},
            "os1_blocks_coarser": {k: v["paper_protocol"]["miou"]
                                   for k, v in val_os["coarser_sampling"].items()
                                   if k != "computed_on"},
            "kitti_blocks": v_k["semantickitti"]["iou"],
            "kitti_to_os1": _cross(kcfg, k_data, os_data, ouster.near_range_m,
                                   geometric_segmenter(hdl, q))["paper_protocol"],
            "os1_to_kitti": _cross(cfg, os_data, k_data, hdl.near_range_m,
                                   geometric_segmenter(ouster))["semantickitti"]["iou"],
        }
        print(json.dumps({name: out["sets"][name]}, default=float), file=sys.stderr, flush=True)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--out", default="bench/feature_audit.json")
    p.add_argument("--set", action="append", choices=sorted({*FEATURE_SETS, *MODEL_SETS}),
                   help="audit only these sets (default: all)")
    p.add_argument("--models", action="store_true",
                   help="audit the model candidates (MODEL_SETS) instead of the feature sets")
    args = p.parse_args(argv)
    known = MODEL_SETS if args.models else FEATURE_SETS
    chosen = args.set or list(known)
    unknown = [n for n in chosen if n not in known]
    if unknown:
        print(f"feature_audit: error: {unknown[0]!r} is not a "
              f"{'model' if args.models else 'feature'} set; choose from {sorted(known)}",
              file=sys.stderr)
        return 2
    try:
        result = (audit(Path(args.data), models={n: MODEL_SETS[n] for n in chosen})
                  if args.models else audit(Path(args.data), chosen))
    except LidarSegError as exc:
        print(f"feature_audit: error: {exc}", file=sys.stderr)
        return 2
    Path(args.out).write_text(json.dumps(result, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
