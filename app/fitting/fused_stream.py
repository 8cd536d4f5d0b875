"""The fused classifier fitted and validated scan by scan, in memory bounded whatever the
number of scans, on this process or a Dask cluster, resumable.

Two passes over the scans, each a map of a per-scan function (:mod:`app.fitting.cluster`)
whose results merge exactly and in any order:

1. **featurise** (:func:`scan_stats`): read and featurise a scan and its coarse copies
   (:mod:`app.fitting.augment`); offer their training rows (every feature grouping, every
   labelled point) to a bottom-k sample per (subset, class)
   (:class:`app.fitting.reservoir.RowSample`): subset k < K holds the rows of fold k's
   training part, subset K every row (the shipped model); count its labelled points; score
   the base version's mode table on its held-out parts.
2. **score** (:func:`scan_scores`): featurise again (the served grouping only) and score
   every fold's model on that fold's held-out part (confusion counts), then on the same part
   of the scan's 2x and 3x coarse copies (``coarser_sampling``).

Between the passes the client fits the K fold models and the final model on the merged
sample; so the sample, the fits and the scores are the same whatever the number of workers or
the order scans finish in, and the model bytes are too. Per-scan results go to a
:class:`app.fitting.fit_cache.FitCache` when one is given: a fit killed part-way and run again
with the same arguments recomputes only the scans it had not finished.

Validation: held-out blocks within each scan when the fit has one recording, held-out
recordings when it has several (:meth:`app.fitting.labelled.FoldSpec.across`).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import numpy as np

from app.errors import (
    BadInput,
    InvalidParameter,
    LidarSegError,
    PayloadTooLarge,
    UnsupportedMediaType,
)
from app.fitting.cluster import InProcessMapper, ScanMapper
from app.fitting.fit_cache import FitCache, array_json, cache_key, json_array
from app.fitting.fused_train import (
    FusedConfig,
    FusedMLPClassifier,
    fit_fused_sample,
    fused_manifest,
    labelled_rows,
)
from app.fitting.labelled import (
    CONFIDENCE_GRID,
    FoldSpec,
    LabelledScan,
    coarse_copies,
    geometric_segmenter,
    groupings,
    predict_modes,
    prepare_scan,
    reflectivity,
    validation_header,
)
from app.fitting.protocols import ProtocolScorers
from app.fitting.reservoir import RowSample, row_keys
from app.fitting.scans import ScanItem
from app.pipeline.features import PointFeatures, compute_features
from app.pipeline.fused import SmoothingParams, point_confidence, smooth_labels
from app.pipeline.segmenter import PROFILE_FILE, Q_FILE, Segmenter
from app.profiles import QModel, SensorProfile
from app.reports.ontology import class_name
from app.scan import Scan, mask_impossible_intensity

T = TypeVar("T")
Progress = Callable[[Iterable[T], int, str], Iterable[T]]
#: ``check(scan, profile, what)``: the scan masked as the service masks it, or
#: NoMatchingProfile when it contradicts ``profile`` (``what`` names it in the message). The
#: service's :func:`app.service.checked_fit_scan`, passed in so a fit of scan files refuses
#: what ``/calibrate`` and ``/segment?sensor=`` refuse; a module-level function, so a plan
#: holding it pickles to a Dask worker.
ScanCheck = Callable[[Scan, SensorProfile, str], Scan]
#: Per-scan samples are merged into the running sample once they hold this many rows (one
#: sort per batch instead of one per scan).
MERGE_BATCH_ROWS = 400_000


@dataclass(frozen=True)
class FusedPlan:
    """Everything a per-scan function needs (sent once to every worker).

    profile, q: featurise with this profile and Q(r). cfg: features and model settings.
    folds: the held-out parts. ontology: the label files' ids. base_files: a base version's
    files whose mode table is scored on the held-out parts (None: not scored). check: what
    every scan file goes through as it is read (None, and for uploads, which their receiver
    checked: its impossible intensities masked only).
    """

    profile: SensorProfile
    q: QModel | None
    cfg: FusedConfig
    folds: FoldSpec
    ontology: str = "rellis"
    base_files: Mapping[str, bytes] | None = None
    check: ScanCheck | None = None

    @property
    def n_subsets(self) -> int:
        return self.folds.n_folds + 1

    @property
    def semantickitti(self) -> bool:
        return self.ontology == "semantickitti"

    def digest(self) -> str:
        """sha256 hex of everything that determines a scan's statistics."""
        h = hashlib.sha256()
        h.update(self.profile.model_dump_json().encode())
        h.update(self.q.model_dump_json().encode() if self.q is not None else b"-")
        h.update(json.dumps(self.cfg.to_dict(), sort_keys=True, default=str).encode())
        h.update(json.dumps(self.folds.to_dict(), sort_keys=True).encode())
        h.update(self.ontology.encode())
        hash_base_files(h, self.base_files)
        hash_check(h, self.check)
        return h.hexdigest()


@dataclass(frozen=True)
class ScanFailure:
    """A scan that cannot be used, and why (one sentence naming the file; ``kind``: the
    error's class, so a stopped fit answers as that error would: 400, 413, 415, 422)."""

    name: str
    message: str
    kind: type[LidarSegError] = BadInput
    is_file: bool = True

    @classmethod
    def of(cls, item: ScanItem, exc: LidarSegError) -> ScanFailure:
        # A subclass (NoMatchingProfile, ScanTooExpensive) answers as its plain base does.
        kind = next((k for k in _PLAIN_ERRORS if isinstance(exc, k)), BadInput)
        return cls(item.name, str(exc), kind, item.scan_path is not None)

    def error(self) -> LidarSegError:
        hint = (" (fix or remove it, or rerun with --skip-bad to fit without it); nothing was "
                "published" if self.is_file else "; nothing was published")
        return self.kind(f"{self.message}{hint}")


#: Error classes re-raised as they are (one-message constructors).
_PLAIN_ERRORS = (BadInput, InvalidParameter, PayloadTooLarge, UnsupportedMediaType)


@dataclass
class ScanStats:
    """What pass 1 keeps of one scan (and, merged, of many)."""

    entries: list[dict[str, Any]]
    sample: RowSample
    labelled: dict[int, int]
    base: ProtocolScorers | None

    def merge(self, other: ScanStats) -> ScanStats:
        self.entries += other.entries
        for c, n in other.labelled.items():
            self.labelled[c] = self.labelled.get(c, 0) + n
        if self.base is not None and other.base is not None:
            self.base.merge(other.base)
        return self

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = self.sample.to_arrays("s_")
        out["meta"] = json_array({"entries": self.entries,
                                  "labelled": {str(c): n for c, n in self.labelled.items()},
                                  "base": self.base is not None})
        if self.base is not None:
            out.update(self.base.to_arrays("b_"))
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], plan: FusedPlan) -> ScanStats:
        meta = array_json(a["meta"])
        base = (ProtocolScorers.from_arrays(a, "b_", plan.profile.near_range_m,
                                            plan.semantickitti) if meta["base"] else None)
        return cls(list(meta["entries"]), RowSample.from_arrays(a, "s_"),
                   {int(c): int(n) for c, n in meta["labelled"].items()}, base)


@dataclass
class ScanScores:
    """What pass 2 keeps of one scan (and, merged, of many): ProtocolScorers per model key."""

    scorers: dict[str, ProtocolScorers]

    def merge(self, other: ScanScores) -> ScanScores:
        for k, sc in other.scorers.items():
            self.scorers[k].merge(sc)
        return self

    def to_arrays(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for k, sc in self.scorers.items():
            out.update(sc.to_arrays(f"{k}|"))
        return out

    @classmethod
    def from_arrays(cls, a: dict[str, np.ndarray], plan: FusedPlan) -> ScanScores:
        return cls({k: ProtocolScorers.from_arrays(a, f"{k}|", plan.profile.near_range_m,
                                                   plan.semantickitti)
                    for k in score_keys()})


#: The coarse copies every fold's model is also scored on (``coarser_sampling`` of the
#: validation entry).
COARSE_SCORED: tuple[int, ...] = (2, 3)


def score_keys() -> list[str]:
    """The models every fold scores: no smoothing, smoothing, smoothing + each threshold,
    smoothing on each coarse copy of the held-out parts."""
    return ["fused", "fused_smoothed", *(f"conf:{t:g}" for t in CONFIDENCE_GRID),
            *(f"coarse:{k}" for k in COARSE_SCORED)]


# ------------------------------------------------------------------- per-scan work (workers)
class ScanPlan(Protocol):
    """What every streamed fit's plan says about how a scan is read and cut."""

    @property
    def profile(self) -> SensorProfile: ...
    @property
    def q(self) -> QModel | None: ...
    @property
    def folds(self) -> FoldSpec: ...
    @property
    def ontology(self) -> str: ...
    @property
    def base_files(self) -> Mapping[str, bytes] | None: ...
    @property
    def check(self) -> ScanCheck | None: ...

    def digest(self) -> str: ...


_SEGMENTERS: dict[str, tuple[Segmenter, Segmenter | None]] = {}


def _segmenters(plan: ScanPlan) -> tuple[Segmenter, Segmenter | None]:
    """(featurising segmenter, base version's segmenter or None), built once per process."""
    key = plan.digest()
    if key not in _SEGMENTERS:
        base = Segmenter.from_files(dict(plan.base_files)) if plan.base_files else None
        _SEGMENTERS.clear()  # one plan at a time per process
        _SEGMENTERS[key] = (geometric_segmenter(plan.profile, plan.q), base)
    return _SEGMENTERS[key]


def load_scan(item: ScanItem, plan: ScanPlan) -> LabelledScan:
    """Read and featurise one item as ``plan`` says (in a worker or here)."""
    seg, _ = _segmenters(plan)
    scan, raw = item.load()
    if plan.check is not None and item.scan_path is not None:
        # A scan file, checked here as it is read (a fit never holds them all): a scan of
        # another sensor fails the fit before anything is published. An upload in memory was
        # checked (and masked) when it was received (service.fit_refit, before any work).
        scan = plan.check(scan, plan.profile, f"scan {item.name}")
    else:
        # Intensities no sensor reports never reach a fit (as the service masks them).
        scan = mask_impossible_intensity(scan, plan.profile.max_raw_intensity)
    return prepare_scan(seg, scan, raw, item.name, plan.ontology,
                        what=f"scan {item.name}")


def load_job(job: tuple[ScanItem, str],
             plan: ScanPlan) -> tuple[ScanItem, str, LabelledScan] | ScanFailure:
    """(item, content key, featurised scan) of a job, or why it cannot be used."""
    item, digest = job
    try:
        return item, digest, load_scan(item, plan)
    except LidarSegError as exc:
        return ScanFailure.of(item, exc)


def base_reflectivity(d: LabelledScan, plan: ScanPlan) -> np.ndarray:
    """(N,) ρ̂ of a featurised scan with the base version's α model (NaN where unselected)."""
    _, base = _segmenters(plan)
    assert base is not None, "the plan has no base version"
    return reflectivity(d.features, base.alpha_model,
                        float(np.deg2rad(plan.profile.alpha_max_deg)))


def hash_base_files(h: Any, base_files: Mapping[str, bytes] | None) -> None:
    """Add the base version's model files (not its profile, Q(r) or report: hashed apart or
    irrelevant) to a plan digest."""
    base = base_files or {}
    for name in sorted(base):
        if name not in (PROFILE_FILE, Q_FILE, "report.json", "checksums.json"):
            h.update(name.encode() + hashlib.sha256(base[name]).digest())


def hash_check(h: Any, check: ScanCheck | None) -> None:
    """Add what a plan checks its scans with to its digest: cached per-scan results of an
    unchecked fit are never reused by a checked one, whose every scan must pass (an
    unchecked plan's digest is as it was before plans could check)."""
    if check is not None:
        h.update(f"check:{check.__module__}.{check.__qualname__}".encode())


def labelled_stats(d: LabelledScan, pfs: Sequence[PointFeatures], masks: Sequence[
        tuple[np.ndarray, np.ndarray]], digest: str, plan: FusedPlan,
                   copies: Sequence[tuple[LabelledScan, Sequence[PointFeatures], Sequence[
                       tuple[np.ndarray, np.ndarray]]]] = ()) -> ScanStats:
    """Pass-1 statistics of one featurised scan (``pfs``: its feature groupings; ``masks``:
    the folds' (train, test) masks; ``digest``: its content key, seeding its row keys;
    ``copies``: (coarse copy, its groupings, its masks), whose rows join the sample)."""
    cfg = plan.cfg
    n_sub = plan.n_subsets
    parts = []
    for c, (g, g_pfs, g_masks) in enumerate([(d, pfs, masks), *copies]):
        member = np.full(len(g.scan), np.uint32(1 << (n_sub - 1)), dtype=np.uint32)
        for k, (train, _) in enumerate(g_masks):
            member[train] |= np.uint32(1 << k)
        for p, pf in enumerate(g_pfs):
            known, lp = labelled_rows(pf, g.labels, cfg)
            # A copy's rows get keys of their own (grouping numbers after the scan's).
            keys = row_keys(digest, cfg.seed, p + 1000 * c, len(lp))
            parts.append((pf.matrix[known], lp[known], keys[known], member[pf.points[known]]))
    # Every grouping's rows in one sample (one sort: the bottom-k of their union).
    x, y, keys, bits = (np.concatenate(c) for c in zip(*parts, strict=True))
    sample = RowSample.of_rows(cfg.max_rows_per_class, n_sub, x, y, keys, bits)
    valid = d.labels[d.features.valid]
    ids, counts = np.unique(valid[valid != 0], return_counts=True)
    entry = {"source": d.source, "points": len(d.scan),
             "intensity_scale": d.features.intensity_scale, "organised": d.features.organised}
    return ScanStats([entry], sample, {int(c): int(n) for c, n in zip(ids, counts, strict=True)},
                     None)


def extra_stats(d: LabelledScan, pfs: Sequence[PointFeatures], plan: FusedPlan) -> ScanStats:
    """Pass-1 statistics of a scan of another recording that joins every training subset
    (featurised by its own profile; never scored)."""
    n = len(d.scan)
    every = [(np.ones(n, dtype=bool), np.zeros(n, dtype=bool))] * plan.folds.n_folds
    return labelled_stats(d, pfs, every, hashlib.sha256(d.source.encode()).hexdigest(), plan)


def scan_stats(job: tuple[ScanItem, str], plan: FusedPlan) -> ScanStats | ScanFailure:
    """Pass 1 of one (item, content key): see the module docstring."""
    loaded = load_job(job, plan)
    if isinstance(loaded, ScanFailure):
        return loaded
    item, digest, d = loaded
    cfg = plan.cfg
    seg, base = _segmenters(plan)
    copies = [(c, groupings(c, cfg), plan.folds.masks(c.scan.xyz, item.recording))
              for c in coarse_copies(d, seg, cfg.coarse_copies)]
    masks = plan.folds.masks(d.scan.xyz, item.recording)
    stats = labelled_stats(d, groupings(d, cfg), masks, digest, plan, copies)
    if base is not None:
        assert base.classifier is not None  # from_files always loads the mode table
        # The base mode table was not fitted on these scans: its score on the pooled
        # held-out parts is a held-out score, on exactly the points the fused model gets.
        tests = np.logical_or.reduce([t for _, t in masks])
        rho = base_reflectivity(d, plan)
        stats.base = ProtocolScorers(plan.profile.near_range_m, plan.semantickitti).add(
            d.labels, predict_modes(base.classifier.table, d.features, rho), d.features.rng,
            tests, d.truth)
    return stats


def scan_scores(job: tuple[ScanItem, str], plan: FusedPlan,
                models: Sequence[FusedMLPClassifier | None]) -> ScanScores | ScanFailure:
    """Pass 2 of one (item, content key): every fold's model on its held-out part."""
    loaded = load_job(job, plan)
    if isinstance(loaded, ScanFailure):
        return loaded
    item, _, d = loaded
    cfg = plan.cfg
    scores = score_scan(d, _served(d, cfg), plan.folds.masks(d.scan.xyz, item.recording),
                        models, plan)
    # The held-out parts once more, as a sensor with coarser sampling sees them: how the
    # models do on objects at 2-3x the ranges of the recording (never trained on: the
    # held-out parts of a copy are those of its scan).
    seg, _ = _segmenters(plan)
    for c in coarse_copies(d, seg, COARSE_SCORED):
        part = score_scan(c, _served(c, cfg), plan.folds.masks(c.scan.xyz, item.recording),
                          models, plan, served_only=True)
        scores.scorers[f"coarse:{c.coarse}"].merge(part.scorers["fused_smoothed"])
    return scores


def _served(d: LabelledScan, cfg: FusedConfig) -> PointFeatures:
    """The served feature grouping of a labelled scan (or copy)."""
    return compute_features(d.scan.xyz, d.features, d.features.grid,
                            d.feature_params(cfg.params), cfg.features, phase=0)


def score_scan(d: LabelledScan, pf: PointFeatures, masks: Sequence[tuple[np.ndarray, np.ndarray]],
               models: Sequence[FusedMLPClassifier | None], plan: FusedPlan,
               served_only: bool = False) -> ScanScores:
    """Confusion counts of one featurised scan (served grouping ``pf``) under every fold
    model on that fold's test mask (a fold without a model, or without test points, adds
    nothing); ``served_only``: the served model (smoothed) only, not also the unsmoothed one
    and every threshold."""
    near, sk = plan.profile.near_range_m, plan.semantickitti
    scores = ScanScores({k: ProtocolScorers(near, sk) for k in score_keys()})
    for model, (_, test) in zip(models, masks, strict=True):
        idx = np.flatnonzero(test)
        if model is None or not idx.size:
            continue
        # Scored on the held-out points only (1/K of the scan): the counting is most of
        # the work otherwise.
        gt, rng = d.labels[idx], d.features.rng[idx]
        truth = d.truth[idx] if d.truth is not None else None
        logits = model.predict_logits(pf.matrix)
        classes = tuple(int(c) for c in model.classes_)
        lab = smooth_labels(logits, pf, classes, plan.cfg.smoothing)[idx]
        scores.scorers["fused_smoothed"].add(gt, lab, rng, None, truth)
        if served_only:
            continue
        raw = smooth_labels(logits, pf, classes, SmoothingParams(0))[idx]
        scores.scorers["fused"].add(gt, raw, rng, None, truth)
        conf = point_confidence(logits, pf)[idx]
        for t in CONFIDENCE_GRID:
            with np.errstate(invalid="ignore"):
                low = np.where(conf < t, 0, lab).astype(np.uint32)
            scores.scorers[f"conf:{t:g}"].add(gt, low, rng, None, truth)
    return scores


# ------------------------------------------------------------------- the fit (client)
@dataclass
class FusedFit:
    """A streamed fused fit: the shipped model, the validation entries, what it was fitted on."""

    model: FusedMLPClassifier | None
    validation: dict[str, Any]
    stats: ScanStats
    skipped: list[ScanFailure] = field(default_factory=list)
    scans: int = 0
    cache_hits: int = 0
    where: str = "in-process"
    #: Wall seconds of each stage: featurise (pass 1), fit (fold and final models), score.
    timing_s: dict[str, float] = field(default_factory=dict)


def run_pass(
    fn: Callable[..., Any], jobs: Sequence[tuple[ScanItem, str]], mapper: ScanMapper,
    cache: FitCache | None, key_of: Callable[[str], str], decode: Callable[[dict[str, Any]], Any],
    consume: Callable[[int, Any], object], progress: Progress[Any] | None, what: str,
    skip_bad: bool, **shared: Any,
) -> list[tuple[int, ScanFailure]]:
    """Run ``fn`` over the jobs not in ``cache`` and hand every good result (cached ones
    included) to ``consume(index, result)`` as it arrives, so nothing accumulates; returns
    (index, failure) of the bad ones. Without ``skip_bad`` the first bad scan stops the pass
    (the rest of its work is cancelled) with the scan's error."""
    todo: list[int] = []
    for i, (_, content) in enumerate(jobs):
        hit = cache.get(key_of(content)) if cache is not None else None
        if hit is not None:
            consume(i, decode(hit))
        else:
            todo.append(i)
    failures: list[tuple[int, ScanFailure]] = []
    gen = mapper.map(fn, [jobs[i] for i in todo], **shared)
    results = progress(gen, len(todo), what) if progress is not None and todo else gen
    try:
        for j, res in results:
            i = todo[j]
            if isinstance(res, ScanFailure):
                if not skip_bad:
                    raise res.error()
                failures.append((i, res))
                continue
            if cache is not None:
                cache.put(key_of(jobs[i][1]), res.to_arrays())
            consume(i, res)
    finally:
        close = getattr(gen, "close", None)  # a stopped pass cancels the rest of its work
        if close is not None:
            close()
    return failures


class StatsMerger:
    """Pass-1 statistics merged as they arrive (samples in batches: one sort per
    :data:`MERGE_BATCH_ROWS` rows); entries put back in scan order at the end."""

    def __init__(self, plan: FusedPlan) -> None:
        cfg = plan.cfg
        self.total = ScanStats([], RowSample.empty(cfg.max_rows_per_class, plan.n_subsets,
                                                   len(cfg.features)), {},
                               ProtocolScorers(plan.profile.near_range_m, plan.semantickitti)
                               if plan.base_files else None)
        self._entries: list[tuple[int, list[dict[str, Any]]]] = []
        self._pending: list[RowSample] = []
        self._rows = 0
        self.count = 0

    def add(self, i: int, s: ScanStats) -> None:
        self._entries.append((i, s.entries))
        s.entries = []
        self.total.merge(s)
        self._pending.append(s.sample)
        self._rows += s.sample.y.size
        self.count += 1
        if self._rows >= MERGE_BATCH_ROWS:
            self._flush()

    def _flush(self) -> None:
        self.total.sample.merge(*self._pending)
        self._pending, self._rows = [], 0

    def result(self) -> ScanStats:
        self._flush()
        self.total.entries = [e for _, es in sorted(self._entries, key=lambda t: t[0])
                              for e in es]
        return self.total


def fit_subset(s: int, sample: RowSample, cfg: FusedConfig) -> FusedMLPClassifier | str:
    """The fused model of subset ``s`` of a merged sample, or the reason it cannot be fitted
    (fewer than 2 learnable classes). Single-threaded BLAS, so the bytes are the same in this
    process and on any worker."""
    from threadpoolctl import threadpool_limits

    x, y = sample.subset(s)
    try:
        with threadpool_limits(1):
            return fit_fused_sample(x, y, sample.seen_counts(s), cfg)
    except InvalidParameter as exc:
        return str(exc)


def fit_fused_streaming(
    plan: FusedPlan,
    items: Sequence[ScanItem],
    *,
    mapper: ScanMapper | None = None,
    cache: FitCache | None = None,
    skip_bad: bool = False,
    extra: Sequence[tuple[LabelledScan, Sequence[PointFeatures]]] = (),
    final: bool = True,
    progress: Progress[Any] | None = None,
) -> FusedFit:
    """Fit and validate the fused model on ``items`` (see the module docstring).

    Args:
        plan: profile, features, model settings, folds (already :meth:`FoldSpec.across` the
            items' recordings when wanted). items: the labelled scans.
        mapper: where per-scan work runs (default in this process). cache: per-scan results
            kept across runs. skip_bad: leave out scans that cannot be read (listed in
            ``skipped``) instead of stopping with BadInput.
        extra: (scan, feature groupings) of scans of other recordings, featurised by their
            own profiles, added to every training subset (never scored; as given, without
            coarse copies).
        final: also fit the shipped model on every row (False: validation only).
    Raises:
        BadInput: a bad scan (without ``skip_bad``), or no usable scan.
        InvalidParameter: too few labelled classes to fit.
    """
    mapper = mapper or InProcessMapper()
    jobs = [(it, it.content_key()) for it in items]
    pdig = plan.digest()
    hits0 = cache.hits if cache is not None else 0
    merger = StatsMerger(plan)
    t_start = time.perf_counter()
    bad = run_pass(scan_stats, jobs, mapper, cache, lambda c: cache_key("stats", pdig, c),
                    lambda a: ScanStats.from_arrays(a, plan), merger.add, progress,
                    "featurise", skip_bad, plan=plan)
    n_good = merger.count
    if not n_good:
        raise BadInput("none of the scans could be used: "
                       + "; ".join(f.message for _, f in bad[:3]))
    for i, (d, pfs) in enumerate(extra):
        merger.add(len(jobs) + i, extra_stats(d, pfs, plan))
    stats = merger.result()
    t_featurised = time.perf_counter()
    k = plan.folds.n_folds
    # The fold models and the shipped one, spread like the scans (a fold whose training
    # part lacks two learnable classes scores nothing).
    t0 = time.perf_counter()
    fitted = dict(mapper.map(fit_subset, list(range(k + 1 if final else k)),
                             sample=stats.sample, cfg=plan.cfg))
    fit_seconds = time.perf_counter() - t0
    models = [m if isinstance(m, FusedMLPClassifier) else None
              for m in (fitted[s] for s in range(k))]
    model: FusedMLPClassifier | None = None
    if final:
        last = fitted[k]
        if not isinstance(last, FusedMLPClassifier):
            raise InvalidParameter(str(last))
        model = last
    mdig = hashlib.sha256("".join(m.weights_sha256() if m is not None else "-"
                                  for m in models).encode()).hexdigest()
    failed = {i for i, _ in bad}
    good_jobs = [j for i, j in enumerate(jobs) if i not in failed]
    scores = ScanScores({key: ProtocolScorers(plan.profile.near_range_m, plan.semantickitti)
                         for key in score_keys()})
    bad2 = run_pass(scan_scores, good_jobs, mapper, cache,
                     lambda c: cache_key("scores", pdig, mdig, c),
                     lambda a: ScanScores.from_arrays(a, plan),
                     lambda _i, sc: scores.merge(sc), progress, "score", skip_bad, plan=plan,
                     models=models)
    return FusedFit(model, fused_validation(scores, plan, len(extra)), stats,
                    [f for _, f in bad + bad2], n_good,
                    (cache.hits - hits0) if cache is not None else 0,
                    getattr(mapper, "description", "in-process"),
                    {"featurise": round(t_featurised - t_start, 2), "fit": round(fit_seconds, 2),
                     "score": round(time.perf_counter() - t0 - fit_seconds, 2)})


def fused_validation(scores: ScanScores, plan: FusedPlan, n_extra: int = 0) -> dict[str, Any]:
    """The report's validation entry of the fused model (the keys fold validation used)."""
    out = validation_header(plan.folds, plan.profile.near_range_m, plan.semantickitti,
                            n_extra)
    out.update({
        "models": {
            "fused": "fused intensity + geometry model, no smoothing",
            "fused_smoothed": "fused model + neighbourhood smoothing (what 'fused' serves)",
        },
        "fused": scores.scorers["fused"].result(),
        "fused_smoothed": scores.scorers["fused_smoothed"].result(),
        "fused_confidence": {f"{t:g}": scores.scorers[f"conf:{t:g}"].result()
                             for t in CONFIDENCE_GRID},
    })
    coarse = {f"{k}x": scores.scorers[f"coarse:{k}"].result() for k in COARSE_SCORED}
    if any(r["paper_protocol"]["points"] for r in coarse.values()):
        out["coarser_sampling"] = {
            "computed_on": "the same held-out parts with every k-th beam, featurised with k "
            "times wider cells: their objects sampled as at k times their range "
            "(app.fitting.augment); fused model + smoothing",
            **coarse,
        }
    return out


def fused_model_entry(
    fit: FusedFit, cfg: FusedConfig, held_out: str
) -> tuple[bytes, dict[str, Any]]:
    """The shipped model of a fit as ONNX bytes (manifest with its held-out scores, under
    ``held_out_<held_out>``) and the report's ``fused_model`` entry."""
    model = fit.model
    if model is None:
        raise InvalidParameter("the fit was run without its final model (final=False)")
    metrics = {key: fit.validation[key] for key in ("fused", "fused_smoothed")}
    sources = [e["source"] for e in fit.stats.entries]
    manifest = fused_manifest(model, cfg, training_data=sources,
                              metrics={f"held_out_{held_out}": metrics})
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
        # max_rows_per_class per class: a seeded bottom-k sample; classes under
        # min_class_rows are not learned).
        "labelled_points": {class_name(c): n for c, n in sorted(fit.stats.labelled.items())},
        "training_rows": {class_name(int(c)): int(n)
                          for c, n in zip(model.classes_, model.class_counts_, strict=True)},
        "weights_sha256": manifest["weights_sha256"],
        "fit_seconds": round(fit.timing_s.get("fit", 0.0), 1),
    }
    return model.to_onnx(manifest), entry
