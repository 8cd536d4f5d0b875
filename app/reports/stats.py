"""Compact plot data of a fit, recorded in ``report.json`` so that a served version can draw its
calibration plots without the labelled scans it was fitted from.

:func:`collect_plot_data` is called by the fit (``app.fitting.profile_fit``) with the very
statistics it fits from: per-class raw intensity against range, the range-binned maxima of
paper eq. 6, the per-class histograms of calibrated intensity ρ̂, α ground truth against the α
model. Everything is bounded whatever the number of scans: scatter points are a uniform random
sample (at most ``max_points`` in all, drawn with mergeable random keys, so many scans stream
through in bounded memory), maxima and histograms are mergeable binned statistics.

:func:`plot_data_for_version` recomputes the same data from a published version's files and
the labelled scans it was fitted from (the CLI's ``fit ... --report`` uses it for versions
whose ``report.json`` predates recorded plot data).

Layout of the returned dict (JSON-safe, rounded; a few hundred kB at most)::

    {"format": 1, "classes": {"grass": 3, ...},
     "intensity_vs_range": {"units": str, "alpha_window_m": [lo, hi], "bin_width_m": w,
        "classes": {name: {"id", "points", "range_m": [...], "intensity": [...]}},
        "envelope": {name: {"range_m": [...], "max": [...]}}},
     "calibrated": {"units": "counts*m^2", "edges": [...],
        "classes": {name: {"id", "points", "counts": [...]}}},
     "alpha": {"points", "gt": [...], "model": [...], "geometric": [...],
        "mae_model_rad", "mae_geometric_rad", "window_m": [lo, hi], "bin_width_m": w},
     "confusion": {model: {"class_ids": [...], "names": [...], "matrix": [[...]]}}}   # optional
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter
from app.fitting.alpha_train import alpha_ground_truth
from app.fitting.stats import ClassHistograms, RangeBinnedMax, log_edges
from app.formats import semantic_ids
from app.pipeline.alpha import AlphaPredictor, GeometricAlpha
from app.pipeline.segmenter import ScanFeatures, Segmenter
from app.profiles import PAPER_CLASSES
from app.scan import Scan

#: Version of the plot-data layout (bumped if it ever changes incompatibly).
PLOT_DATA_FORMAT = 1
#: Default total number of scatter points per plot (all classes together).
MAX_POINTS = 3000
#: ρ̂ histogram bins: the mode fitter's own (``ModeTableFitter`` defaults: 256 log bins on
#: 1e2..1e7 counts·m²), trimmed to the occupied range when stored.
RHO_LO, RHO_HI, RHO_BINS = 1e2, 1e7, 256
#: Bins of eq. 6 with fewer points are not used for α ground truth (``alpha_ground_truth``).
MIN_POINTS_PER_BIN = 5


class LabelledFeatures(Protocol):
    """What the fit holds per scan (``app.fitting.profile_fit.LabelledScan`` has it)."""

    @property
    def labels(self) -> npt.NDArray[np.uint32]: ...

    @property
    def features(self) -> ScanFeatures: ...


@dataclass
class _Labelled:
    labels: npt.NDArray[np.uint32]
    features: ScanFeatures


class _Reservoir:
    """Uniform random sample without replacement of at most ``k`` rows, mergeable.

    Every row gets a uniform random key; the sample is the ``k`` rows with the smallest keys,
    which is uniform over everything ever added, whatever the batches were.
    """

    def __init__(self, k: int, columns: int, gen: np.random.Generator) -> None:
        self.k = int(k)
        self.gen = gen
        self.keys: npt.NDArray[np.float64] = np.empty(0)
        self.rows: npt.NDArray[np.float64] = np.empty((0, columns))
        self.seen = 0

    def add(self, rows: npt.NDArray[np.floating]) -> None:
        """Add (M, columns) rows."""
        m = rows.shape[0]
        if m == 0:
            return
        self.seen += m
        keys = np.concatenate([self.keys, self.gen.random(m)])
        allrows = np.concatenate([self.rows, rows.astype(np.float64)])
        if keys.size > self.k:
            keep = np.argpartition(keys, self.k - 1)[: self.k]
            keys, allrows = keys[keep], allrows[keep]
        self.keys, self.rows = keys, allrows

    def sample(self) -> npt.NDArray[np.float64]:
        """(<= k, columns) rows in key order (a random order, reproducible with the seed)."""
        order = np.argsort(self.keys, kind="stable")
        return self.rows[order]


def _rounded(a: npt.ArrayLike, digits: int) -> list[float]:
    """Values rounded to ``digits`` decimals (vectorised) as a JSON list."""
    out: list[float] = np.round(np.asarray(a, dtype=np.float64), digits).tolist()
    return out


def _significant(a: npt.ArrayLike, digits: int = 4) -> list[float]:
    """Values rounded to ``digits`` significant digits (vectorised) as a JSON list."""
    x = np.asarray(a, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        mag = np.where(x != 0, np.floor(np.log10(np.abs(x))), 0.0)
    scale = 10.0 ** (digits - 1 - mag)
    out: list[float] = (np.round(x * scale) / scale).tolist()
    return out


def _confusion_entry(matrix: npt.ArrayLike, classes: Mapping[str, int]) -> dict[str, Any]:
    m = np.asarray(matrix, dtype=np.int64)
    k = len(classes)
    if m.shape != (k, k + 1):
        raise InvalidParameter(
            f"a confusion matrix over {k} classes must be ({k}, {k + 1}) (last column: any "
            f"other prediction), got {m.shape}"
        )
    return {"class_ids": list(classes.values()), "names": list(classes), "matrix": m.tolist()}


def collect_plot_data(
    data: Iterable[LabelledFeatures],
    rhos: Iterable[npt.NDArray[np.floating]] | None = None,
    *,
    alpha_model: AlphaPredictor | None = None,
    intensity_units: str = "raw counts of the reference sensor",
    classes: Mapping[str, int] = PAPER_CLASSES,
    alpha_bin_width_m: float = 0.5,
    alpha_min_range_m: float = 6.0,
    alpha_max_range_m: float = 60.0,
    max_points: int = MAX_POINTS,
    confusion: Mapping[str, npt.ArrayLike] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Plot data of a fit (layout in the module docstring), streaming over ``data`` once.

    Args:
        data: per scan, ``labels`` (N,) uint32 semantic ids and ``features``
            (:class:`ScanFeatures`: ``intensity`` (N,) f32 in reference raw counts, ``rng`` (N,)
            f32 m, ``valid``/``selected`` (N,) bool, ``normals``/``beams`` (N, 3) f32 unit,
            ``alpha``/``reflectivity`` (N,) f32, NaN outside ``selected``).
        rhos: per scan, (N,) ρ̂ in counts·m² the mode table was fitted from (NaN where not
            computed); None: ``features.reflectivity``.
        alpha_model: the fitted α model (``predict(normals, beams)`` -> rad); None:
            ``features.alpha`` is the model's α (features computed by the version itself).
        intensity_units: axis label of the raw intensity.
        classes: ``{name: id}`` of the fitted classes.
        alpha_bin_width_m, alpha_min_range_m, alpha_max_range_m: eq. 6 settings of the fit.
        max_points: scatter points per plot, all classes together (>= number of classes).
        confusion: optional ``{model name: (K, K+1) int confusion}`` of the validation, rows
            and columns in ``classes`` order, last column = any other prediction.
        seed: seed of the subsampling.
    Returns:
        JSON-safe dict.
    """
    names = list(classes)
    ids = [int(classes[n]) for n in names]
    k = len(ids)
    if k == 0:
        raise InvalidParameter("plot data needs at least one class")
    if max_points < k:
        raise InvalidParameter(f"max_points must be at least the number of classes ({k})")
    gen = np.random.default_rng(seed)
    per_class = max_points // k
    scatter = {c: _Reservoir(per_class, 2, gen) for c in ids}
    alpha_res = _Reservoir(max_points, 3, gen)
    envelope = RangeBinnedMax(alpha_bin_width_m, alpha_max_range_m, ids)
    hist = ClassHistograms(log_edges(RHO_LO, RHO_HI, RHO_BINS), ids)
    ae_model = ae_geo = 0.0
    n_alpha = 0
    geometric = GeometricAlpha()
    rho_iter: Iterator[Any] = iter(rhos) if rhos is not None else iter(())

    for d in data:
        f = d.features
        lab = np.asarray(d.labels)
        rho = next(rho_iter, None) if rhos is not None else f.reflectivity
        if rho is None:
            raise InvalidParameter("give one ρ̂ array per scan (rhos is shorter than data)")
        rho = np.asarray(rho)
        if lab.shape != f.rng.shape or rho.shape != f.rng.shape:
            raise InvalidParameter("labels, ρ̂ and features of a scan must have one entry per point")
        with np.errstate(invalid="ignore"):
            usable = f.valid & np.isfinite(f.intensity) & (f.intensity >= 0)
        for cid in ids:
            m = usable & (lab == cid)
            scatter[cid].add(np.stack([f.rng[m], f.intensity[m]], axis=1))
        with np.errstate(invalid="ignore"):
            win = usable & (f.rng > alpha_min_range_m) & (f.rng < alpha_max_range_m)
        envelope.update(f.intensity[win], f.rng[win], lab[win])
        hist.update(rho[f.selected], lab[f.selected])

        # α ground truth exactly as the fit computes it (eq. 6, per scan, selected points).
        gt, ok = alpha_ground_truth(
            np.where(f.selected, f.intensity, np.nan), f.rng, np.where(f.selected, lab, 0),
            ids, bin_width_m=alpha_bin_width_m, min_range_m=alpha_min_range_m,
            max_range_m=alpha_max_range_m, min_points_per_bin=MIN_POINTS_PER_BIN,
        )
        idx = np.flatnonzero(ok & f.selected)
        if idx.size:
            model = (alpha_model.predict(f.normals[idx], f.beams[idx]) if alpha_model is not None
                     else f.alpha[idx])
            geo = geometric.predict(f.normals[idx], f.beams[idx])
            g = gt[idx].astype(np.float64)
            ae_model += float(np.nansum(np.abs(model - g)))
            ae_geo += float(np.nansum(np.abs(geo - g)))
            n_alpha += int(idx.size)
            alpha_res.add(np.stack([g, model, geo], axis=1))

    ivr_classes: dict[str, Any] = {}
    env: dict[str, Any] = {}
    cal: dict[str, Any] = {}
    centers = envelope.centers
    occupied = np.zeros(hist.n_bins, dtype=bool)
    for cid in ids:
        occupied |= hist.counts(cid) > 0
    nz = np.flatnonzero(occupied)
    lo_b, hi_b = (int(nz[0]), int(nz[-1]) + 1) if nz.size else (0, 0)
    for name, cid in zip(names, ids, strict=True):
        s = scatter[cid].sample()
        ivr_classes[name] = {
            "id": cid,
            "points": scatter[cid].seen,
            "range_m": _rounded(s[:, 0], 3),
            "intensity": _significant(s[:, 1], 4),
        }
        mx = envelope.maxima(cid)
        used = np.isfinite(mx) & (envelope.class_counts(cid) >= MIN_POINTS_PER_BIN)
        env[name] = {"range_m": _rounded(centers[used], 3), "max": _significant(mx[used], 4)}
        c = hist.counts(cid)
        cal[name] = {"id": cid, "points": int(c.sum()), "counts": c[lo_b:hi_b].tolist()}
    a = alpha_res.sample()
    out: dict[str, Any] = {
        "format": PLOT_DATA_FORMAT,
        "classes": dict(zip(names, ids, strict=True)),
        "intensity_vs_range": {
            "units": intensity_units,
            "alpha_window_m": [alpha_min_range_m, alpha_max_range_m],
            "bin_width_m": alpha_bin_width_m,
            "classes": ivr_classes,
            "envelope": env,
        },
        "calibrated": {
            "units": "counts*m^2",
            "edges": _significant(hist.edges[lo_b : hi_b + 1], 6) if nz.size else [],
            "classes": cal,
        },
        "alpha": {
            "points": n_alpha,
            "gt": _rounded(a[:, 0], 4),
            "model": _rounded(a[:, 1], 4),
            "geometric": _rounded(a[:, 2], 4),
            "mae_model_rad": round(ae_model / n_alpha, 4) if n_alpha else None,
            "mae_geometric_rad": round(ae_geo / n_alpha, 4) if n_alpha else None,
            "window_m": [alpha_min_range_m, alpha_max_range_m],
            "bin_width_m": alpha_bin_width_m,
        },
    }
    if confusion:
        out["confusion"] = {str(m): _confusion_entry(c, classes) for m, c in confusion.items()}
    return out


def _alpha_settings(seg: Segmenter) -> dict[str, float]:
    """eq. 6 settings of the version's α model, from its manifest (fit defaults otherwise)."""
    cfg: dict[str, Any] = {}
    manifest = getattr(seg.alpha_model, "manifest", None)
    if isinstance(manifest, dict):
        c = manifest.get("config")
        cfg = c if isinstance(c, dict) else {}
    out = {"alpha_bin_width_m": 0.5, "alpha_min_range_m": 6.0, "alpha_max_range_m": 60.0}
    for key, src in (("alpha_bin_width_m", "bin_width_m"), ("alpha_min_range_m", "min_range_m"),
                     ("alpha_max_range_m", "max_range_m")):
        v = cfg.get(src)
        if isinstance(v, int | float) and np.isfinite(v):
            out[key] = float(v)
    return out


def plot_data_for_version(
    files: Mapping[str, bytes],
    pairs: Sequence[tuple[Scan, npt.ArrayLike]],
    *,
    progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
    max_points: int = MAX_POINTS,
    seed: int = 0,
) -> dict[str, Any]:
    """Plot data of a published version, recomputed from the labelled scans it was fitted from.

    Features come from the version's own pipeline (its α model, and Q(r) for a Velodyne
    profile), so ρ̂ and α are what the version serves. One scan's features are in memory at
    a time.

    Args:
        files: the version's files (``ModelStore.verify``).
        pairs: (scan, labels (N,) uint32 label file values) per scan.
        progress: optional wrapper of the scan iterable (e.g. a tqdm bar).
    Raises:
        InvalidParameter when a label array does not have one entry per point.
    """
    seg = Segmenter.from_files(dict(files))

    def gen() -> Iterator[_Labelled]:
        items: Iterable[Any] = progress(pairs) if progress is not None else pairs
        for i, (scan, labels) in enumerate(items):
            lab = np.asarray(labels)
            if lab.shape != (len(scan),):
                raise InvalidParameter(
                    f"labels of scan {i + 1} have {lab.size} entries but the scan has "
                    f"{len(scan)} points; give the .label file that belongs to this scan"
                )
            yield _Labelled(semantic_ids(lab), seg.features(scan))

    units = (
        f"{seg.profile.intensity_units} x Q(r) (reference-sensor counts)"
        if seg.q is not None else seg.profile.intensity_units
    )
    a = _alpha_settings(seg)
    return collect_plot_data(
        gen(), None, alpha_model=None, intensity_units=units, max_points=max_points, seed=seed,
        alpha_bin_width_m=a["alpha_bin_width_m"], alpha_min_range_m=a["alpha_min_range_m"],
        alpha_max_range_m=a["alpha_max_range_m"],
    )
