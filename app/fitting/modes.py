"""Fitting the mode table: per-class peak of the calibrated-intensity distribution (paper §3).

The fitter streams: ``partial_fit`` adds a scan's ρ̂ to per-class log-spaced histograms
(:class:`app.fitting.stats.ClassHistograms`, exact and mergeable), and the table is read off the
histograms. The mode is the peak of the lightly smoothed density, refined to sub-bin accuracy
by a parabola through the peak bin and its two neighbours.

``space`` selects which density peaks and how the classifier measures distance:
``"linear"`` (the paper): the density per unit ρ̂ (counts / bin width) and ``|ρ̂ - mode|``;
``"log"``: the density per unit log ρ̂ (counts per log-spaced bin) and ``|log ρ̂ - log mode|``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter, NotFitted
from app.fitting.stats import ClassHistograms, class_id_tuple, log_edges
from app.pipeline.classify import ModeTable, Space
from app.profiles import CLASS_NAMES, PAPER_CLASSES

F64 = npt.NDArray[np.float64]


def _names_and_ids(
    classes: Mapping[str, int] | Iterable[int],
) -> tuple[tuple[str, ...], tuple[int, ...]]:
    if isinstance(classes, Mapping):
        ids = class_id_tuple(classes)
        return tuple(str(k) for k in classes), ids
    ids = class_id_tuple(classes)
    return tuple(CLASS_NAMES.get(c, str(c)) for c in ids), ids


def _smooth(counts: F64, sigma_bins: float) -> F64:
    """Gaussian smoothing (sigma in bins, zero padding) of a 1-D histogram."""
    if sigma_bins <= 0:
        return counts.astype(np.float64)
    half = max(1, math.ceil(3.0 * sigma_bins))
    x = np.arange(-half, half + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma_bins) ** 2)
    kernel /= kernel.sum()
    padded = np.concatenate([np.zeros(half), counts.astype(np.float64), np.zeros(half)])
    return np.convolve(padded, kernel, mode="valid")


def _value_at(edges: F64, pos: float) -> float:
    """ρ̂ at fractional bin position ``pos`` (bin i spans [i, i+1)), log-interpolated."""
    pos = min(max(pos, 0.0), edges.size - 1.0)
    i = min(math.floor(pos), edges.size - 2)
    f = pos - i
    return float(math.exp((1.0 - f) * math.log(edges[i]) + f * math.log(edges[i + 1])))


def _quantile(edges: F64, counts: F64, q: float) -> float:
    """q-quantile of a histogram, log-interpolated inside the bin."""
    cdf = np.cumsum(counts)
    target = q * cdf[-1]
    i = int(np.searchsorted(cdf, target, side="left"))
    i = min(i, counts.size - 1)
    below = cdf[i - 1] if i > 0 else 0.0
    f = (target - below) / counts[i] if counts[i] > 0 else 0.5
    return _value_at(edges, i + float(f))


class ModeTableFitter:
    """Per-class calibrated-intensity modes from labelled ρ̂ (streaming, mergeable).

    Args:
        classes: ``{name: id}`` of the classes to fit (default: the paper's five).
        n_bins: number of log-spaced histogram bins between ``lo`` and ``hi``.
        lo, hi: histogram range of ρ̂ in counts·m² (> 0). RELLIS OS1 grass/tree/bush/person/
            puddle beyond 6 m have I·R² in ~2e3..5e4 and 1/cos α <= 5.8 (α <= 80°), so the
            default 1e2..1e7 holds them with 4.6 % wide bins.
        min_points: a class with fewer labelled points (inside the histogram range) cannot be
            fitted: InvalidParameter, or left out of the table with ``allow_missing``.
        smoothing: Gaussian smoothing sigma in bins before taking the peak (0 = none).
        space: ``"linear"`` (paper) or ``"log"``, see the module docstring.
        min_range_m: when ``partial_fit`` gets ranges, only points beyond this range count
            (paper: 6 m, outside the near-range zone).
        allow_missing: leave classes with too few points out instead of raising.
    """

    def __init__(
        self,
        classes: Mapping[str, int] | Iterable[int] = PAPER_CLASSES,
        n_bins: int = 256,
        lo: float = 1e2,
        hi: float = 1e7,
        min_points: int = 50,
        smoothing: float = 1.0,
        space: Space = "linear",
        min_range_m: float = 6.0,
        allow_missing: bool = False,
    ) -> None:
        self.classes = classes
        self.n_bins = n_bins
        self.lo = lo
        self.hi = hi
        self.min_points = min_points
        self.smoothing = smoothing
        self.space = space
        self.min_range_m = min_range_m
        self.allow_missing = allow_missing
        self._hist: ClassHistograms | None = None
        self._table: ModeTable | None = None
        self._range_filtered: bool | None = None

    # ------------------------------------------------------------------ accumulate
    def _new_histograms(self) -> ClassHistograms:
        if self.space not in ("linear", "log"):
            raise InvalidParameter(f"space must be 'linear' or 'log', got {self.space!r}")
        if int(self.min_points) < 1:
            raise InvalidParameter(f"min_points must be >= 1, got {self.min_points}")
        if not (math.isfinite(self.smoothing) and self.smoothing >= 0):
            raise InvalidParameter(f"smoothing must be >= 0 bins, got {self.smoothing}")
        _, ids = _names_and_ids(self.classes)
        return ClassHistograms(log_edges(self.lo, self.hi, self.n_bins), ids)

    def reset(self) -> ModeTableFitter:
        """Forget everything accumulated."""
        self._hist = None
        self._table = None
        self._range_filtered = None
        return self

    def partial_fit(
        self, rho: npt.ArrayLike, labels: npt.ArrayLike, rng: npt.ArrayLike | None = None
    ) -> ModeTableFitter:
        """Add one batch of labelled calibrated intensities.

        Args:
            rho: (N,) float ρ̂ in counts·m² (NaN for points without one: ignored).
            labels: (N,) integer semantic ids.
            rng: optional (N,) range in metres; if given, only points with
                ``rng > min_range_m`` are used.
        Returns:
            self.
        """
        r = np.asarray(rho, dtype=np.float64)
        lab = np.asarray(labels)
        if r.ndim != 1 or lab.shape != r.shape:
            raise BadInput(
                f"rho and labels must be 1-D arrays of one length, got {r.shape} and {lab.shape}"
            )
        if rng is not None:
            rr = np.asarray(rng, dtype=np.float64)
            if rr.shape != r.shape:
                raise BadInput(f"rng must have one range per point ({r.shape[0]}), got {rr.shape}")
            with np.errstate(invalid="ignore"):
                keep = rr > self.min_range_m
            r, lab = r[keep], lab[keep]
        if self._hist is None:
            self._hist = self._new_histograms()
        self._hist.update(r, lab)
        filtered = rng is not None
        self._range_filtered = filtered if self._range_filtered is None else (
            self._range_filtered and filtered
        )
        self._table = None
        return self

    def fit(
        self, rho: npt.ArrayLike, labels: npt.ArrayLike, rng: npt.ArrayLike | None = None
    ) -> ModeTableFitter:
        """Reset, :meth:`partial_fit`, and build the table (raising now if a class is short)."""
        self.reset()
        self.partial_fit(rho, labels, rng)
        _ = self.table_
        return self

    @classmethod
    def from_histograms(cls, hist: ClassHistograms, *, range_filtered: bool = True,
                        **params: Any) -> ModeTableFitter:
        """A fitter holding ``hist`` (e.g. merged elsewhere, or read back from a cache);
        ``params`` as the constructor's, ``hist`` built with the same edges and classes."""
        f = cls(**params)
        expect = f._new_histograms()
        if tuple(hist.class_ids) != tuple(expect.class_ids) or not np.array_equal(
                hist.edges, expect.edges):
            raise InvalidParameter("the histograms were built with other bins or classes")
        f._hist = hist
        f._range_filtered = range_filtered
        return f

    def merge(self, other: ModeTableFitter) -> ModeTableFitter:
        """Add another fitter's histograms (built with the same settings) to this one."""
        if other._hist is None:
            return self
        if self._hist is None:
            self._hist = self._new_histograms()
        self._hist = self._hist.merge(other._hist)
        flags = [f for f in (self._range_filtered, other._range_filtered) if f is not None]
        self._range_filtered = all(flags) if flags else None
        self._table = None
        return self

    @property
    def histograms_(self) -> ClassHistograms:
        """The accumulated per-class histograms."""
        if self._hist is None:
            raise NotFitted("the mode fitter has seen no data; call fit or partial_fit first")
        return self._hist

    # ------------------------------------------------------------------ read out
    def _mode(self, counts: F64) -> float:
        edges = self.histograms_.edges
        density = counts.astype(np.float64)
        if self.space == "linear":
            density = density / np.diff(edges)  # per unit ρ̂, not per bin
        s = _smooth(density, float(self.smoothing))
        i = int(np.argmax(s))
        pos = i + 0.5
        if 0 < i < s.size - 1:
            a, b, c = s[i - 1], s[i], s[i + 1]
            den = a - 2.0 * b + c
            if den < 0:
                pos += float(np.clip(0.5 * (a - c) / den, -0.5, 0.5))
        return _value_at(edges, pos)

    def _short_message(self, name: str, n: int) -> str:
        where = (
            f"beyond {self.min_range_m:g} m"
            if self._range_filtered
            else "with a calibrated intensity in the histogram range"
        )
        return (
            f"class {name!r} has {n} labelled points {where}; at least {self.min_points} "
            "are needed to fit its mode"
        )

    @property
    def table_(self) -> ModeTable:
        """The fitted :class:`ModeTable` (computed from the histograms, cached)."""
        if self._table is not None:
            return self._table
        hist = self.histograms_
        names, ids = _names_and_ids(self.classes)
        rows: list[tuple[int, str, float, float, int]] = []
        for name, cid in zip(names, ids, strict=True):
            counts = hist.counts(cid).astype(np.float64)
            n = int(counts.sum())
            if n < int(self.min_points):
                if self.allow_missing:
                    continue
                raise InvalidParameter(self._short_message(name, n))
            mode = self._mode(counts)
            spread = 0.5 * (
                _quantile(hist.edges, counts, 0.84) - _quantile(hist.edges, counts, 0.16)
            )
            rows.append((cid, name, mode, spread, n))
        if not rows:
            raise InvalidParameter(
                f"no class has the {self.min_points} labelled points needed to fit a mode"
            )
        self._table = ModeTable(
            class_ids=tuple(r[0] for r in rows),
            names=tuple(r[1] for r in rows),
            modes=tuple(r[2] for r in rows),
            spreads=tuple(r[3] for r in rows),
            counts=tuple(r[4] for r in rows),
            space=self.space,
        )
        return self._table

    @property
    def report_(self) -> dict[str, Any]:
        """JSON-safe fit report: settings, per-class counts/mode/spread/percentiles, histograms.

        Classes left out (``allow_missing``) appear with ``"fitted": false``.
        """
        hist = self.histograms_
        table = self.table_
        names, ids = _names_and_ids(self.classes)
        per_class: dict[str, Any] = {}
        for name, cid in zip(names, ids, strict=True):
            counts = hist.counts(cid)
            entry: dict[str, Any] = {
                "id": cid,
                "points": int(counts.sum()),
                "outside_histogram": hist.outside(cid),
                "fitted": cid in table.class_ids,
            }
            if entry["fitted"]:
                c = counts.astype(np.float64)
                entry.update(
                    mode=table.mode_of(cid),
                    spread=table.spreads[table.class_ids.index(cid)],
                    percentiles={
                        str(q): _quantile(hist.edges, c, q / 100.0) for q in (5, 16, 50, 84, 95)
                    },
                )
            entry["histogram"] = counts.tolist()
            per_class[name] = entry
        return {
            "space": self.space,
            "units": "counts*m^2",
            "n_bins": int(self.n_bins),
            "range": [float(self.lo), float(self.hi)],
            "smoothing_bins": float(self.smoothing),
            "min_points": int(self.min_points),
            "min_range_m": float(self.min_range_m) if self._range_filtered else None,
            "edges": hist.edges.tolist(),
            "classes": per_class,
        }
