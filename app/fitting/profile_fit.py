"""Fitting whole profile versions: the one code path behind the CLI, the API and the store build.

Every fit goes through :meth:`Segmenter.features`, the function the service runs per scan, so
the statistics are taken on exactly the quantities that are served. Validation within the
uploaded scans is on *held-out blocks* (``app.fitting.validation.block_folds``: contiguous
45° azimuth blocks with a guard band): everything that is fitted (α ground truth maxima, the α
network, the mode table, the fused model) is fitted on the other blocks only and scored on the
held-out one. Interleaved narrow sectors share every object's range and place with the
training data and rewarded position priors that did not transfer to a new scan (DESIGN §7), so
they are reported beside, never used to choose. Validation across recordings and sensors is
``app.fitting.build_store``'s (other recordings are not part of one upload).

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

from app.datasets import semantickitti
from app.errors import InvalidParameter
from app.fitting.alpha_train import AlphaNetRegressor, alpha_ground_truth
from app.fitting.fused_train import (
    FusedConfig,
    FusedMLPClassifier,
    fit_fused,
    fused_manifest,
    training_rows,
)
from app.fitting.modes import ModeTableFitter
from app.fitting.protocols import ProtocolScorers, check_rellis_ids
from app.fitting.qr import QFitter
from app.fitting.validation import azimuth_sector_folds
from app.formats import semantic_ids
from app.pipeline.alpha import AlphaPredictor, GeometricAlpha
from app.pipeline.calibration import calibrated_intensity
from app.pipeline.classify import ModeClassifier, ModeTable
from app.pipeline.features import PointFeatures, compute_features, phases
from app.pipeline.fused import SmoothingParams, point_confidence, smooth_labels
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
from app.reports.ontology import class_name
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
    """A scan, its per-point features (geometric α) and its semantic ids (N,) uint32 (RELLIS-3D
    ids; ``truth``: the label file's own ids in ``ontology``, e.g. SemanticKITTI's, for that
    dataset's protocol)."""

    scan: Scan
    features: ScanFeatures
    labels: Labels
    source: str
    ontology: str = "rellis"
    truth: Labels | None = None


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
    q: QModel | None = None, ontology: str = "rellis",
) -> list[LabelledScan]:
    """Features (with geometric α) and semantic ids of every labelled scan.

    ``q``: the profile's Velodyne -> Ouster conversion (None for the reference sensor), so that
    a converted profile is fitted on the intensities it serves. ``ontology``: the label files'
    ids, ``"rellis"`` or ``"semantickitti"`` (mapped to RELLIS-3D ids for fitting, see
    :mod:`app.datasets.semantickitti`). Raises InvalidParameter when a label array does not
    have one entry per point or holds ids outside its ontology.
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
        ids = semantic_ids(labels)
        if ontology == "semantickitti":
            out.append(LabelledScan(scan, seg.features(scan), semantickitti.to_rellis(ids), src,
                                    ontology, ids))
        else:
            check_rellis_ids(ids)
            out.append(LabelledScan(scan, seg.features(scan), ids, src))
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


#: Protocols of every fold validation: report key -> (ProtocolScorer protocol, min range).
#: ``paper_protocol``: the five classes beyond the near range; ``all_ranges``: the five at
#: every range; ``all_labelled``: every labelled point beyond the near range (another class
#: predicted as one of the five is a false positive of it).
FOLD_PROTOCOLS: dict[str, str] = {
    "paper_protocol": "paper", "all_ranges": "paper", "all_labelled": "all-labelled",
}
#: Confidence thresholds tried for the fused model's ``min_confidence`` (0: none).
CONFIDENCE_GRID: tuple[float, ...] = (0.0, 0.3, 0.4, 0.5, 0.6)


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
) -> tuple[Labels, npt.NDArray[np.float32]]:
    """(N,) labels and (N,) confidences of one scan, as the service computes them."""
    logits = model.predict_logits(pf.matrix)
    labels = smooth_labels(logits, pf, tuple(int(c) for c in model.classes_), smoothing)
    return labels, point_confidence(logits, pf)


@dataclass(frozen=True)
class FoldSpec:
    """How scans are cut into held-out parts; ``describe`` is the report's wording for it."""

    kind: Literal["blocks", "interleaved"] = "blocks"
    n_folds: int = 8
    guard_deg: float = 3.0
    sector_deg: float | None = None

    def masks(self, xyz: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        return azimuth_sector_folds(xyz, n_folds=self.n_folds, guard_deg=self.guard_deg,
                                    sector_deg=self.sector_deg)

    def describe(self) -> str:
        if self.kind == "blocks":
            return (f"held-out blocks: each scan cut into {self.n_folds} contiguous "
                    f"{360 / self.n_folds:g}-degree azimuth blocks with a "
                    f"{self.guard_deg:g}-degree guard band; every part fitted on the other "
                    "blocks only and scored on the held-out block; confusion pooled over blocks")
        return (f"interleaved sectors (within-scan only, not used to choose): {self.n_folds} "
                f"folds of interleaved {self.sector_deg:g}-degree azimuth sectors with a "
                f"{self.guard_deg:g}-degree guard band; every part fitted on the other sectors; "
                "neighbouring sectors share each object's range and place, so this protocol "
                "rewards position priors that do not transfer to a new scan")


#: Held-out blocks: 8 contiguous 45° blocks, 3° guard band (17 columns of a 2048-column scan:
#: wider than any neighbourhood the pipeline looks at: the normals' ±4 columns, the fused
#: windows' ≤ 7 columns). What every selection uses.
BLOCKS = FoldSpec("blocks", 8, 3.0)
#: The earlier within-scan protocol (4 folds of interleaved 10° sectors, 1.5° guard), kept to
#: show how much the protocol moves the numbers.
INTERLEAVED = FoldSpec("interleaved", 4, 1.5, 10.0)


def validate_folds(
    data: Sequence[LabelledScan],
    profile: SensorProfile,
    cfg: AlphaConfig | None,
    fixed_alpha: AlphaPredictor | None = None,
    folds: FoldSpec = BLOCKS,
    fused: FusedConfig | None = None,
    fused_features: Sequence[Sequence[PointFeatures]] | None = None,
    modes: bool = True,
    extra: Sequence[tuple[Sequence[PointFeatures], LabelledScan]] = (),
) -> dict[str, Any]:
    """Held-out scores of the mode-table path and (with ``fused``) the fused model.

    With ``cfg`` the α network is retrained inside every fold (and geometric α is scored
    beside it); with ``fixed_alpha`` only the mode table is refitted per fold; ``modes=False``
    skips the mode table. The fused model is fitted per fold on the training parts (plus every
    row of the ``extra`` scans: other recordings, never scored here) and scored without
    (``fused``) and with (``fused_smoothed``) its smoothing, and with smoothing at every
    :data:`CONFIDENCE_GRID` threshold (``fused_confidence``).
    """
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    masks = [folds.masks(d.scan.xyz) for d in data]
    sk = any(d.truth is not None and d.ontology == "semantickitti" for d in data)
    near = profile.near_range_m
    scorers: dict[str, ProtocolScorers] = {}
    if modes:
        scorers["alpha_model"] = ProtocolScorers(near, sk)
        if cfg is not None:
            scorers["geometric_alpha"] = ProtocolScorers(near, sk)
    pfs: Sequence[Sequence[PointFeatures]] = []
    by_conf: dict[float, ProtocolScorers] = {}
    if fused is not None:
        scorers["fused"] = ProtocolScorers(near, sk)
        scorers["fused_smoothed"] = ProtocolScorers(near, sk)
        by_conf = {t: ProtocolScorers(near, sk) for t in CONFIDENCE_GRID}
        pfs = fused_features if fused_features is not None else point_features(data, fused)
    extra_rows = [training_rows(pf, d.labels, np.ones(len(d.scan), dtype=bool), fused)
                  for group, d in extra for pf in group] if fused is not None else []
    alpha_mae = []
    for k in range(folds.n_folds):
        train = [m[k][0] for m in masks]
        test = [m[k][1] for m in masks]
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
                scorers[name].add(d.labels, _predict(table, d.features, rho), d.features.rng, t,
                                  d.truth)
        if fused is not None:
            net_f = fit_fused([*_rows(pfs, data, train, fused), *extra_rows], fused)
            for group, d, t in zip(pfs, data, test, strict=True):
                pf = group[0]
                rng = d.features.rng
                scorers["fused"].add(d.labels, _fused_labels(net_f, pf, SmoothingParams(0))[0],
                                     rng, t, d.truth)
                lab, conf = _fused_labels(net_f, pf, fused.smoothing)
                scorers["fused_smoothed"].add(d.labels, lab, rng, t, d.truth)
                for thr, sc in by_conf.items():
                    with np.errstate(invalid="ignore"):
                        low = np.where(conf < thr, 0, lab).astype(np.uint32)
                    sc.add(d.labels, low, rng, t, d.truth)
    out: dict[str, Any] = {
        "method": folds.describe(),
        "computed_on": folds.describe().split(":", 1)[0]
        + (f" (+ every labelled point of {len(extra)} scans of other recordings in "
           "each fold's training data)" if extra else ""),
        "protocol": {
            "paper_protocol": f"points of the five classes with range > {near} m",
            "all_ranges": "points of the five classes at every range (near-range points are "
            "unlabelled by the paper's method and count as misses)",
            "all_labelled": f"every labelled point with range > {near} m; another class "
            "predicted as one of the five is a false positive of it",
            **({"semantickitti": "SemanticKITTI ids, every range: terrain, vegetation, person "
                "groups (SPEC)"} if sk else {}),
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
    if by_conf:
        out["fused_confidence"] = {f"{t:g}": sc.result() for t, sc in by_conf.items()}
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


def _fit_fused_model(
    data: Sequence[LabelledScan], pfs: Sequence[Sequence[PointFeatures]], cfg: FusedConfig,
    validation: dict[str, Any],
    extra: Sequence[tuple[Sequence[PointFeatures], LabelledScan]] = (),
) -> tuple[bytes, dict[str, Any]]:
    """The fused model fitted on every labelled point (of ``data`` and of the ``extra`` scans
    of other recordings), as ONNX bytes, and its report entry."""
    t0 = time.perf_counter()
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    rows = _rows(pfs, data, everything, cfg)
    rows += [training_rows(pf, d.labels, np.ones(len(d.scan), dtype=bool), cfg)
             for group, d in extra for pf in group]
    model = fit_fused(rows, cfg)
    metrics = {key: validation[key] for key in ("fused", "fused_smoothed") if key in validation}
    sources = [d.source for d in data] + [d.source for _, d in extra]
    manifest = fused_manifest(model, cfg, training_data=sources,
                              metrics={"held_out_blocks": metrics})
    points = np.concatenate([d.labels[d.features.valid] for d in data]
                            + [d.labels[d.features.valid] for _, d in extra])
    ids, counts = np.unique(points[points != 0], return_counts=True)
    entry = {
        "architecture": manifest["architecture"],
        "features": manifest["features"],
        "class_ids": manifest["class_ids"],
        "class_names": manifest["class_names"],
        "smoothing": manifest["smoothing"],
        "training": manifest["training"],
        "training_data": sources,
        # The scans' own labelled returns per class, then the rows the network was fitted on
        # (every column grouping of a scan is a row of its own, then at most
        # max_rows_per_class per class; classes under min_class_rows are not learned).
        "labelled_points": {class_name(int(c)): int(n)
                            for c, n in zip(ids, counts, strict=True)},
        "training_rows": {class_name(int(c)): int(n)
                          for c, n in zip(model.classes_, model.class_counts_, strict=True)},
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
    folds: FoldSpec = BLOCKS,
    fused: FusedConfig | None = DEFAULT_FUSED,
    classifier: Selection = "auto",
    interleaved: bool = False,
) -> FittedVersion:
    """A complete reference-sensor version (Ouster): α network, mode table, fused model, report.

    Both classifiers are validated on the same held-out blocks; ``classifier="auto"`` makes the
    version's profile select the one with the better paper-protocol mIoU (``fused=None``: the
    mode table only); the fused model's ``min_confidence`` is selected on them too
    (:func:`select_min_confidence`). ``interleaved`` also scores the fused model on the
    earlier interleaved sectors (``validation_interleaved``, for comparison only).
    """
    t0 = time.perf_counter()
    data = prepare(profile, pairs, sources)
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    net, alpha_stats = fit_alpha(data, everything, cfg)
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    rhos = [reflectivity(d.features, net, alpha_max) for d in data]
    table = fit_modes(data, rhos, everything)
    pfs = point_features(data, fused) if fused is not None else []
    validation = validate_folds(data, profile, cfg, folds=folds, fused=fused,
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
        report["validation_interleaved"] = validate_folds(
            data, profile, None, folds=INTERLEAVED, fused=fused, fused_features=pfs,
            modes=False)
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
    *, sources: Sequence[str] = (), folds: FoldSpec = BLOCKS, ontology: str = "rellis",
) -> FittedVersion:
    """A new version with the base version's α model and a mode table refitted on ``pairs``
    (labels in ``ontology``: ``"rellis"`` or ``"semantickitti"``)."""
    base = Segmenter.from_files(base_files)
    profile = base.profile
    data = prepare(profile, pairs, sources, q=base.q, ontology=ontology)
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    rhos = [reflectivity(d.features, base.alpha_model, alpha_max) for d in data]
    everything = [np.ones(len(d.scan), dtype=bool) for d in data]
    table = fit_modes(data, rhos, everything)
    validation = validate_folds(data, profile, None, fixed_alpha=base.alpha_model,
                                folds=folds)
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
    folds: FoldSpec = BLOCKS,
    cfg: FusedConfig | None = None,
    classifier: Selection = "auto",
    ontology: str = "rellis",
    extra: Sequence[tuple[Sequence[PointFeatures], LabelledScan]] = (),
) -> FittedVersion:
    """A new version with the base version's α model and mode table and a fused model fitted
    on ``pairs`` (the API's ``/calibrate/fused`` and ``lidarseg fit fused``).

    Validation on held-out blocks of the uploads: the fused model fitted per fold, and the
    base version's mode table (fitted elsewhere, so scored on the same held-out blocks as it
    is). ``classifier="auto"`` selects the better of the two on the paper protocol (see the
    report's ``classifier_selection``); ``"fused"`` / ``"modes"`` force the choice; the
    ``min_confidence`` is selected on the same blocks. ``cfg`` defaults to the base version's
    fused configuration when it has one. ``ontology``: the label files' ids. ``extra``:
    featurised scans of other recordings added to every training set (never scored here).
    """
    t0 = time.perf_counter()
    base = Segmenter.from_files(base_files)
    if cfg is None:
        cfg = _base_fused_config(base)
    profile = base.profile
    data = prepare(profile, pairs, sources, q=base.q, ontology=ontology)
    pfs = point_features(data, cfg)
    validation = validate_folds(data, profile, None, folds=folds, fused=cfg,
                                fused_features=pfs, modes=False, extra=extra)
    # The base mode table was not fitted on these scans: its score on the pooled held-out
    # blocks is a held-out score, on exactly the points the fused model is scored on.
    scorer = ProtocolScorers(profile.near_range_m, any(d.truth is not None for d in data))
    assert base.classifier is not None  # from_files always loads the mode table
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    for d in data:
        tests = np.logical_or.reduce([t for _, t in folds.masks(d.scan.xyz)])
        rho = reflectivity(d.features, base.alpha_model, alpha_max)
        scorer.add(d.labels, _predict(base.classifier.table, d.features, rho), d.features.rng,
                   tests, d.truth)
    validation["base_mode_table"] = scorer.result()
    validation["models"]["base_mode_table"] = (
        "the base version's mode table and alpha model (not refitted)"
    )
    files = dict(base_files)
    files.pop("checksums.json", None)
    files[FUSED_FILE], fused_entry = _fit_fused_model(data, pfs, cfg, validation, extra)
    fused_key = "fused_smoothed" if cfg.smoothing.passes else "fused"
    selection = _select_classifier(validation, "base_mode_table", fused_key, classifier)
    confidence = select_min_confidence(validation)
    profile = profile.model_copy(update={"classifier": selection["selected"],
                                         "min_confidence": confidence["selected"]})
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
        "min_confidence_selection": confidence,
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
            classes=str(t.get("classes", "paper" if "other_class" in t else "labelled")),
            min_class_rows=int(t.get("min_class_rows", 400)),
            features=base.fused.names, params=base.fused.params,
            smoothing=base.fused.smoothing, seed=int(t.get("seed", 0)),
        )
    except (TypeError, ValueError, InvalidParameter):
        return FusedConfig()


def fit_q(
    reference: SensorProfile, profile: SensorProfile,
    sets: Sequence[tuple[Scan, np.ndarray, Scan, np.ndarray]], fitter: QFitter,
) -> QFitter:
    """``fitter`` fitted on (reference scan, labels, scan of ``profile``, labels) sets: raw
    intensity of both sensors (no Q yet), labels as RELLIS-3D ids. Returns the fitter."""
    ref_seg = Segmenter(reference, GeometricAlpha(), None)
    vel_seg = Segmenter(profile, GeometricAlpha(), None)
    for i, (os_scan, os_labels, vel_scan, vel_labels) in enumerate(sets):
        for what, scan, lab in (("ouster", os_scan, os_labels), ("velodyne", vel_scan, vel_labels)):
            if np.asarray(lab).shape != (len(scan),):
                raise InvalidParameter(
                    f"{what}_labels of set {i + 1} have {np.asarray(lab).size} entries but the "
                    f"{what} scan has {len(scan)} points"
                )
        fo = ref_seg.features(os_scan, geometric_alpha=True)
        fv = vel_seg.features(vel_scan, geometric_alpha=True)
        fitter.update(
            np.where(fo.valid, fo.intensity, np.nan), fo.rng, semantic_ids(os_labels),
            np.where(fv.valid, fv.intensity, np.nan), fv.rng, semantic_ids(vel_labels),
        )
    return fitter.fit()


def refit_q(
    base_files: dict[str, bytes],
    reference_files: dict[str, bytes],
    sets: Sequence[tuple[Scan, np.ndarray, Scan, np.ndarray]],
    *,
    sources: Sequence[str] = (),
    take_reference_parts: bool = False,
    fitter: QFitter | None = None,
    paired: bool = True,
) -> FittedVersion:
    """A new Velodyne-type version with Q(r) refitted from labelled scans (RELLIS-3D ids).

    Q(r) = max_ouster(r) / max_velodyne(r) per class and range bin, pooled over classes and
    fitted by a polynomial (paper §3.1; ``fitter`` sets degree, bins and classes). With
    ``take_reference_parts`` the α model and mode table are copied from the reference version
    (the default store build does this). ``paired=False`` records that the scans are of
    different scenes (class maxima matched across scenes, e.g. SemanticKITTI against RELLIS-3D).
    """
    base_profile = SensorProfile.model_validate_json(base_files[PROFILE_FILE])
    ref = Segmenter.from_files(reference_files)
    fitter = fit_q(ref.profile, base_profile, sets,
                   fitter if fitter is not None else QFitter())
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
        "q": q.model_dump() | {
            "fit": fitter.report_, "paired_scenes": paired,
            "computed_on": "in-sample: the polynomial's residuals on the per-class, per-bin "
            "ratios it was fitted to",
        },
    }
    seg = Segmenter.from_files(files)
    report["in_sample_consistency"] = velodyne_scores(seg, [(s[2], s[3]) for s in sets])
    report["plots"] = plot_data_for_version(files, [(s[2], s[3]) for s in sets])
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    return FittedVersion(
        files, report, {"coefficients": list(q.coefficients), "domain": list(q.domain)}
    )


def velodyne_scores(seg: Segmenter, pairs: Sequence[tuple[Scan, np.ndarray]]) -> dict[str, Any]:
    """Scores of a converted profile on the labelled scans (RELLIS-3D ids) its Q(r) was fitted
    on: in-sample, a consistency check of the conversion, never an accuracy."""
    scorer = ProtocolScorers(seg.profile.near_range_m)
    for scan, labels in pairs:
        res = seg.segment(scan)
        scorer.add(semantic_ids(np.asarray(labels)), res.labels, res.features.rng)
    return scorer.result() | {
        "computed_on": "in-sample: the scans Q(r) was fitted on (labels transferred from the "
        "Ouster scan of the same scene); a consistency check, not an accuracy",
    }
