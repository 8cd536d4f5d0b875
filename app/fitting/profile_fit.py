"""Reference-sensor versions (Ouster): α network, mode table and fused model fitted together,
and the selection of the classifier a version serves.

Every fit goes through :meth:`Segmenter.features`, the function the service runs per scan, so
the statistics are taken on exactly the quantities that are served. Validation within the
scans is on *held-out blocks* (:data:`app.fitting.labelled.BLOCKS`: contiguous 45° azimuth
blocks with a guard band): everything that is fitted (α ground truth maxima, the α network, the
mode table, the fused model) is fitted on the other blocks only and scored on the held-out
one. Interleaved narrow sectors share every object's range and place with the training data
and rewarded position priors that did not transfer to a new scan (DESIGN §7), so they are
reported beside, never used to choose. The fused model is fitted and validated by the
streamed fit every fused fit uses (:mod:`app.fitting.fused_stream`); refits of an existing
version's parts are :mod:`app.fitting.refit`'s; validation across recordings and sensors is
:mod:`app.fitting.build_store`'s.

A reference version carries both classifiers (the paper's mode table and the fused model of
``app.fitting.fused_train``); its profile selects the one that validates better on the paper
protocol and the report says so (``classifier_selection``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter
from app.fitting.alpha_train import AlphaNetRegressor, alpha_ground_truth
from app.fitting.cluster import ScanMapper
from app.fitting.fused_stream import FusedPlan, fit_fused_streaming, fused_model_entry
from app.fitting.fused_train import FusedConfig
from app.fitting.labelled import (
    BLOCKS,
    CLASS_IDS,
    INTERLEAVED,
    FoldSpec,
    LabelledScan,
    predict_modes,
    prepare,
    reflectivity,
    validation_header,
)
from app.fitting.modes import ModeTableFitter
from app.fitting.protocols import ProtocolScorers
from app.fitting.scans import uploaded_items
from app.pipeline.alpha import AlphaPredictor, GeometricAlpha
from app.pipeline.classify import ModeTable
from app.pipeline.segmenter import (
    ALPHA_FILE,
    FUSED_FILE,
    MODES_FILE,
    PROFILE_FILE,
    REPORT_FILE,
    ScanFeatures,
)
from app.profiles import CLASS_NAMES, PAPER_CLASSES, SensorProfile
from app.reports.stats import collect_plot_data
from app.scan import Scan

Selection = Literal["auto", "modes", "fused"]
#: Networks averaged in every fused model of the default store (``FusedConfig.members``).
#: Measured on the whole store against one network (held-out blocks, paper protocol): OS1-64
#: 38.28 -> 38.62 (2x/3x coarser sampling 36.52/34.65 -> 38.27/36.27), VLP-32C 30.25 -> 31.10,
#: HDL-64E 47.75 -> 48.77; the OS1 model on the VLP-32C recording 26.04 -> 26.53. Three members
#: of 20 epochs each (one network's fitting time) lose instead: OS1 blocks 37.54, 3x 32.75.
#: Costs ~1.7 ms per OS1-64 scan in process (11.8 -> 13.5 ms p50) and three times the fit.
STORE_MEMBERS = 3
#: The fused configuration of the default store (see ``app.fitting.fused_train``).
DEFAULT_FUSED = FusedConfig(members=STORE_MEMBERS)


@dataclass
class FittedVersion:
    """A profile version ready to publish: its files and what the fit found."""

    files: dict[str, bytes]
    report: dict[str, Any]
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AlphaConfig:
    """Hyper-parameters of the α ground truth and network (recorded in every report)."""

    bin_width_m: float = 0.5
    min_range_m: float = 6.0
    max_range_m: float = 60.0
    hidden: tuple[int, ...] = (32, 32)
    epochs: int = 30
    seed: int = 0


def _features_matrix(f: ScanFeatures, idx: np.ndarray) -> npt.NDArray[np.float32]:
    return np.concatenate([f.normals[idx], f.beams[idx]], axis=1).astype(np.float32)


def _alpha_targets(
    data: Sequence[LabelledScan], masks: Sequence[np.ndarray], cfg: AlphaConfig
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """(X (M,6) [n, l], y (M,) α_gt rad) of the points inside ``masks`` (eq. 6 per scan)."""
    xs, ys = [], []
    for d, m in zip(data, masks, strict=True):
        f = d.features
        use = m & f.selected
        gt, ok = alpha_ground_truth(
            np.where(use, f.intensity, np.nan), f.rng, np.where(use, d.labels, 0),
            CLASS_IDS, bin_width_m=cfg.bin_width_m, min_range_m=cfg.min_range_m,
            max_range_m=cfg.max_range_m,
        )
        idx = np.flatnonzero(ok & use)
        xs.append(_features_matrix(f, idx))
        ys.append(gt[idx].astype(np.float32))
    return np.concatenate(xs), np.concatenate(ys)


def fit_alpha(
    data: Sequence[LabelledScan], masks: Sequence[np.ndarray], cfg: AlphaConfig
) -> tuple[AlphaNetRegressor, dict[str, Any]]:
    """Train the α network on eq. 6 ground truth; report its MAE and geometric α's."""
    x, y = _alpha_targets(data, masks, cfg)
    if y.size < 100:
        raise InvalidParameter(
            f"only {y.size} labelled points of the five classes lie between {cfg.min_range_m} "
            f"and {cfg.max_range_m} m; at least 100 are needed to fit the α model"
        )
    net = AlphaNetRegressor(hidden=cfg.hidden, epochs=cfg.epochs, seed=cfg.seed).fit(x, y)
    geo = np.arccos(np.clip(np.abs(np.sum(x[:, :3] * x[:, 3:], axis=1)), 0, 1))
    stats = {
        "training_points": int(y.size),
        "mae_rad": float(np.mean(np.abs(net.predict(x) - y))),
        "geometric_mae_rad": float(np.mean(np.abs(geo - y))),
    }
    return net, stats


def fit_modes(
    data: Sequence[LabelledScan],
    rhos: Sequence[np.ndarray],
    masks: Sequence[np.ndarray],
    *,
    allow_missing: bool = False,
) -> ModeTable:
    """Mode table from the ρ̂ of the labelled points inside ``masks``.

    ``allow_missing`` (used inside validation folds, where a held-out sector may hold all of a
    small class) leaves out classes with too few points instead of refusing the fit.
    """
    fitter = ModeTableFitter(classes=PAPER_CLASSES, allow_missing=allow_missing)
    for d, rho, m in zip(data, rhos, masks, strict=True):
        use = m & d.features.selected
        fitter.partial_fit(rho[use], d.labels[use], d.features.rng[use])
    return fitter.table_


#: Protocols of every fold validation: report key -> (ProtocolScorer protocol, min range).
#: ``paper_protocol``: the five classes beyond the near range; ``all_ranges``: the five at
#: every range; ``all_labelled``: every labelled point beyond the near range (another class
#: predicted as one of the five is a false positive of it).
FOLD_PROTOCOLS: dict[str, str] = {
    "paper_protocol": "paper", "all_ranges": "paper", "all_labelled": "all-labelled",
}
def validate_folds(
    data: Sequence[LabelledScan],
    profile: SensorProfile,
    cfg: AlphaConfig | None,
    fixed_alpha: AlphaPredictor | None = None,
    folds: FoldSpec = BLOCKS,
) -> dict[str, Any]:
    """Held-out scores of the mode-table path (the fused model's are
    :func:`app.fitting.fused_stream.fit_fused_streaming`'s, on the same folds).

    With ``cfg`` the α network is retrained inside every fold (and geometric α is scored
    beside it); with ``fixed_alpha`` only the mode table is refitted per fold.
    """
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    masks = [folds.masks(d.scan.xyz) for d in data]
    sk = any(d.truth is not None and d.ontology == "semantickitti" for d in data)
    near = profile.near_range_m
    scorers: dict[str, ProtocolScorers] = {"alpha_model": ProtocolScorers(near, sk)}
    if cfg is not None:
        scorers["geometric_alpha"] = ProtocolScorers(near, sk)
    alpha_mae = []
    for k in range(folds.n_folds):
        train = [m[k][0] for m in masks]
        test = [m[k][1] for m in masks]
        models: dict[str, AlphaPredictor] = {}
        if cfg is not None:
            net, _ = fit_alpha(data, train, cfg)
            models["alpha_model"] = net
            models["geometric_alpha"] = GeometricAlpha()
            x, y = _alpha_targets(data, test, cfg)
            if y.size:
                alpha_mae.append(float(np.mean(np.abs(net.predict(x) - y))))
        else:
            assert fixed_alpha is not None
            models["alpha_model"] = fixed_alpha
        for name, model in models.items():
            rhos = [reflectivity(d.features, model, alpha_max) for d in data]
            table = fit_modes(data, rhos, train, allow_missing=True)
            for d, rho, t in zip(data, rhos, test, strict=True):
                scorers[name].add(d.labels, predict_modes(table, d.features, rho),
                                  d.features.rng, t, d.truth)
    out = validation_header(folds, near, sk)
    out["models"] = {
        "alpha_model": "mode table on rho with the alpha network (the paper's path)",
        "geometric_alpha": "mode table on rho with alpha = arccos|n.l|",
    }
    for name, sc in scorers.items():
        out[name] = sc.result()
    if alpha_mae:
        out["alpha_model"]["heldout_alpha_mae_rad"] = round(float(np.mean(alpha_mae)), 4)
    return out


def select_min_confidence(validation: dict[str, Any]) -> dict[str, Any]:
    """The ``min_confidence`` a fused version serves with: the threshold of
    :data:`CONFIDENCE_GRID` with the best held-out all-labelled mIoU, unless it costs more than
    one point of paper-protocol mIoU against no threshold (then the best one that does not)."""
    grid = validation.get("fused_confidence") or {}
    if not grid:
        return {"selected": 0.0, "criterion": "no fused validation"}
    base = grid["0"]["paper_protocol"]["miou"]
    ok = {t: r for t, r in grid.items() if r["paper_protocol"]["miou"] >= base - 1.0}
    best = max(ok, key=lambda t: (ok[t]["all_labelled"]["miou"], -float(t)))
    return {
        "selected": float(best),
        "criterion": "the best held-out all-labelled mIoU among the thresholds that keep the "
        "paper-protocol mIoU within 1 point of no threshold",
        "candidates": {t: {"paper_protocol_miou": r["paper_protocol"]["miou"],
                           "all_labelled_miou": r["all_labelled"]["miou"]}
                       for t, r in grid.items()},
    }


def _class_stats(data: Sequence[LabelledScan], rhos: Sequence[np.ndarray]) -> dict[str, Any]:
    out = {}
    for name, cid in PAPER_CLASSES.items():
        vals = np.concatenate(
            [r[(d.labels == cid) & d.features.selected] for d, r in zip(data, rhos, strict=True)]
        )
        out[name] = {"points": int(vals.size)}
    return out


def _miou(validation: dict[str, Any], model: str, protocol: str = "paper_protocol") -> float:
    entry = validation.get(model) or {}
    return float(entry.get(protocol, {}).get("miou", float("nan")))


def _select_classifier(
    validation: dict[str, Any], modes_key: str, fused_key: str, choice: Selection
) -> dict[str, Any]:
    """The classifier a version selects, and why (the report's ``classifier_selection``)."""
    m = _miou(validation, modes_key)
    f = _miou(validation, fused_key)
    if choice == "auto":
        kind = "fused" if np.isfinite(f) and not (np.isfinite(m) and m >= f) else "modes"
        why = ("the better held-out-block mIoU on the paper protocol (range > near range, the "
               "five classes)")
    else:
        kind = choice
        why = "requested by the caller"
    return {
        "selected": kind,
        "criterion": why,
        "candidates": {
            "modes": {"validation": modes_key, "paper_protocol_miou": m,
                      "all_ranges_miou": _miou(validation, modes_key, "all_ranges"),
                      "all_labelled_miou": _miou(validation, modes_key, "all_labelled")},
            "fused": {"validation": fused_key, "paper_protocol_miou": f,
                      "all_ranges_miou": _miou(validation, fused_key, "all_ranges"),
                      "all_labelled_miou": _miou(validation, fused_key, "all_labelled")},
        },
    }


def fit_reference_version(
    profile: SensorProfile,
    pairs: Sequence[tuple[Scan, np.ndarray]],
    *,
    sources: Sequence[str] = (),
    cfg: AlphaConfig = AlphaConfig(),
    folds: FoldSpec = BLOCKS,
    fused: FusedConfig | None = DEFAULT_FUSED,
    classifier: Selection = "auto",
    interleaved: bool = False,
    mapper: ScanMapper | None = None,
) -> FittedVersion:
    """A complete reference-sensor version (Ouster): α network, mode table, fused model, report.

    Both classifiers are validated on the same held-out blocks; ``classifier="auto"`` makes the
    version's profile select the one with the better paper-protocol mIoU (``fused=None``: the
    mode table only); the fused model's ``min_confidence`` is selected on them too
    (:func:`select_min_confidence`). ``interleaved`` also scores the fused model on the
    earlier interleaved sectors (``validation_interleaved``, for comparison only).
    ``mapper``: where the fused fits' per-scan work and fold models run (default in this
    process; the models do not depend on it).
    """
    t0 = time.perf_counter()
    data = prepare(profile, pairs, sources)
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    net, alpha_stats = fit_alpha(data, everything, cfg)
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    rhos = [reflectivity(d.features, net, alpha_max) for d in data]
    table = fit_modes(data, rhos, everything)
    validation = validate_folds(data, profile, cfg, folds=folds)
    items = uploaded_items(pairs, [d.source for d in data], recording="fit")
    fused_fit = None
    if fused is not None:
        # The fused model through the streaming fit every other fused fit uses, on the same
        # held-out blocks (one recording: blocks within it).
        fused_fit = fit_fused_streaming(FusedPlan(profile, None, fused, folds), items,
                                        mapper=mapper)
        validation.update({k: v for k, v in fused_fit.validation.items()
                           if k not in ("method", "computed_on", "protocol", "models")})
        validation["models"].update(fused_fit.validation["models"])
    a, g = validation["alpha_model"], validation["geometric_alpha"]
    manifest = {
        "inputs": {"nl": "float32 [N, 6] = [nx, ny, nz, lx, ly, lz]"},
        "normal_convention": "unit surface normal oriented towards the sensor (n . l <= 0)",
        "beam_convention": "unit vector from the sensor to the point (xyz / range)",
        "output": "alpha: float32 angle of incidence in radians, [0, pi/2]",
        "target": "paper eq. 6: per class and range bin, alpha = arccos(I / max I)",
        "config": cfg.__dict__ | {"hidden": list(cfg.hidden)},
        "training_data": [d.source for d in data],
        "metrics": alpha_stats,
    }
    files: dict[str, bytes] = {}
    fused_entry: dict[str, Any] | None = None
    if fused is not None:
        assert fused_fit is not None
        files[FUSED_FILE], fused_entry = fused_model_entry(fused_fit, fused, "blocks")
        fused_key = "fused_smoothed" if fused.smoothing.passes else "fused"
        selection = _select_classifier(validation, "alpha_model", fused_key, classifier)
        confidence = select_min_confidence(validation)
    else:
        if classifier == "fused":
            raise InvalidParameter("classifier 'fused' needs a fused configuration")
        selection = _select_classifier(validation, "alpha_model", "none", "modes")
        confidence = {"selected": 0.0, "criterion": "no fused model"}
    profile = profile.model_copy(update={"classifier": selection["selected"],
                                         "min_confidence": confidence["selected"]})
    report = {
        "profile": profile.name,
        "kind": "reference profile: alpha network + mode table"
        + (" + fused model" if fused is not None else ""),
        "data": [{"source": d.source, "points": len(d.scan),
                  "intensity_scale": d.features.intensity_scale,
                  "organised": d.features.organised} for d in data],
        "alpha_model": alpha_stats | {
            "computed_on": {
                "mae_rad": "in-sample: the eq. 6 targets the network was trained on",
                "geometric_mae_rad": "in-sample: the same points",
                "heldout_mae_rad": "held-out blocks: a network fitted on the other blocks",
                "beats_geometric_alpha_on_class_separation": "held-out blocks",
            },
            "heldout_mae_rad": a.get("heldout_alpha_mae_rad"),
            "beats_geometric_alpha_on_class_separation": bool(
                a["paper_protocol"]["miou"] > g["paper_protocol"]["miou"]
            ),
            "separation_measure": "held-out-block mIoU (paper protocol) of the mode table "
            "with the alpha network vs with geometric alpha = arccos|n.l|",
        },
        "mode_table": table.to_dict() | {"computed_on": "fitted on every labelled point"},
        "fused_model": fused_entry,
        "classifier_selection": selection,
        "min_confidence_selection": confidence,
        "class_points": _class_stats(data, rhos),
        "validation": validation,
        "fit_seconds": round(time.perf_counter() - t0, 1),
    }
    if interleaved and fused is not None:
        report["validation_interleaved"] = fit_fused_streaming(
            FusedPlan(profile, None, fused, INTERLEAVED), items, final=False,
            mapper=mapper).validation
    report["plots"] = collect_plot_data(
        data, rhos, alpha_model=net, alpha_bin_width_m=cfg.bin_width_m,
        alpha_min_range_m=cfg.min_range_m, alpha_max_range_m=cfg.max_range_m,
    )
    files.update({
        PROFILE_FILE: profile.model_dump_json(indent=2).encode(),
        ALPHA_FILE: net.to_onnx(manifest),
        MODES_FILE: json.dumps(table.to_dict(), indent=2).encode(),
        REPORT_FILE: json.dumps(report, indent=2, default=float).encode(),
    })
    return FittedVersion(files, report, {"modes": _modes_summary(table),
                                         "classifier": selection["selected"]})


def _modes_summary(table: ModeTable) -> dict[str, float]:
    d = table.to_dict()
    return {CLASS_NAMES.get(int(c), str(c)): float(m)
            for c, m in zip(d["class_ids"], d["modes"], strict=True)}


