"""Fitting whole profile versions: the one code path behind the CLI, the API and the store build.

Every fit goes through :meth:`Segmenter.features`, the function the service runs per scan, so
the statistics are taken on exactly the quantities that are served. Validation is always on
*spatial folds* (azimuth sectors with a guard band, ``app.fitting.validation``): everything that
is fitted (α ground truth maxima, the α network, the mode table, the fused model) is fitted on
the training sectors only and scored on the held-out sector. We have one labelled scan; an
in-sample score would say nothing about generalisation.

A reference version carries both classifiers (the paper's mode table and the fused model of
``app.fitting.fused_train``); its profile selects the one that validates better on the paper
protocol and the report says so (``classifier_selection``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter
from app.fitting.alpha_train import AlphaNetRegressor, alpha_ground_truth
from app.fitting.fused_train import (
    FusedConfig,
    FusedMLPClassifier,
    fit_fused,
    fused_manifest,
    training_rows,
)
from app.fitting.metrics import confusion_matrix, eval_mask, iou_per_class, miou
from app.fitting.modes import ModeTableFitter
from app.fitting.qr import QFitter
from app.fitting.validation import azimuth_sector_folds
from app.formats import semantic_ids
from app.pipeline.alpha import AlphaPredictor, GeometricAlpha
from app.pipeline.calibration import calibrated_intensity
from app.pipeline.classify import ModeClassifier, ModeTable
from app.pipeline.features import PointFeatures, compute_features, phases
from app.pipeline.fused import SmoothingParams, smooth_labels
from app.pipeline.segmenter import (
    ALPHA_FILE,
    FUSED_FILE,
    MODES_FILE,
    PROFILE_FILE,
    Q_FILE,
    REPORT_FILE,
    ScanFeatures,
    Segmenter,
)
from app.profiles import CLASS_NAMES, PAPER_CLASSES, QModel, SensorProfile
from app.reports.stats import collect_plot_data, plot_data_for_version
from app.scan import Scan

Labels = npt.NDArray[np.uint32]
CLASS_IDS = list(PAPER_CLASSES.values())
Selection = Literal["auto", "modes", "fused"]
#: The fused configuration of the default store (see ``app.fitting.fused_train``).
DEFAULT_FUSED = FusedConfig()


@dataclass
class FittedVersion:
    """A profile version ready to publish: its files and what the fit found."""

    files: dict[str, bytes]
    report: dict[str, Any]
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass
class LabelledScan:
    """A scan, its per-point features (geometric α) and its semantic ids (N,) uint32."""

    scan: Scan
    features: ScanFeatures
    labels: Labels
    source: str


@dataclass(frozen=True)
class AlphaConfig:
    """Hyper-parameters of the α ground truth and network (recorded in every report)."""

    bin_width_m: float = 0.5
    min_range_m: float = 6.0
    max_range_m: float = 60.0
    hidden: tuple[int, ...] = (32, 32)
    epochs: int = 30
    seed: int = 0


def _digest(scan: Scan) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(scan.xyz).tobytes())
    h.update(np.ascontiguousarray(scan.intensity).tobytes())
    return h.hexdigest()[:16]


def prepare(
    profile: SensorProfile, pairs: Sequence[tuple[Scan, np.ndarray]], sources: Sequence[str] = (),
    q: QModel | None = None,
) -> list[LabelledScan]:
    """Features (with geometric α) and semantic ids of every labelled scan.

    ``q``: the profile's Velodyne -> Ouster conversion (None for the reference sensor), so that
    a converted profile is fitted on the intensities it serves. Raises InvalidParameter when a
    label array does not have one entry per point.
    """
    seg = Segmenter(profile, GeometricAlpha(), None, q)
    out = []
    for i, (scan, raw_labels) in enumerate(pairs):
        labels = np.asarray(raw_labels)
        if labels.shape != (len(scan),):
            raise InvalidParameter(
                f"labels of scan {i + 1} have {labels.size} entries but the scan has "
                f"{len(scan)} points; upload the .label file that belongs to this scan"
            )
        src = sources[i] if i < len(sources) else f"upload {i + 1} ({_digest(scan)})"
        out.append(LabelledScan(scan, seg.features(scan), semantic_ids(labels), src))
    return out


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


def reflectivity(f: ScanFeatures, alpha_model: AlphaPredictor, alpha_max_rad: float) -> np.ndarray:
    """ρ̂ (N,) f32 of the selected points with another α model (NaN elsewhere)."""
    idx = np.flatnonzero(f.selected)
    rho = np.full(f.rng.shape, np.nan, dtype=np.float32)
    alpha = alpha_model.predict(f.normals[idx], f.beams[idx])
    rho[idx] = calibrated_intensity(f.intensity[idx], f.rng[idx], alpha, alpha_max_rad)
    return rho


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


def _scores(confusion: np.ndarray) -> dict[str, Any]:
    iou = iou_per_class(confusion, CLASS_IDS)
    return {
        "iou": {CLASS_NAMES[c]: round(float(v), 2) for c, v in iou.items()},
        "miou": round(float(miou(iou)), 2),
        "confusion": confusion.tolist(),  # rows: true class, columns: predicted (+ other)
    }


class _FoldScorer:
    """Accumulates confusion matrices of held-out sectors for both evaluation protocols."""

    def __init__(self, near_range_m: float) -> None:
        self.near = near_range_m
        k = len(CLASS_IDS)
        self.paper = np.zeros((k, k + 1), dtype=np.int64)
        self.all = np.zeros((k, k + 1), dtype=np.int64)

    def add(self, labels: Labels, pred: Labels, rng: np.ndarray, test: np.ndarray) -> None:
        for conf, min_r in ((self.paper, self.near), (self.all, None)):
            m = eval_mask(labels, rng, min_r, CLASS_IDS) & test
            conf += confusion_matrix(labels[m], pred[m], CLASS_IDS)

    def result(self) -> dict[str, Any]:
        return {"paper_protocol": _scores(self.paper), "all_ranges": _scores(self.all)}


def _predict(table: ModeTable, f: ScanFeatures, rho: np.ndarray) -> Labels:
    pred = np.zeros(rho.shape, dtype=np.uint32)
    idx = np.flatnonzero(f.selected)
    pred[idx] = ModeClassifier(table).predict(rho[idx])
    return pred


def point_features(
    data: Sequence[LabelledScan], cfg: FusedConfig
) -> list[list[PointFeatures]]:
    """The fused features of every labelled scan, one per column grouping (label-free:
    computed once and shared by all folds, exactly as the service computes them on a whole
    scan). Element 0 is the grouping that is served; all groupings are training data (the
    same definition, as if the scan had started a few columns later: 4x the rows of a
    2048-column scan)."""
    return [[compute_features(d.scan.xyz, d.features, d.features.grid, cfg.params,
                              cfg.features, phase=p)
             for p in phases(d.features.grid, cfg.params)] for d in data]


def _rows(
    pfs: Sequence[Sequence[PointFeatures]], data: Sequence[LabelledScan],
    masks: Sequence[np.ndarray], cfg: FusedConfig,
) -> list[tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]]:
    return [training_rows(pf, d.labels, m, cfg)
            for group, d, m in zip(pfs, data, masks, strict=True) for pf in group]


def _fused_labels(
    model: FusedMLPClassifier, pf: PointFeatures, smoothing: SmoothingParams
) -> Labels:
    logits = model.predict_logits(pf.matrix)
    return smooth_labels(logits, pf, tuple(int(c) for c in model.classes_), smoothing)


def validate_folds(
    data: Sequence[LabelledScan],
    profile: SensorProfile,
    cfg: AlphaConfig | None,
    fixed_alpha: AlphaPredictor | None = None,
    n_folds: int = 4,
    fused: FusedConfig | None = None,
    fused_features: Sequence[Sequence[PointFeatures]] | None = None,
    modes: bool = True,
) -> dict[str, Any]:
    """Spatial-fold scores of the mode-table path and (with ``fused``) the fused model.

    With ``cfg`` the α network is retrained inside every fold (and geometric α is scored
    beside it); with ``fixed_alpha`` only the mode table is refitted per fold; ``modes=False``
    skips the mode table. The fused model is fitted per fold on the training sectors and scored
    without (``fused``) and with (``fused_smoothed``) its neighbourhood smoothing.
    """
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    folds = [fold_masks(d.scan.xyz, n_folds) for d in data]
    scorers: dict[str, _FoldScorer] = {}
    if modes:
        scorers["alpha_model"] = _FoldScorer(profile.near_range_m)
        if cfg is not None:
            scorers["geometric_alpha"] = _FoldScorer(profile.near_range_m)
    pfs: Sequence[Sequence[PointFeatures]] = []
    if fused is not None:
        scorers["fused"] = _FoldScorer(profile.near_range_m)
        scorers["fused_smoothed"] = _FoldScorer(profile.near_range_m)
        pfs = fused_features if fused_features is not None else point_features(data, fused)
    alpha_mae = []
    for k in range(n_folds):
        train = [f[k][0] for f in folds]
        test = [f[k][1] for f in folds]
        models: dict[str, AlphaPredictor] = {}
        if modes and cfg is not None:
            net, _ = fit_alpha(data, train, cfg)
            models["alpha_model"] = net
            models["geometric_alpha"] = GeometricAlpha()
            x, y = _alpha_targets(data, test, cfg)
            if y.size:
                alpha_mae.append(float(np.mean(np.abs(net.predict(x) - y))))
        elif modes:
            assert fixed_alpha is not None
            models["alpha_model"] = fixed_alpha
        for name, model in models.items():
            rhos = [reflectivity(d.features, model, alpha_max) for d in data]
            table = fit_modes(data, rhos, train, allow_missing=True)
            for d, rho, t in zip(data, rhos, test, strict=True):
                scorers[name].add(d.labels, _predict(table, d.features, rho), d.features.rng, t)
        if fused is not None:
            net_f = fit_fused(_rows(pfs, data, train, fused), fused)
            for group, d, t in zip(pfs, data, test, strict=True):
                pf, rng = group[0], d.features.rng
                scorers["fused"].add(d.labels, _fused_labels(net_f, pf, SmoothingParams(0)),
                                     rng, t)
                scorers["fused_smoothed"].add(
                    d.labels, _fused_labels(net_f, pf, fused.smoothing), rng, t
                )
    out: dict[str, Any] = {
        "method": f"{n_folds} spatial folds of interleaved {SECTOR_DEG:g}-degree azimuth sectors "
        f"with a {GUARD_DEG:g}-degree guard band; everything fitted on the training sectors "
        "only, scored on the held-out sectors; confusion pooled over folds",
        "protocol": {
            "paper_protocol": f"points of the five classes with range > {profile.near_range_m} m",
            "all_ranges": "points of the five classes at every range (near-range points are "
            "unlabelled by the paper's method and count as misses)",
        },
        "models": {
            "alpha_model": "mode table on rho with the alpha network (the paper's path)",
            "geometric_alpha": "mode table on rho with alpha = arccos|n.l|",
            "fused": "fused intensity + geometry model, no smoothing",
            "fused_smoothed": "fused model + neighbourhood smoothing (what 'fused' serves)",
        },
    }
    for name, sc in scorers.items():
        out[name] = sc.result()
    if alpha_mae:
        out["alpha_model"]["heldout_alpha_mae_rad"] = round(float(np.mean(alpha_mae)), 4)
    return out


#: Validation sectors: 10° wide, interleaved over the folds, with a 1.5° guard band (8.5 columns
#: of a 2048-column scan): wider than any neighbourhood the pipeline looks at (the normals'
#: ±4 columns; the fused features' windows reach 7 columns = 1.2° at 4 columns per cell).
SECTOR_DEG = 10.0
GUARD_DEG = 1.5


def fold_masks(xyz: np.ndarray, n_folds: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(train, test) masks of the spatial folds every report uses."""
    return azimuth_sector_folds(xyz, n_folds=n_folds, guard_deg=GUARD_DEG, sector_deg=SECTOR_DEG)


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
        why = ("the better spatial-fold mIoU on the paper protocol (range > near range, the "
               "five classes)")
    else:
        kind = choice
        why = "requested by the caller"
    return {
        "selected": kind,
        "criterion": why,
        "candidates": {
            "modes": {"validation": modes_key, "paper_protocol_miou": m,
                      "all_ranges_miou": _miou(validation, modes_key, "all_ranges")},
            "fused": {"validation": fused_key, "paper_protocol_miou": f,
                      "all_ranges_miou": _miou(validation, fused_key, "all_ranges")},
        },
    }


def _fit_fused_model(
    data: Sequence[LabelledScan], pfs: Sequence[Sequence[PointFeatures]], cfg: FusedConfig,
    validation: dict[str, Any],
) -> tuple[bytes, dict[str, Any]]:
    """The fused model fitted on every labelled point, as ONNX bytes, and its report entry."""
    t0 = time.perf_counter()
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    rows = _rows(pfs, data, everything, cfg)
    model = fit_fused(rows, cfg)
    metrics = {key: validation[key] for key in ("fused", "fused_smoothed") if key in validation}
    manifest = fused_manifest(model, cfg, training_data=[d.source for d in data],
                              metrics={"spatial_folds": metrics})
    ids, counts = np.unique(np.concatenate([r[1] for r in rows]), return_counts=True)
    entry = {
        "architecture": manifest["architecture"],
        "features": manifest["features"],
        "class_ids": manifest["class_ids"],
        "smoothing": manifest["smoothing"],
        "training": manifest["training"],
        "training_rows": {CLASS_NAMES.get(int(c), "other" if c == 0 else str(int(c))): int(n)
                          for c, n in zip(ids, counts, strict=True)},
        "weights_sha256": manifest["weights_sha256"],
        "fit_seconds": round(time.perf_counter() - t0, 1),
    }
    return model.to_onnx(manifest), entry


def fit_reference_version(
    profile: SensorProfile,
    pairs: Sequence[tuple[Scan, np.ndarray]],
    *,
    sources: Sequence[str] = (),
    cfg: AlphaConfig = AlphaConfig(),
    n_folds: int = 4,
    fused: FusedConfig | None = DEFAULT_FUSED,
    classifier: Selection = "auto",
) -> FittedVersion:
    """A complete reference-sensor version (Ouster): α network, mode table, fused model, report.

    Both classifiers are validated on the same spatial folds; ``classifier="auto"`` makes the
    version's profile select the one with the better paper-protocol mIoU (``fused=None``: the
    mode table only).
    """
    t0 = time.perf_counter()
    data = prepare(profile, pairs, sources)
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    net, alpha_stats = fit_alpha(data, everything, cfg)
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    rhos = [reflectivity(d.features, net, alpha_max) for d in data]
    table = fit_modes(data, rhos, everything)
    pfs = point_features(data, fused) if fused is not None else []
    validation = validate_folds(data, profile, cfg, n_folds=n_folds, fused=fused,
                                fused_features=pfs)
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
        files[FUSED_FILE], fused_entry = _fit_fused_model(data, pfs, fused, validation)
        fused_key = "fused_smoothed" if fused.smoothing.passes else "fused"
        selection = _select_classifier(validation, "alpha_model", fused_key, classifier)
    else:
        if classifier == "fused":
            raise InvalidParameter("classifier 'fused' needs a fused configuration")
        selection = _select_classifier(validation, "alpha_model", "none", "modes")
    profile = profile.model_copy(update={"classifier": selection["selected"]})
    report = {
        "profile": profile.name,
        "kind": "reference profile: alpha network + mode table"
        + (" + fused model" if fused is not None else ""),
        "data": [{"source": d.source, "points": len(d.scan),
                  "intensity_scale": d.features.intensity_scale,
                  "organised": d.features.organised} for d in data],
        "alpha_model": alpha_stats | {
            "heldout_mae_rad": a.get("heldout_alpha_mae_rad"),
            "beats_geometric_alpha_on_class_separation": bool(
                a["paper_protocol"]["miou"] > g["paper_protocol"]["miou"]
            ),
            "separation_measure": "spatial-fold mIoU (paper protocol) of the mode table with "
            "the alpha network vs with geometric alpha = arccos|n.l|",
        },
        "mode_table": table.to_dict(),
        "fused_model": fused_entry,
        "classifier_selection": selection,
        "class_points": _class_stats(data, rhos),
        "validation": validation,
        "fit_seconds": round(time.perf_counter() - t0, 1),
    }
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


def refit_modes(
    base_files: dict[str, bytes], pairs: Sequence[tuple[Scan, np.ndarray]],
    *, sources: Sequence[str] = (), n_folds: int = 4,
) -> FittedVersion:
    """A new version with the base version's α model and a mode table refitted on ``pairs``."""
    base = Segmenter.from_files(base_files)
    profile = base.profile
    data = prepare(profile, pairs, sources, q=base.q)
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    rhos = [reflectivity(d.features, base.alpha_model, alpha_max) for d in data]
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    table = fit_modes(data, rhos, everything)
    validation = validate_folds(data, profile, None, fixed_alpha=base.alpha_model,
                                n_folds=n_folds)
    report = {
        "profile": profile.name,
        "kind": "mode table refit (alpha model kept from the base version)",
        "classifier": profile.classifier,
        "base_version": base.version,
        "data": [{"source": d.source, "points": len(d.scan),
                  "intensity_scale": d.features.intensity_scale} for d in data],
        "mode_table": table.to_dict(),
        "class_points": _class_stats(data, rhos),
        "validation": validation | {
            "note": "the alpha model was fitted before this refit and is not refolded"
        },
    }
    report["plots"] = collect_plot_data(data, rhos, alpha_model=base.alpha_model)
    files = dict(base_files)
    files.pop("checksums.json", None)
    files[MODES_FILE] = json.dumps(table.to_dict(), indent=2).encode()
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    return FittedVersion(files, report, {"modes": _modes_summary(table),
                                         "classifier": profile.classifier})


def refit_fused(
    base_files: dict[str, bytes],
    pairs: Sequence[tuple[Scan, np.ndarray]],
    *,
    sources: Sequence[str] = (),
    n_folds: int = 4,
    cfg: FusedConfig | None = None,
    classifier: Selection = "auto",
) -> FittedVersion:
    """A new version with the base version's α model and mode table and a fused model fitted
    on ``pairs`` (the API's ``/calibrate/fused`` and ``lidarseg fit fused``).

    Validation on the spatial folds of the uploads: the fused model fitted per fold, and the
    base version's mode table (fitted elsewhere, so scored on the same held-out sectors as it
    is). ``classifier="auto"`` selects the better of the two on the paper protocol (see the
    report's ``classifier_selection``); ``"fused"`` / ``"modes"`` force the choice. ``cfg``
    defaults to the base version's fused configuration when it has one.
    """
    t0 = time.perf_counter()
    base = Segmenter.from_files(base_files)
    if cfg is None:
        cfg = _base_fused_config(base)
    profile = base.profile
    data = prepare(profile, pairs, sources, q=base.q)
    pfs = point_features(data, cfg)
    validation = validate_folds(data, profile, None, n_folds=n_folds, fused=cfg,
                                fused_features=pfs, modes=False)
    # The base mode table was not fitted on these scans: its score on the pooled held-out
    # sectors is a held-out score, on exactly the points the fused model is scored on.
    scorer = _FoldScorer(profile.near_range_m)
    assert base.classifier is not None  # from_files always loads the mode table
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    for d in data:
        tests = np.logical_or.reduce([t for _, t in fold_masks(d.scan.xyz, n_folds)])
        rho = reflectivity(d.features, base.alpha_model, alpha_max)
        scorer.add(d.labels, _predict(base.classifier.table, d.features, rho), d.features.rng,
                   tests)
    validation["base_mode_table"] = scorer.result()
    validation["models"]["base_mode_table"] = (
        "the base version's mode table and alpha model (not refitted)"
    )
    files = dict(base_files)
    files.pop("checksums.json", None)
    files[FUSED_FILE], fused_entry = _fit_fused_model(data, pfs, cfg, validation)
    fused_key = "fused_smoothed" if cfg.smoothing.passes else "fused"
    selection = _select_classifier(validation, "base_mode_table", fused_key, classifier)
    profile = profile.model_copy(update={"classifier": selection["selected"]})
    files[PROFILE_FILE] = profile.model_dump_json(indent=2).encode()
    report = {
        "profile": profile.name,
        "kind": "fused model refit (alpha model and mode table kept from the base version)",
        "base_version": base.version,
        "data": [{"source": d.source, "points": len(d.scan),
                  "intensity_scale": d.features.intensity_scale,
                  "organised": d.features.organised} for d in data],
        "fused_model": fused_entry,
        "classifier_selection": selection,
        "validation": validation,
        "fit_seconds": round(time.perf_counter() - t0, 1),
    }
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    return FittedVersion(files, report, {
        "classifier": selection["selected"],
        "class_ids": fused_entry["class_ids"],
        "validation": {k: validation[k] for k in ("fused", "fused_smoothed",
                                                  "base_mode_table")},
    })


def _base_fused_config(base: Segmenter) -> FusedConfig:
    """The fused configuration of a base version (its model's manifest), else the default."""
    manifest = getattr(base.fused.model, "manifest", None) if base.fused is not None else None
    if base.fused is None or not isinstance(manifest, dict):
        return FusedConfig()
    t = dict(manifest.get("training", {}))
    try:
        return FusedConfig(
            hidden=tuple(int(h) for h in t.get("hidden", (32,))),
            epochs=int(t.get("epochs", 60)), batch_size=int(t.get("batch_size", 256)),
            learning_rate=float(t.get("learning_rate", 3e-3)), l2=float(t.get("l2", 1e-4)),
            class_weight_power=float(t.get("class_weight_power", 0.5)),
            max_rows_per_class=int(t.get("max_rows_per_class", 12000)),
            other_class=bool(t.get("other_class", False)),
            features=base.fused.names, params=base.fused.params,
            smoothing=base.fused.smoothing, seed=int(t.get("seed", 0)),
        )
    except (TypeError, ValueError, InvalidParameter):
        return FusedConfig()


def refit_q(
    base_files: dict[str, bytes],
    reference_files: dict[str, bytes],
    sets: Sequence[tuple[Scan, np.ndarray, Scan, np.ndarray]],
    *,
    sources: Sequence[str] = (),
    take_reference_parts: bool = False,
) -> FittedVersion:
    """A new Velodyne-type version with Q(r) refitted from paired labelled scans.

    Q(r) = max_ouster(r) / max_velodyne(r) per class and range bin, pooled over classes and
    fitted by a polynomial (paper §3.1). With ``take_reference_parts`` the α model and mode table
    are copied from the reference version (the default store build does this).
    """
    base_profile = SensorProfile.model_validate_json(base_files[PROFILE_FILE])
    ref = Segmenter.from_files(reference_files)
    fitter = QFitter()
    vel_seg = Segmenter(base_profile, GeometricAlpha(), None)
    for i, (os_scan, os_labels, vel_scan, vel_labels) in enumerate(sets):
        for what, scan, lab in (("ouster", os_scan, os_labels), ("velodyne", vel_scan, vel_labels)):
            if np.asarray(lab).shape != (len(scan),):
                raise InvalidParameter(
                    f"{what}_labels of set {i + 1} have {np.asarray(lab).size} entries but the "
                    f"{what} scan has {len(scan)} points"
                )
        fo = ref.features(os_scan)
        fv = vel_seg.features(vel_scan)  # no Q yet: raw Velodyne 8-bit values
        fitter.update(
            np.where(fo.valid, fo.intensity, np.nan), fo.rng, semantic_ids(os_labels),
            np.where(fv.valid, fv.intensity, np.nan), fv.rng, semantic_ids(vel_labels),
        )
    fitter.fit()
    q = fitter.q_
    files = dict(base_files)
    files.pop("checksums.json", None)
    if take_reference_parts:
        files[ALPHA_FILE] = reference_files[ALPHA_FILE]
        files[MODES_FILE] = reference_files[MODES_FILE]
    files[Q_FILE] = q.model_dump_json(indent=2).encode()
    report: dict[str, Any] = {
        "profile": base_profile.name,
        "kind": "Q(r) refit: I_ouster = Q(r) * I_velodyne",
        "reference_profile": ref.profile.name,
        "reference_version": ref.version,
        "data": list(sources) or [f"set {i + 1}" for i in range(len(sets))],
        "q": q.model_dump() | {"fit": fitter.report_},
    }
    seg = Segmenter.from_files(files)
    report["validation"] = velodyne_scores(seg, [(s[2], s[3]) for s in sets])
    report["plots"] = plot_data_for_version(files, [(s[2], s[3]) for s in sets])
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    return FittedVersion(
        files, report, {"coefficients": list(q.coefficients), "domain": list(q.domain)}
    )


def velodyne_scores(seg: Segmenter, pairs: Sequence[tuple[Scan, np.ndarray]]) -> dict[str, Any]:
    """Scores of a converted profile on labelled scans of its own sensor (both protocols)."""
    scorer = _FoldScorer(seg.profile.near_range_m)
    for scan, labels in pairs:
        res = seg.segment(scan)
        ids = semantic_ids(np.asarray(labels))
        scorer.add(ids, res.labels, res.features.rng, np.ones(len(scan), dtype=bool))
    return scorer.result() | {
        "note": "scored on the fitting scans themselves with labels transferred from the "
        "Ouster scan: a consistency check, not a held-out accuracy",
    }
