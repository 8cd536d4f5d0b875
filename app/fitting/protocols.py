"""Evaluation protocols (SPEC "Evaluation protocols"): which points count and how.

One :class:`ProtocolScorer` per protocol accumulates a confusion matrix over scans; every
score in the CLI's ``eval``, in ``report.json`` and in the README comes from here.

* ``paper`` — points whose ground truth is one of the five paper classes (grass 3, tree 4,
  person 17, bush 19, puddle 31) beyond ``min_range_m`` (6 m): the paper's Table 1 protocol.
  A prediction of any other id on such a point is a miss.
* ``all-labelled`` — every point with a ground-truth label (id != 0) beyond ``min_range_m``.
  A point of another class (concrete, fence, ...) predicted as one of the five is a false
  positive of that class; ``iou`` keys stay the five classes. This is what a user sees on a
  real scene, where most returns are none of the five.
* ``semantickitti`` — ground truth in SemanticKITTI ids, every point not unlabelled (0) or
  outlier (1), every range; predictions grouped (grass -> terrain, tree and bush ->
  vegetation, person -> person, anything else -> other); ``iou`` keys terrain, vegetation,
  person.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.datasets import semantickitti as sk
from app.errors import BadInput, InvalidParameter
from app.fitting.metrics import miou
from app.profiles import CLASS_NAMES, PAPER_CLASSES
from app.reports.ontology import RELLIS_ONTOLOGY

ProtocolName = Literal["paper", "all-labelled", "semantickitti"]
PROTOCOLS: tuple[str, ...] = ("paper", "all-labelled", "semantickitti")
FIVE: tuple[int, ...] = tuple(PAPER_CLASSES.values())


def check_rellis_ids(gt: npt.ArrayLike) -> None:
    """InvalidParameter naming the ids of ``gt`` that RELLIS-3D does not define (e.g. a
    SemanticKITTI label file evaluated without ``--ontology semantickitti``)."""
    u = np.unique(np.asarray(gt))
    bad = [int(i) for i in u if int(i) not in RELLIS_ONTOLOGY]
    if bad:
        raise InvalidParameter(
            f"the labels hold ids {bad[:8]} that are not RELLIS-3D ids; for SemanticKITTI "
            "labels use --ontology semantickitti"
        )


class ProtocolScorer:
    """Confusion counts of one protocol, summed over scans.

    Args:
        protocol: ``"paper"``, ``"all-labelled"`` or ``"semantickitti"``.
        min_range_m: exclusive lower range limit in metres for the first two (None: every
            range); ignored by ``semantickitti``, which scores every range.
    """

    def __init__(self, protocol: str, min_range_m: float | None = 6.0) -> None:
        if protocol not in PROTOCOLS:
            raise InvalidParameter(f"protocol must be one of {list(PROTOCOLS)}, got {protocol!r}")
        self.protocol = protocol
        self.min_range_m = None if protocol == "semantickitti" else min_range_m
        if protocol == "semantickitti":
            self.names: tuple[str, ...] = tuple(sk.EVAL_GROUPS)
        else:
            self.names = tuple(CLASS_NAMES[c] for c in FIVE)
        k = len(self.names)
        # rows: true class (last row: another labelled class, all-labelled / semantickitti
        # only); columns: predicted class (last: anything else, 0 included).
        self.confusion = np.zeros((k + 1, k + 1), dtype=np.int64)

    def check_labels(self, gt: npt.ArrayLike) -> None:
        """InvalidParameter when ``gt`` holds ids outside this protocol's ontology."""
        if self.protocol == "semantickitti":
            bad = sk.unknown_ids(gt)
            if bad:
                raise InvalidParameter(
                    f"the labels hold ids {bad[:8]} that are not SemanticKITTI ids; drop "
                    "--ontology semantickitti for RELLIS-3D labels"
                )
        else:
            check_rellis_ids(gt)

    def add(
        self, gt: npt.ArrayLike, pred: npt.ArrayLike, rng: npt.ArrayLike,
        mask: npt.ArrayLike | None = None,
    ) -> ProtocolScorer:
        """Count one scan.

        Args:
            gt: (N,) integer ground-truth semantic ids (RELLIS-3D, or SemanticKITTI for that
                protocol). pred: (N,) integer predicted RELLIS-3D ids (0 = no label).
            rng: (N,) ranges in metres. mask: (N,) bool, the points that may be scored (e.g.
                a held-out block), default all.
        Returns:
            self.
        """
        g = np.asarray(gt).astype(np.int64, copy=False)
        p = np.asarray(pred).astype(np.int64, copy=False)
        r = np.asarray(rng, dtype=np.float64)
        if g.ndim != 1 or p.shape != g.shape or r.shape != g.shape:
            raise BadInput(
                f"labels, predictions and ranges must be 1-D of one length, got {g.shape}, "
                f"{p.shape}, {r.shape}"
            )
        # A copy: the caller's mask is shared by the other protocols' scorers.
        use = np.ones(g.shape, dtype=bool) if mask is None else np.array(mask, dtype=bool)
        if self.min_range_m is not None:
            with np.errstate(invalid="ignore"):
                use = use & (r > float(self.min_range_m))
        k = len(self.names)
        if self.protocol == "semantickitti":
            use &= ~np.isin(g, sk.UNSCORED)
            gi = np.full(g.shape, k, dtype=np.int64)
            pi = np.full(g.shape, k, dtype=np.int64)
            for i, name in enumerate(self.names):
                gi[np.isin(g, sk.EVAL_GROUPS[name])] = i
                pi[np.isin(p, sk.PREDICTION_GROUPS[name])] = i
        else:
            if self.protocol == "paper":
                use &= np.isin(g, FIVE)
            else:
                use &= g != 0
            lut = np.full(max(max(FIVE), int(g.max(initial=0)), int(p.max(initial=0))) + 1, k,
                          dtype=np.int64)
            lut[list(FIVE)] = np.arange(k)
            gi = lut[np.clip(g, 0, None)]
            pi = lut[np.clip(p, 0, None)]
        flat = gi[use] * (k + 1) + pi[use]
        self.confusion += np.bincount(flat, minlength=(k + 1) ** 2).reshape(k + 1, k + 1)
        return self

    def merge(self, other: ProtocolScorer) -> ProtocolScorer:
        """Add another scorer's counts (same protocol)."""
        if other.protocol != self.protocol:
            raise InvalidParameter("cannot merge scores of different protocols")
        self.confusion += other.confusion
        return self

    def iou(self) -> dict[str, float]:
        """Per-class IoU in percent (NaN where a class is absent from truth and prediction):
        TP / (TP + FN + FP), FP counted over every scored point of another class."""
        m = self.confusion
        k = len(self.names)
        tp = np.diag(m)[:k].astype(np.float64)
        fn = m[:k].sum(axis=1) - tp
        fp = m[:, :k].sum(axis=0) - tp
        den = tp + fn + fp
        with np.errstate(invalid="ignore", divide="ignore"):
            iou = np.where(den > 0, 100.0 * tp / den, np.nan)
        return {n: float(v) for n, v in zip(self.names, iou, strict=True)}

    @property
    def points(self) -> int:
        return int(self.confusion.sum())

    def result(self, with_confusion: bool = False) -> dict[str, Any]:
        """``{"iou": {name: %}, "miou": %, "points": n}`` (rounded to 0.01; the SPEC's eval
        shape), plus the confusion matrix when asked."""
        iou = self.iou()
        out: dict[str, Any] = {
            "iou": {n: round(v, 2) if np.isfinite(v) else None for n, v in iou.items()},
            "miou": round(float(miou(iou)), 2),
            "points": self.points,
        }
        if with_confusion:
            out["confusion"] = self.confusion.tolist()
        return out


class ProtocolScorers:
    """The report's protocols side by side (keys of every ``validation`` entry):

    ``paper_protocol`` (the five classes beyond ``near_range_m``), ``all_ranges`` (the five at
    every range), ``all_labelled`` (every labelled point beyond ``near_range_m``) and, with
    ``semantickitti``, ``semantickitti`` (scored on the label files' own SemanticKITTI ids).
    """

    def __init__(self, near_range_m: float, semantickitti: bool = False) -> None:
        self.scorers = {
            "paper_protocol": ProtocolScorer("paper", near_range_m),
            "all_ranges": ProtocolScorer("paper", None),
            "all_labelled": ProtocolScorer("all-labelled", near_range_m),
        }
        if semantickitti:
            self.scorers["semantickitti"] = ProtocolScorer("semantickitti")

    def add(
        self, gt: npt.ArrayLike, pred: npt.ArrayLike, rng: npt.ArrayLike,
        mask: npt.ArrayLike | None = None, truth: npt.ArrayLike | None = None,
    ) -> ProtocolScorers:
        """Count one scan: ``gt`` (N,) RELLIS-3D ids, ``truth`` (N,) SemanticKITTI ids (for that
        protocol; skipped when None), the rest as :meth:`ProtocolScorer.add`."""
        for key, sc in self.scorers.items():
            if key != "semantickitti":
                sc.add(gt, pred, rng, mask)
            elif truth is not None:
                sc.add(truth, pred, rng, mask)
        return self

    def merge(self, other: ProtocolScorers) -> ProtocolScorers:
        """Add another set's counts (same protocols)."""
        if set(other.scorers) != set(self.scorers):
            raise InvalidParameter("cannot merge scores of different protocol sets")
        for key, sc in self.scorers.items():
            sc.merge(other.scorers[key])
        return self

    def to_arrays(self, prefix: str) -> dict[str, np.ndarray]:
        """The confusion counts as ``{prefix + protocol key: (K+1, K+1) int64}``."""
        return {prefix + key: sc.confusion for key, sc in self.scorers.items()}

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], prefix: str, near_range_m: float,
                    semantickitti: bool) -> ProtocolScorers:
        out = cls(near_range_m, semantickitti)
        for key, sc in out.scorers.items():
            sc.confusion = np.asarray(arrays[prefix + key], dtype=np.int64).copy()
        return out

    def result(self) -> dict[str, Any]:
        """``{protocol key: {"iou", "miou", "points", "confusion"}}``; the paper protocols'
        confusion is (K, K+1) (rows: true class, columns: predicted, last = anything else),
        the others' (K+1, K+1) (last row: points of other classes)."""
        out = {}
        for key, sc in self.scorers.items():
            r = sc.result(with_confusion=True)
            if sc.protocol == "paper":
                r["confusion"] = r["confusion"][:-1]  # the paper protocols score no other class
            out[key] = r
        return out
