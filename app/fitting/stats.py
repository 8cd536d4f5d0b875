"""Mergeable sufficient statistics for the fits.

Every fit of the paper reduces a labelled dataset to small, fixed-size tables:

* :class:`RangeBinnedMax` — per class and range bin, the brightest return and the point count
  (the α ground truth of eq. 6 and the Velodyne ratio ``Q(r) = max_os(r) / max_vel(r)``);
* :class:`ClassHistograms` — per class, a histogram of calibrated intensity ρ̂ (the mode table).

Both are updated scan by scan in bounded memory (a fit over 13,000 scans never holds more than
one scan), and ``merge`` combines statistics built in different processes or machines. Merging
is *exact*: a max of maxima and a sum of integer counts, so ``a.update(x).merge(b.update(y))``
equals one statistic updated with ``x`` and ``y`` concatenated, bit for bit. ``to_dict`` /
``from_dict`` give a JSON-safe form to ship statistics between workers.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]


def class_id_tuple(classes: Mapping[str, int] | Iterable[int]) -> tuple[int, ...]:
    """Class ids from a ``{name: id}`` mapping (its values) or an iterable of ids.

    Raises InvalidParameter for an empty, negative or duplicated set of ids.
    """
    ids = tuple(int(c) for c in (classes.values() if isinstance(classes, Mapping) else classes))
    if not ids:
        raise InvalidParameter("at least one class id is needed")
    if len(set(ids)) != len(ids):
        raise InvalidParameter(f"class ids must be unique, got {list(ids)}")
    if min(ids) < 0 or max(ids) > 0xFFFFFFFF:
        raise InvalidParameter(f"class ids must be uint32 values, got {list(ids)}")
    return ids


def class_index(labels: np.ndarray, class_ids: tuple[int, ...]) -> npt.NDArray[np.intp]:
    """Position of each label in ``class_ids``, -1 for labels that are none of them.

    Args:
        labels: (N,) integer semantic ids (any integer dtype).
        class_ids: K distinct ids.
    Returns:
        (N,) intp in [-1, K).
    """
    ids = np.asarray(class_ids, dtype=np.int64)
    order = np.argsort(ids, kind="stable")
    sorted_ids = ids[order]
    lab = np.asarray(labels).astype(np.int64, copy=False)
    # O(N log K) and independent of the largest label value (no lookup table of size max id).
    pos = np.searchsorted(sorted_ids, lab)
    pos_c = np.minimum(pos, len(ids) - 1)
    hit = sorted_ids[pos_c] == lab
    return np.where(hit, order[pos_c], -1).astype(np.intp, copy=False)


def class_row(class_ids: tuple[int, ...], class_id: int, what: str) -> int:
    """Row of ``class_id`` in per-class statistics; InvalidParameter for an unknown class."""
    try:
        return class_ids.index(int(class_id))
    except ValueError:
        raise InvalidParameter(
            f"class {class_id} is not one of the {what} classes {list(class_ids)}"
        ) from None


def _as_1d(name: str, a: Any, n: int | None = None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 1:
        raise BadInput(f"{name} must be a 1-D array, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise BadInput(f"{name} has {arr.shape[0]} values but {n} were expected (one per point)")
    return arr


def _labels_1d(labels: Any, n: int) -> np.ndarray:
    lab = _as_1d("labels", labels, n)
    if lab.size and not np.issubdtype(lab.dtype, np.integer):
        raise BadInput(f"labels must be integer class ids, got dtype {lab.dtype}")
    return lab


class RangeBinnedMax:
    """Per class and range bin: maximum of a per-point value, where it was seen, point count.

    ``argmax_ranges`` is the range of the point holding the maximum (the nearest one on ties),
    so a fit can place a bin's maximum at the range it was observed at instead of the bin
    centre (with 1/R² fall-off the brightest return sits near the bin's near edge).

    Bins are ``[k w, (k+1) w)`` for ``k = 0 .. n_bins-1`` with ``w = bin_width_m`` and
    ``n_bins = ceil(r_max_m / w)``; points outside ``[0, n_bins w)``, with a non-finite value or
    range, or whose label is not one of ``classes`` are ignored.

    Args:
        bin_width_m: range bin width in metres (> 0).
        r_max_m: upper end of the binned ranges in metres (> 0).
        classes: ``{name: id}`` or an iterable of semantic ids (uint32 RELLIS ids).
    """

    def __init__(
        self,
        bin_width_m: float,
        r_max_m: float,
        classes: Mapping[str, int] | Iterable[int],
    ) -> None:
        if not (np.isfinite(bin_width_m) and bin_width_m > 0):
            raise InvalidParameter(f"bin_width_m must be a positive number, got {bin_width_m}")
        if not (np.isfinite(r_max_m) and r_max_m > 0):
            raise InvalidParameter(f"r_max_m must be a positive number, got {r_max_m}")
        self.bin_width_m = float(bin_width_m)
        self.r_max_m = float(r_max_m)
        self.class_ids = class_id_tuple(classes)
        # 1e-9 absorbs r_max / w = 119.99999999 style rounding so 60 / 0.5 gives 120 bins.
        self.n_bins = max(1, int(np.ceil(self.r_max_m / self.bin_width_m - 1e-9)))
        k = len(self.class_ids)
        self._max: F64 = np.full((k, self.n_bins), -np.inf, dtype=np.float64)
        self._arg_r: F64 = np.full((k, self.n_bins), np.inf, dtype=np.float64)
        self._count: I64 = np.zeros((k, self.n_bins), dtype=np.int64)

    # ------------------------------------------------------------------ geometry
    @property
    def edges(self) -> F64:
        """(n_bins + 1,) f64 bin edges in metres."""
        return np.arange(self.n_bins + 1, dtype=np.float64) * self.bin_width_m

    @property
    def centers(self) -> F64:
        """(n_bins,) f64 bin centres in metres."""
        return (np.arange(self.n_bins, dtype=np.float64) + 0.5) * self.bin_width_m

    def bin_index(self, rng: npt.ArrayLike) -> npt.NDArray[np.intp]:
        """Bin of each range (metres, (N,)) -> (N,) intp, -1 outside the bins or non-finite."""
        r = np.asarray(rng, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            k = np.floor(r / self.bin_width_m)
            ok = np.isfinite(k) & (k >= 0) & (k < self.n_bins)
        return np.where(ok, k, -1).astype(np.intp)

    # ------------------------------------------------------------------ accumulate
    def update(
        self, values: npt.ArrayLike, rng: npt.ArrayLike, labels: npt.ArrayLike
    ) -> RangeBinnedMax:
        """Add one batch of points.

        Args:
            values: (N,) float, the quantity whose maximum is kept (e.g. raw intensity, counts).
            rng: (N,) float, range in metres.
            labels: (N,) integer semantic ids.
        Returns:
            self.
        """
        v = _as_1d("values", values).astype(np.float64, copy=False)
        n = v.shape[0]
        r = _as_1d("rng", rng, n)
        lab = _labels_1d(labels, n)
        if n == 0:
            return self
        b = self.bin_index(r)
        c = class_index(lab, self.class_ids)
        ok = (b >= 0) & (c >= 0) & np.isfinite(v)
        flat = c[ok] * self.n_bins + b[ok]
        vals = v[ok]
        rr = r[ok].astype(np.float64, copy=False)
        size = self._max.size
        self._count += np.bincount(flat, minlength=size).reshape(self._count.shape)
        mx = self._max.reshape(-1)
        arg = self._arg_r.reshape(-1)
        old = mx.copy()
        np.maximum.at(mx, flat, vals)
        # Range of the (nearest) point holding each bin's new maximum: (max, then min range)
        # is a total order, so the result does not depend on batch order or merges.
        hit = vals == mx[flat]
        cand = np.full(size, np.inf)
        np.minimum.at(cand, flat[hit], rr[hit])
        raised = mx > old
        arg[raised] = cand[raised]
        same = ~raised & np.isfinite(cand)
        arg[same] = np.minimum(arg[same], cand[same])
        return self

    def _check_compatible(self, other: RangeBinnedMax) -> None:
        if (
            self.bin_width_m != other.bin_width_m
            or self.n_bins != other.n_bins
            or self.class_ids != other.class_ids
        ):
            raise InvalidParameter(
                "cannot merge range-binned maxima with different bins or classes: "
                f"{self.bin_width_m} m x {self.n_bins} for {list(self.class_ids)} vs "
                f"{other.bin_width_m} m x {other.n_bins} for {list(other.class_ids)}"
            )

    def merge(self, other: RangeBinnedMax) -> RangeBinnedMax:
        """A new statistic equal to one built from both inputs' points (exact)."""
        self._check_compatible(other)
        out = RangeBinnedMax(self.bin_width_m, self.r_max_m, self.class_ids)
        out._max = np.maximum(self._max, other._max)
        out._arg_r = np.where(
            self._max > other._max,
            self._arg_r,
            np.where(
                other._max > self._max, other._arg_r, np.minimum(self._arg_r, other._arg_r)
            ),
        )
        out._count = self._count + other._count
        return out

    # ------------------------------------------------------------------ read out
    def _row(self, class_id: int) -> int:
        return class_row(self.class_ids, class_id, "binned")

    def maxima(self, class_id: int) -> F64:
        """(n_bins,) f64 maximum value per bin for ``class_id``, NaN where the bin is empty."""
        row = self._max[self._row(class_id)]
        return np.where(np.isfinite(row), row, np.nan)

    def argmax_ranges(self, class_id: int) -> F64:
        """(n_bins,) f64 range (m) of the point holding each bin's maximum, NaN where empty."""
        row = self._arg_r[self._row(class_id)]
        return np.where(np.isfinite(row), row, np.nan)

    @property
    def counts(self) -> I64:
        """(K, n_bins) int64 number of points per class (row, in ``class_ids`` order) and bin."""
        return self._count.copy()

    def class_counts(self, class_id: int) -> I64:
        """(n_bins,) int64 number of points of ``class_id`` per bin."""
        return self._count[self._row(class_id)].copy()

    @property
    def all_maxima(self) -> F64:
        """(K, n_bins) f64 maxima (rows in ``class_ids`` order), NaN where empty."""
        return np.where(np.isfinite(self._max), self._max, np.nan)

    # ------------------------------------------------------------------ serialise
    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form (empty bins' maxima are ``None``)."""
        return {
            "kind": "range_binned_max",
            "bin_width_m": self.bin_width_m,
            "r_max_m": self.r_max_m,
            "class_ids": list(self.class_ids),
            "maxima": [[float(x) if np.isfinite(x) else None for x in row] for row in self._max],
            "argmax_range_m": [
                [float(x) if np.isfinite(x) else None for x in row] for row in self._arg_r
            ],
            "counts": self._count.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RangeBinnedMax:
        """Inverse of :meth:`to_dict`; BadInput when the data is malformed."""
        try:
            if data.get("kind") != "range_binned_max":
                raise ValueError(f"kind is {data.get('kind')!r}, not 'range_binned_max'")
            out = cls(float(data["bin_width_m"]), float(data["r_max_m"]), data["class_ids"])
            mx = np.array(
                [[-np.inf if x is None else float(x) for x in row] for row in data["maxima"]],
                dtype=np.float64,
            )
            arg = np.array(
                [[np.inf if x is None else float(x) for x in row]
                 for row in data["argmax_range_m"]],
                dtype=np.float64,
            )
            cnt = np.asarray(data["counts"], dtype=np.int64)
        except InvalidParameter as exc:
            raise BadInput(f"range-binned maxima are invalid: {exc}") from exc
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise BadInput(f"range-binned maxima are malformed: {exc}") from exc
        shape = (len(out.class_ids), out.n_bins)
        if mx.shape != shape or cnt.shape != shape or arg.shape != shape:
            raise BadInput(
                f"range-binned maxima must be {shape[0]}x{shape[1]} tables, "
                f"got {mx.shape}, {arg.shape} and {cnt.shape}"
            )
        if np.any(cnt < 0) or np.any(np.isnan(mx)) or np.any(np.isposinf(mx)):
            raise BadInput("range-binned maxima hold negative counts or non-finite maxima")
        if np.any(np.isfinite(mx) != np.isfinite(arg)):
            raise BadInput("range-binned maxima and their ranges do not match")
        out._max = mx
        out._arg_r = arg
        out._count = cnt
        return out


def log_edges(lo: float, hi: float, n_bins: int) -> F64:
    """(n_bins + 1,) f64 log-spaced edges from ``lo`` to ``hi`` (both > 0, lo < hi)."""
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo < hi):
        raise InvalidParameter(f"log-spaced bins need 0 < lo < hi, got lo={lo}, hi={hi}")
    if int(n_bins) < 1:
        raise InvalidParameter(f"n_bins must be at least 1, got {n_bins}")
    return np.geomspace(float(lo), float(hi), int(n_bins) + 1)


class ClassHistograms:
    """Per-class histograms of calibrated intensity ρ̂ (counts·m²) on fixed edges.

    Bins are ``[e_i, e_{i+1})`` except the last, which includes its right edge (as
    ``np.histogram``). Finite values outside ``[e_0, e_B]`` are counted per class in
    ``outside``; non-finite values and labels not in ``classes`` are ignored.

    Args:
        edges: (B + 1,) strictly increasing bin edges (usually :func:`log_edges`).
        classes: ``{name: id}`` or an iterable of semantic ids.
    """

    def __init__(self, edges: npt.ArrayLike, classes: Mapping[str, int] | Iterable[int]) -> None:
        e = np.asarray(edges, dtype=np.float64)
        if e.ndim != 1 or e.size < 2 or not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
            raise InvalidParameter(
                "histogram edges must be at least 2 finite, strictly increasing values"
            )
        self.edges: F64 = e
        self.class_ids = class_id_tuple(classes)
        self._counts: I64 = np.zeros((len(self.class_ids), e.size - 1), dtype=np.int64)
        self._outside: I64 = np.zeros(len(self.class_ids), dtype=np.int64)

    @property
    def n_bins(self) -> int:
        return int(self.edges.size - 1)

    def update(self, values: npt.ArrayLike, labels: npt.ArrayLike) -> ClassHistograms:
        """Add one batch.

        Args:
            values: (N,) float calibrated intensities (counts·m²).
            labels: (N,) integer semantic ids.
        Returns:
            self.
        """
        v = _as_1d("values", values).astype(np.float64, copy=False)
        lab = _labels_1d(labels, v.shape[0])
        if v.size == 0:
            return self
        c = class_index(lab, self.class_ids)
        fin = np.isfinite(v) & (c >= 0)
        b = np.searchsorted(self.edges, v, side="right") - 1
        b = np.where(v == self.edges[-1], self.n_bins - 1, b)  # right edge belongs to last bin
        inside = fin & (b >= 0) & (b < self.n_bins)
        k = len(self.class_ids)
        flat = c[inside] * self.n_bins + b[inside]
        self._counts += np.bincount(flat, minlength=k * self.n_bins).reshape(self._counts.shape)
        self._outside += np.bincount(c[fin & ~inside], minlength=k)
        return self

    def merge(self, other: ClassHistograms) -> ClassHistograms:
        """A new histogram set equal to one built from both inputs' values (exact)."""
        if not np.array_equal(self.edges, other.edges) or self.class_ids != other.class_ids:
            raise InvalidParameter("cannot merge histograms with different edges or classes")
        out = ClassHistograms(self.edges, self.class_ids)
        out._counts = self._counts + other._counts
        out._outside = self._outside + other._outside
        return out

    def _row(self, class_id: int) -> int:
        return class_row(self.class_ids, class_id, "histogram")

    def counts(self, class_id: int) -> I64:
        """(B,) int64 histogram of ``class_id``."""
        return self._counts[self._row(class_id)].copy()

    def outside(self, class_id: int) -> int:
        """Number of finite values of ``class_id`` that fell outside the edges."""
        return int(self._outside[self._row(class_id)])

    def total(self, class_id: int) -> int:
        """Number of values of ``class_id`` inside the edges."""
        return int(self._counts[self._row(class_id)].sum())

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe form."""
        return {
            "kind": "class_histograms",
            "edges": self.edges.tolist(),
            "class_ids": list(self.class_ids),
            "counts": self._counts.tolist(),
            "outside": self._outside.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ClassHistograms:
        """Inverse of :meth:`to_dict`; BadInput when the data is malformed."""
        try:
            if data.get("kind") != "class_histograms":
                raise ValueError(f"kind is {data.get('kind')!r}, not 'class_histograms'")
            out = cls(data["edges"], data["class_ids"])
            cnt = np.asarray(data["counts"], dtype=np.int64)
            outside = np.asarray(data["outside"], dtype=np.int64)
        except InvalidParameter as exc:
            raise BadInput(f"class histograms are invalid: {exc}") from exc
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise BadInput(f"class histograms are malformed: {exc}") from exc
        if cnt.shape != out._counts.shape or outside.shape != out._outside.shape:
            raise BadInput(
                f"class histograms must be {out._counts.shape} counts and "
                f"{out._outside.shape} outside counts, got {cnt.shape} and {outside.shape}"
            )
        if np.any(cnt < 0) or np.any(outside < 0):
            raise BadInput("class histograms hold negative counts")
        out._counts = cnt
        out._outside = outside
        return out
