"""Labelled scans as every fit sees them: features, semantic ids, held-out parts.

:func:`prepare_scan` featurises one labelled scan with exactly the function the service runs
(:meth:`Segmenter.features`, geometric α), so statistics are taken on the quantities that are
served; :class:`FoldSpec` cuts scans into the held-out parts of validation (contiguous azimuth
blocks within a recording; whole recordings when there are several, see
:mod:`app.fitting.fused_stream`); the prediction helpers score a fitted part as the service
would run it.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.datasets import semantickitti
from app.errors import InvalidParameter
from app.fitting.augment import coarse_beam_scan, coarse_params, coarse_scan
from app.fitting.fused_train import FusedConfig, FusedMLPClassifier, training_rows
from app.fitting.protocols import check_rellis_ids
from app.fitting.validation import azimuth_sector_folds
from app.formats import semantic_ids
from app.pipeline.alpha import AlphaPredictor, GeometricAlpha
from app.pipeline.calibration import calibrated_intensity
from app.pipeline.classify import ModeClassifier, ModeTable
from app.pipeline.features import FeatureParams, PointFeatures, compute_features, phases
from app.pipeline.fused import SmoothingParams, point_confidence, smooth_labels
from app.pipeline.segmenter import ScanFeatures, Segmenter
from app.profiles import PAPER_CLASSES, QModel, SensorProfile
from app.scan import Scan

Labels = npt.NDArray[np.uint32]
CLASS_IDS = list(PAPER_CLASSES.values())

@dataclass
class LabelledScan:
    """A scan, its per-point features (geometric α) and its semantic ids (N,) uint32 (RELLIS-3D
    ids; ``truth``: the label file's own ids in ``ontology``, e.g. SemanticKITTI's, for that
    dataset's protocol). ``coarse``: 1 for a scan as recorded, k for its coarse copy (every
    k-th beam, featurised with k times wider cells: :func:`coarse_copies`)."""

    scan: Scan
    features: ScanFeatures
    labels: Labels
    source: str
    ontology: str = "rellis"
    truth: Labels | None = None
    coarse: int = 1

    def feature_params(self, params: FeatureParams) -> FeatureParams:
        """The parameters this scan is featurised with (a coarse copy's cells are wider)."""
        return coarse_params(params, self.coarse) if self.coarse > 1 else params


def coarse_copies(d: LabelledScan, seg: Segmenter, factors: Sequence[int]) -> list[LabelledScan]:
    """The coarse copies of a labelled scan, one per factor (see :mod:`app.fitting.augment`),
    featurised by ``seg`` (the scan's own geometric-α segmenter) with the scan's intensity
    scale; none of a copy. An organised scan keeps every k-th row of its range image; an
    unorganised one every k-th of its beams (its rings, else its elevation histogram's), and
    rings it has (its own field, or recovered from its order) stay the rows of its copy's
    projection."""
    if d.coarse != 1:
        return []
    grid, f = d.features.grid, d.features
    out = []
    for k in factors:
        ring = None
        if grid is not None:
            copy = coarse_scan(d.scan.with_grid(grid, checked=True), k)
            if copy is None:
                continue
            scan, idx = copy
        else:
            beams = coarse_beam_scan(d.scan, f.valid, f.ring, k)
            if beams is None:
                continue
            scan, idx, ring = beams
        feats = seg.features(scan, intensity_scale=f.intensity_scale)
        if f.ring is not None:
            # Rings recovered from the scan's order do not survive the cut (a copy has half
            # the lasers): its projection rows are the kept rings, as for the scan.
            feats = dataclasses.replace(feats, ring=ring)
        out.append(LabelledScan(scan, feats, d.labels[idx], d.source, d.ontology,
                                None if d.truth is None else d.truth[idx], k))
    return out


def groupings(d: LabelledScan, cfg: FusedConfig) -> list[PointFeatures]:
    """The fused features of a labelled scan, one per training grouping (:func:`phases`);
    element 0 is the grouping that is served."""
    params = d.feature_params(cfg.params)
    return [compute_features(d.scan.xyz, d.features, d.features.grid, params, cfg.features,
                             phase=p) for p in phases(d.features.grid, params)]


def _digest(scan: Scan) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(scan.xyz).tobytes())
    h.update(np.ascontiguousarray(scan.intensity).tobytes())
    return h.hexdigest()[:16]


def prepare_scan(
    seg: Segmenter, scan: Scan, raw_labels: np.ndarray, source: str, ontology: str = "rellis",
    what: str = "the scan",
) -> LabelledScan:
    """One labelled scan featurised by ``seg`` (a geometric-α segmenter of the profile).

    ``ontology``: the label file's ids, ``"rellis"`` or ``"semantickitti"`` (mapped to
    RELLIS-3D ids for fitting, see :mod:`app.datasets.semantickitti`). Raises
    InvalidParameter when the label array does not have one entry per point or holds ids
    outside its ontology (``what`` names the scan in the message).
    """
    labels = np.asarray(raw_labels)
    if labels.shape != (len(scan),):
        raise InvalidParameter(
            f"labels of {what} have {labels.size} entries but the scan has {len(scan)} "
            "points; upload the .label file that belongs to this scan"
        )
    ids = semantic_ids(labels)
    if ontology == "semantickitti":
        return LabelledScan(scan, seg.features(scan), semantickitti.to_rellis(ids), source,
                            ontology, ids)
    check_rellis_ids(ids)
    return LabelledScan(scan, seg.features(scan), ids, source)


def geometric_segmenter(profile: SensorProfile, q: QModel | None = None) -> Segmenter:
    """The segmenter fits featurise with: the profile, geometric α, its Q(r) (None for the
    reference sensor, so a converted profile is fitted on the intensities it serves)."""
    return Segmenter(profile, GeometricAlpha(), None, q)


def prepare(
    profile: SensorProfile, pairs: Sequence[tuple[Scan, np.ndarray]], sources: Sequence[str] = (),
    q: QModel | None = None, ontology: str = "rellis",
) -> list[LabelledScan]:
    """:func:`prepare_scan` of every (scan, labels) pair (``sources``: their names)."""
    seg = geometric_segmenter(profile, q)
    return [prepare_scan(seg, scan, raw, sources[i] if i < len(sources)
                         else f"upload {i + 1} ({_digest(scan)})", ontology, f"scan {i + 1}")
            for i, (scan, raw) in enumerate(pairs)]


def reflectivity(f: ScanFeatures, alpha_model: AlphaPredictor, alpha_max_rad: float) -> np.ndarray:
    """ρ̂ (N,) f32 of the selected points with another α model (NaN elsewhere)."""
    idx = np.flatnonzero(f.selected)
    rho = np.full(f.rng.shape, np.nan, dtype=np.float32)
    alpha = alpha_model.predict(f.normals[idx], f.beams[idx])
    rho[idx] = calibrated_intensity(f.intensity[idx], f.rng[idx], alpha, alpha_max_rad)
    return rho


#: Confidence thresholds tried for the fused model's ``min_confidence`` (0: none).
CONFIDENCE_GRID: tuple[float, ...] = (0.0, 0.3, 0.4, 0.5, 0.6)


def predict_modes(table: ModeTable, f: ScanFeatures, rho: np.ndarray) -> Labels:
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
    return [groupings(d, cfg) for d in data]


def fold_rows(
    pfs: Sequence[Sequence[PointFeatures]], data: Sequence[LabelledScan],
    masks: Sequence[np.ndarray], cfg: FusedConfig,
) -> list[tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]]:
    return [training_rows(pf, d.labels, m, cfg)
            for group, d, m in zip(pfs, data, masks, strict=True) for pf in group]


def fused_labels(
    model: FusedMLPClassifier, pf: PointFeatures, smoothing: SmoothingParams
) -> tuple[Labels, npt.NDArray[np.float32]]:
    """(N,) labels and (N,) confidences of one scan, as the service computes them."""
    logits = model.predict_logits(pf.matrix)
    labels = smooth_labels(logits, pf, tuple(int(c) for c in model.classes_), smoothing)
    return labels, point_confidence(logits, pf)


@dataclass(frozen=True)
class FoldSpec:
    """How scans are cut into held-out parts; ``describe`` is the report's wording for it.

    ``blocks`` / ``interleaved``: azimuth sectors within every scan. ``recordings``: whole
    recordings held out (``recordings`` names them; recording i is in fold ``i % n_folds``),
    what a fit over two or more recordings validates on (:meth:`across`).
    """

    kind: Literal["blocks", "interleaved", "recordings"] = "blocks"
    n_folds: int = 8
    guard_deg: float = 3.0
    sector_deg: float | None = None
    recordings: tuple[str, ...] = ()

    def across(self, recordings: Sequence[str], max_folds: int = 8) -> FoldSpec:
        """Held-out recordings when ``recordings`` (of the scans of a fit) has two or more
        distinct names, else this spec (blocks within the one recording)."""
        names = tuple(sorted(set(recordings)))
        if len(names) < 2:
            return self
        return FoldSpec("recordings", min(len(names), max_folds), 0.0, None, names)

    def masks(self, xyz: np.ndarray,
              recording: str | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """``n_folds`` pairs (train, test) of (N,) bool masks of one scan's points."""
        if self.kind == "recordings":
            if recording not in self.recordings:
                raise InvalidParameter(f"scan of unknown recording {recording!r}")
            fold = self.recordings.index(recording) % self.n_folds
            n = len(xyz)
            return [(np.full(n, k != fold), np.full(n, k == fold)) for k in range(self.n_folds)]
        return azimuth_sector_folds(xyz, n_folds=self.n_folds, guard_deg=self.guard_deg,
                                    sector_deg=self.sector_deg)

    def describe(self) -> str:
        if self.kind == "recordings":
            return (f"held-out recordings: the {len(self.recordings)} recordings of the fit in "
                    f"{self.n_folds} folds (recording i in fold i mod {self.n_folds}); every "
                    "part fitted on the other folds' recordings only and scored on the "
                    "held-out ones; confusion pooled over folds")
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

    def to_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "n_folds": self.n_folds, "guard_deg": self.guard_deg,
                "sector_deg": self.sector_deg, "recordings": list(self.recordings)}


#: Held-out blocks: 8 contiguous 45° blocks, 3° guard band (17 columns of a 2048-column scan:
#: wider than any neighbourhood the pipeline looks at: the normals' ±4 columns, the fused
#: windows' ≤ 7 columns). What every selection uses.
BLOCKS = FoldSpec("blocks", 8, 3.0)
#: The earlier within-scan protocol (4 folds of interleaved 10° sectors, 1.5° guard), kept to
#: show how much the protocol moves the numbers.
INTERLEAVED = FoldSpec("interleaved", 4, 1.5, 10.0)



def validation_header(folds: FoldSpec, near_range_m: float, semantickitti: bool,
                      n_extra: int = 0) -> dict[str, Any]:
    """The wording every validation entry of a report starts with: how the scans were cut
    (``method``, ``computed_on``) and what each protocol key scores."""
    describe = folds.describe()
    near = near_range_m
    return {
        "method": describe,
        "computed_on": describe.split(":", 1)[0]
        + (f" (+ every labelled point of {n_extra} scans of other recordings in each fold's "
           "training data)" if n_extra else ""),
        "protocol": {
            "paper_protocol": f"points of the five classes with range > {near} m",
            "all_ranges": "points of the five classes at every range (near-range points are "
            "unlabelled by the paper's method and count as misses)",
            "all_labelled": f"every labelled point with range > {near} m; another class "
            "predicted as one of the five is a false positive of it",
            **({"semantickitti": "SemanticKITTI ids, every range: terrain, vegetation, person "
                "groups (SPEC)"} if semantickitti else {}),
        },
    }
