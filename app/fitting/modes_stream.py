"""The paper's mode table refitted scan by scan: histograms of ρ̂ per class merge exactly.

Pass 1 (:func:`mode_scan_stats`): read and featurise a scan, compute ρ̂ with the base
version's α model, add its labelled ρ̂ to one :class:`ModeTableFitter` histogram per fold
(the fold's training part) and one for the whole (the shipped table). Pass 2
(:func:`mode_scan_scores`): featurise again and score each fold's table on that fold's
held-out part. Both map over :mod:`app.fitting.cluster` like the fused fit and reuse its
cache and bad-scan handling (:func:`app.fitting.fused_stream.run_pass`); the sums are integer
counts, so the table is the same whatever the number of workers or the order.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from app.errors import BadInput, InvalidParameter
from app.fitting.cluster import InProcessMapper, ScanMapper
from app.fitting.fit_cache import FitCache, array_json, cache_key, json_array
from app.fitting.fused_stream import (
    Progress,
    ScanCheck,
    ScanFailure,
    base_reflectivity,
    hash_base_files,
    hash_check,
    load_job,
    run_pass,
)
from app.fitting.labelled import FoldSpec, predict_modes, validation_header
from app.fitting.modes import ModeTableFitter
from app.fitting.protocols import ProtocolScorers
from app.fitting.scans import ScanItem
from app.fitting.stats import ClassHistograms
from app.pipeline.classify import ModeTable
from app.profiles import PAPER_CLASSES, QModel, SensorProfile


@dataclass(frozen=True)
class ModesPlan:
    """How a mode-table refit reads and cuts its scans (sent once to every worker); ``check``
    as in :class:`app.fitting.fused_stream.FusedPlan`."""

    profile: SensorProfile
    q: QModel | None
    folds: FoldSpec
    ontology: str
    base_files: Mapping[str, bytes]
    check: ScanCheck | None = None

    @property
    def semantickitti(self) -> bool:
        return self.ontology == "semantickitti"

    def digest(self) -> str:
        h = hashlib.sha256(b"modes")
        h.update(self.profile.model_dump_json().encode())
        h.update(self.q.model_dump_json().encode() if self.q is not None else b"-")
        h.update(json.dumps(self.folds.to_dict(), sort_keys=True).encode())
        h.update(self.ontology.encode())
        hash_base_files(h, self.base_files)
        hash_check(h, self.check)
        return h.hexdigest()


def _fitter(allow_missing: bool) -> ModeTableFitter:
    return ModeTableFitter(classes=PAPER_CLASSES, allow_missing=allow_missing)


@dataclass
class ModeStats:
    """Pass-1 histograms of one scan (and, merged, of many): ``folds[k]`` fold k's training
    part, ``whole`` every labelled point; ``points``: selected labelled points per class."""

    entries: list[dict[str, Any]]
    folds: list[ModeTableFitter]
    whole: ModeTableFitter
    points: dict[str, int]

    def merge(self, other: ModeStats) -> ModeStats:
        self.entries += other.entries
        for a, b in zip(self.folds, other.folds, strict=True):
            a.merge(b)
        self.whole.merge(other.whole)
        for k, n in other.points.items():
            self.points[k] = self.points.get(k, 0) + n
        return self

    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"meta": json_array({
            "entries": self.entries, "points": self.points,
            "folds": [f.histograms_.to_dict() for f in self.folds],
            "whole": self.whole.histograms_.to_dict()})}

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray]) -> ModeStats:
        meta = array_json(a["meta"])
        return cls(list(meta["entries"]),
                   [_with_histograms(h, True) for h in meta["folds"]],
                   _with_histograms(meta["whole"], False), dict(meta["points"]))


def _with_histograms(hist: dict[str, Any], allow_missing: bool) -> ModeTableFitter:
    return ModeTableFitter.from_histograms(ClassHistograms.from_dict(hist),
                                           classes=PAPER_CLASSES, allow_missing=allow_missing)


def mode_scan_stats(job: tuple[ScanItem, str], plan: ModesPlan) -> ModeStats | ScanFailure:
    """Pass 1 of one (item, content key)."""
    loaded = load_job(job, plan)
    if isinstance(loaded, ScanFailure):
        return loaded
    item, _, d = loaded
    f = d.features
    rho = base_reflectivity(d, plan)
    masks = plan.folds.masks(d.scan.xyz, item.recording)
    folds = []
    for train, _ in masks:
        use = train & f.selected
        folds.append(_fitter(True).partial_fit(rho[use], d.labels[use], f.rng[use]))
    whole = _fitter(False).partial_fit(rho[f.selected], d.labels[f.selected],
                                       f.rng[f.selected])
    points = {name: int(((d.labels == cid) & f.selected).sum())
              for name, cid in PAPER_CLASSES.items()}
    entry = {"source": d.source, "points": len(d.scan),
             "intensity_scale": f.intensity_scale}
    return ModeStats([entry], folds, whole, points)


def mode_scan_scores(job: tuple[ScanItem, str], plan: ModesPlan,
                     tables: Sequence[ModeTable | None]) -> ModeScores | ScanFailure:
    """Pass 2 of one (item, content key): every fold's table on its held-out part."""
    loaded = load_job(job, plan)
    if isinstance(loaded, ScanFailure):
        return loaded
    item, _, d = loaded
    rho = base_reflectivity(d, plan)
    sc = ProtocolScorers(plan.profile.near_range_m, plan.semantickitti)
    for table, (_, test) in zip(tables, plan.folds.masks(d.scan.xyz, item.recording),
                                strict=True):
        if table is not None and test.any():
            sc.add(d.labels, predict_modes(table, d.features, rho), d.features.rng, test,
                   d.truth)
    return ModeScores(sc)


@dataclass
class ModeScores:
    scorers: ProtocolScorers

    def to_arrays(self) -> dict[str, np.ndarray]:
        return self.scorers.to_arrays("m|")


@dataclass
class ModesFit:
    """A streamed mode-table refit: the table, its validation, what it was fitted on."""

    table: ModeTable
    validation: dict[str, Any]
    stats: ModeStats
    skipped: list[ScanFailure]
    scans: int
    where: str


def fit_modes_streaming(
    plan: ModesPlan, items: Sequence[ScanItem], *, mapper: ScanMapper | None = None,
    cache: FitCache | None = None, skip_bad: bool = False,
    progress: Progress[Any] | None = None,
) -> ModesFit:
    """Refit the mode table on ``items`` (validation on ``plan.folds``); see the module
    docstring. Raises BadInput on a bad scan (without ``skip_bad``) and InvalidParameter when
    a class has too few labelled points for its mode."""
    mapper = mapper or InProcessMapper()
    jobs = [(it, it.content_key()) for it in items]
    pdig = plan.digest()
    k = plan.folds.n_folds
    total = ModeStats([], [_fitter(True) for _ in range(k)], _fitter(False), {})
    order: list[tuple[int, list[dict[str, Any]]]] = []

    def add(i: int, s: ModeStats) -> None:
        order.append((i, s.entries))
        s.entries = []
        total.merge(s)

    bad = run_pass(mode_scan_stats, jobs, mapper, cache, lambda c: cache_key("mstats", pdig, c),
                   ModeStats.from_arrays, add, progress, "featurise", skip_bad, plan=plan)
    if not order:
        raise BadInput("none of the scans could be used: "
                       + "; ".join(f.message for _, f in bad[:3]))
    total.entries = [e for _, es in sorted(order, key=lambda t: t[0]) for e in es]
    tables: list[ModeTable | None] = []
    for f in total.folds:
        try:
            tables.append(f.table_)
        except InvalidParameter:
            tables.append(None)  # a fold whose training part has no fittable class
    table = total.whole.table_
    tdig = hashlib.sha256(json.dumps([t.to_dict() if t else None for t in tables],
                                     sort_keys=True).encode()).hexdigest()
    failed = {i for i, _ in bad}
    scores = ProtocolScorers(plan.profile.near_range_m, plan.semantickitti)
    bad2 = run_pass(mode_scan_scores, [j for i, j in enumerate(jobs) if i not in failed],
                    mapper, cache, lambda c: cache_key("mscores", pdig, tdig, c),
                    lambda a: ModeScores(ProtocolScorers.from_arrays(
                        a, "m|", plan.profile.near_range_m, plan.semantickitti)),
                    lambda _i, s: scores.merge(s.scorers), progress, "score", skip_bad,
                    plan=plan, tables=tables)
    validation = validation_header(plan.folds, plan.profile.near_range_m, plan.semantickitti)
    validation["models"] = {"alpha_model": "mode table on rho with the base version's alpha "
                                           "model (the paper's path)"}
    validation["alpha_model"] = scores.result()
    return ModesFit(table, validation, total, [f for _, f in bad + bad2], len(order),
                    getattr(mapper, "description", "in-process"))
