"""Refitting parts of an existing profile version: its mode table, its fused model, its Q(r).

The API's ``/calibrate`` routes, ``lidarseg fit modes|fused|q`` and the store build's
Velodyne profiles come here. The fused refit streams scan by scan
(:mod:`app.fitting.fused_stream`), on this process or a Dask cluster, resumable; the mode
table refit and Q(r) accumulate mergeable statistics.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.errors import InvalidParameter
from app.fitting.cluster import ScanMapper
from app.fitting.fit_cache import FitCache
from app.fitting.fused_stream import (
    FusedPlan,
    Progress,
    ScanCheck,
    fit_fused_streaming,
    fused_model_entry,
    load_scan,
)
from app.fitting.fused_train import FusedConfig
from app.fitting.labelled import BLOCKS, FoldSpec, LabelledScan, reflectivity
from app.fitting.modes_stream import ModesPlan, fit_modes_streaming
from app.fitting.profile_fit import (
    FittedVersion,
    Selection,
    _modes_summary,
    _select_classifier,
    select_min_confidence,
)
from app.fitting.protocols import ProtocolScorers
from app.fitting.qr import QFitter
from app.fitting.scans import ScanItem, uploaded_items
from app.formats import semantic_ids
from app.pipeline.alpha import GeometricAlpha
from app.pipeline.features import PointFeatures
from app.pipeline.segmenter import (
    ALPHA_FILE,
    FUSED_FILE,
    MODES_FILE,
    PROFILE_FILE,
    Q_FILE,
    REPORT_FILE,
    Segmenter,
)
from app.profiles import SensorProfile
from app.reports.stats import collect_plot_data, plot_data_for_version
from app.scan import Scan

#: Scans the report's plots of a mode-table refit are drawn from (the first ones, in order):
#: the plots show the distributions, the fit and its validation use every scan.
PLOT_SCANS = 4


def refit_modes(
    base_files: dict[str, bytes], pairs: Sequence[tuple[Scan, np.ndarray]] = (),
    *, sources: Sequence[str] = (), items: Sequence[ScanItem] = (), folds: FoldSpec = BLOCKS,
    ontology: str = "rellis", mapper: ScanMapper | None = None, cache: FitCache | None = None,
    skip_bad: bool = False, progress: Progress[Any] | None = None,
    check: ScanCheck | None = None, base_version: int | None = None,
) -> FittedVersion:
    """A new version with the base version's α model and a mode table refitted on ``pairs``
    (uploads) and/or ``items`` (scan files), streamed scan by scan
    (:func:`app.fitting.modes_stream.fit_modes_streaming`); labels in ``ontology``:
    ``"rellis"`` or ``"semantickitti"``; ``check``: what every scan file goes through as it is
    read (:data:`app.fitting.fused_stream.ScanCheck`); ``base_version``: the number of
    ``base_files``' version, for the report."""
    base = Segmenter.from_files(base_files, version=base_version)
    profile = base.profile
    items = list(items) + uploaded_items(pairs, sources)
    plan = ModesPlan(profile, base.q, folds.across([it.recording for it in items]), ontology,
                     base_files, check)
    fit = fit_modes_streaming(plan, items, mapper=mapper, cache=cache, skip_bad=skip_bad,
                              progress=progress)
    table = fit.table
    report = {
        "profile": profile.name,
        "kind": "mode table refit (alpha model kept from the base version)",
        "classifier": profile.classifier,
        "base_version": base.version,
        "data": fit.stats.entries,
        "mode_table": table.to_dict(),
        "class_points": {name: {"points": n} for name, n in fit.stats.points.items()},
        "validation": fit.validation | {
            "note": "the alpha model was fitted before this refit and is not refolded"
        },
        "streaming": {"scans": fit.scans, "where": fit.where},
    }
    if fit.skipped:
        report["skipped"] = [{"scan": f.name, "reason": f.message} for f in fit.skipped]
    skipped = {f.name for f in fit.skipped}
    shown = [it for it in items if it.name not in skipped][:PLOT_SCANS]
    data = [load_scan(it, plan) for it in shown]
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    report["plots"] = collect_plot_data(
        data, [reflectivity(d.features, base.alpha_model, alpha_max) for d in data],
        alpha_model=base.alpha_model)
    report["plots_computed_on"] = (f"the first {len(shown)} of the {fit.scans} scans"
                                   if fit.scans > len(shown) else "every scan")
    files = dict(base_files)
    files.pop("checksums.json", None)
    files[MODES_FILE] = json.dumps(table.to_dict(), indent=2).encode()
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    return FittedVersion(files, report, {"modes": _modes_summary(table),
                                         "classifier": profile.classifier,
                                         "scans": fit.scans,
                                         "skipped": [f.name for f in fit.skipped]})


def refit_fused(
    base_files: dict[str, bytes],
    pairs: Sequence[tuple[Scan, np.ndarray]] = (),
    *,
    sources: Sequence[str] = (),
    items: Sequence[ScanItem] = (),
    folds: FoldSpec = BLOCKS,
    cfg: FusedConfig | None = None,
    classifier: Selection = "auto",
    ontology: str = "rellis",
    extra: Sequence[tuple[LabelledScan, Sequence[PointFeatures]]] = (),
    mapper: ScanMapper | None = None,
    cache: FitCache | None = None,
    skip_bad: bool = False,
    progress: Progress[Any] | None = None,
    check: ScanCheck | None = None,
    base_version: int | None = None,
) -> FittedVersion:
    """A new version with the base version's α model and mode table and a fused model fitted
    on ``pairs`` (uploads: the API's ``/calibrate/fused``) or ``items`` (scan files:
    ``lidarseg fit fused --scans-dir``), streamed scan by scan
    (:func:`app.fitting.fused_stream.fit_fused_streaming`: bounded memory, ``mapper`` says
    where the per-scan work runs, ``cache`` makes it resumable, ``skip_bad`` leaves out
    unreadable scans).

    Validation on held-out blocks of the scans (held-out recordings when they come from
    several): the fused model fitted per fold, and the base version's mode table (fitted
    elsewhere, so scored on the same held-out parts as it is). ``classifier="auto"`` selects
    the better of the two on the paper protocol (see the report's ``classifier_selection``);
    ``"fused"`` / ``"modes"`` force the choice; the ``min_confidence`` is selected on the same
    parts. ``cfg`` defaults to the base version's fused configuration when it has one.
    ``ontology``: the label files' ids. ``extra``: statistics of scans of other recordings
    added to every training set (never scored here). ``check``: what every scan file goes through
    as it is read (:data:`app.fitting.fused_stream.ScanCheck`). ``base_version``: the number
    of ``base_files``' version, for the report.
    """
    t0 = time.perf_counter()
    base = Segmenter.from_files(base_files, version=base_version)
    if cfg is None:
        cfg = _base_fused_config(base)
    profile = base.profile
    items = list(items) + uploaded_items(pairs, sources)
    plan = FusedPlan(profile, base.q, cfg, folds.across([it.recording for it in items]),
                     ontology, base_files, check)
    fit = fit_fused_streaming(plan, items, mapper=mapper, cache=cache, skip_bad=skip_bad,
                              extra=extra, progress=progress)
    validation = fit.validation
    assert fit.stats.base is not None
    validation["base_mode_table"] = fit.stats.base.result()
    validation["models"]["base_mode_table"] = (
        "the base version's mode table and alpha model (not refitted)"
    )
    files = dict(base_files)
    files.pop("checksums.json", None)
    files[FUSED_FILE], fused_entry = fused_model_entry(fit, cfg, plan.folds.kind)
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
        "data": fit.stats.entries[: fit.scans],
        "fused_model": fused_entry,
        "classifier_selection": selection,
        "min_confidence_selection": confidence,
        "validation": validation,
        "fit_seconds": round(time.perf_counter() - t0, 1),
    }
    report["streaming"] = {"scans": fit.scans, "where": fit.where,
                           "cache_hits": fit.cache_hits, "stage_seconds": fit.timing_s}
    if fit.skipped:
        report["skipped"] = [{"scan": f.name, "reason": f.message} for f in fit.skipped]
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    return FittedVersion(files, report, {
        "classifier": selection["selected"],
        "class_ids": fused_entry["class_ids"],
        "validation": {k: validation[k] for k in ("fused", "fused_smoothed",
                                                  "base_mode_table")},
        "scans": fit.scans, "skipped": [f.name for f in fit.skipped],
        "cache_hits": fit.cache_hits, "where": fit.where,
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
            # A model of before the ensembles is one network.
            members=int(t.get("members", 1)),
            # A model of before the coarse copies was fitted without them.
            coarse_copies=tuple(int(k) for k in t.get("coarse_copies", ())),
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
    reference_version: int | None = None,
) -> FittedVersion:
    """A new Velodyne-type version with Q(r) refitted from labelled scans (RELLIS-3D ids).

    Q(r) = max_ouster(r) / max_velodyne(r) per class and range bin, pooled over classes and
    fitted by a polynomial (paper §3.1; ``fitter`` sets degree, bins and classes). With
    ``take_reference_parts`` the α model and mode table are copied from the reference version
    (the default store build does this). ``paired=False`` records that the scans are of
    different scenes (class maxima matched across scenes, e.g. SemanticKITTI against RELLIS-3D).
    ``reference_version``: the number of ``reference_files``' version, for the report.
    """
    base_profile = SensorProfile.model_validate_json(base_files[PROFILE_FILE])
    ref = Segmenter.from_files(reference_files, version=reference_version)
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
