"""Fitting the fused classifier: a small network on intensity + geometry features, to ONNX.

Model choice, measured on the RELLIS OS1-64 scan (the earlier protocol of interleaved sectors,
``app.fitting.profile_fit.INTERLEAVED``, with the position features of that time,
1.5° guard band, paper protocol, same features and smoothing): gradient-boosted trees
(scikit-learn ``HistGradientBoostingClassifier``, 150 iterations x 5 classes, 31 leaves,
balanced classes) validate at 68.3 mIoU, this network at 70.9 (seeds 0-2: 70.2-71.8). The trees
would also be far too slow: onnxruntime's tree ensemble needs ~25 ns per tree and row, i.e.
~75 ms for the ~20,000 rows of a scan, against a 10 ms budget for the whole fused stage; the
network takes ~1.6 ms. (skl2onnx 1.20 cannot convert scikit-learn 1.9's histogram boosting
anyway: it writes booleans into an integer attribute.) With a 1° guard, inside the reach of
the feature windows, both scored higher (trees 77, network 74, on 1024-column cells): neighbour
leakage, mostly on the scan's single person.

The estimator wraps scikit-learn's ``MLPClassifier`` (Adam, ReLU, L2) with standardised inputs
and class weights ``(balanced weight) ** class_weight_power``; :meth:`FusedMLPClassifier.to_onnx`
writes the graph ``features -> Gemm (standardisation folded in) -> Relu -> ... -> Gemm ->
logits`` with its manifest (the contract of :mod:`app.pipeline.fused`). The graph ends at the
logits: a Softmax node measured 0.8 of the 2.0 ms a 20,000-row scan costs, and the smoothing
sums log-probabilities (softmax is applied in numpy where probabilities are wanted).
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter, NotFitted
from app.fitting.alpha_train import ONNX_IR_VERSION, ONNX_OPSET
from app.fitting.reservoir import RowSample, row_keys
from app.pipeline.features import (
    DEFAULT_FEATURES,
    FeatureParams,
    PointFeatures,
    check_feature_names,
)
from app.pipeline.fused import (
    FUSED_FORMAT,
    FUSED_INPUT_NAME,
    FUSED_OUTPUT_NAME,
    OTHER_ID,
    SmoothingParams,
)
from app.profiles import PAPER_CLASSES
from app.reports.ontology import class_name

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


#: Most networks one fused model averages.
MAX_MEMBERS = 8


@dataclass(frozen=True)
class FusedConfig:
    """Everything that defines a fused model fit (recorded in its manifest and report).

    hidden .. seed: network and training (see :class:`FusedMLPClassifier`).
    max_rows_per_class: at most this many training rows per class (a seeded bottom-k sample,
        :mod:`app.fitting.reservoir`; bounds the fit time and memory whatever the number of
        scans and, with the class weights, evens out the classes).
    classes: ``"labelled"`` learns every labelled class (RELLIS-3D ids) with at least
        ``min_class_rows`` training rows, so that e.g. concrete is concrete and not grass;
        ``"paper"`` only the five paper classes (every return is then forced into one).
    min_class_rows: classes with fewer training rows are not learned (their rows dropped).
    features, params: the feature columns and their parameters. smoothing: applied after the
        model when serving.
    coarse_copies: also train on each scan as a sensor with k times coarser angular
        sampling sees it, for every factor k here (every k-th beam, k times wider cells: its
        objects as at k times their range; :mod:`app.fitting.augment`). Copies are training
        data; their held-out parts are scored only in the ``coarser_sampling`` protocol.
    members: networks trained on the same rows with seeds ``seed``, ``seed + 1``, ...; the
        model is their average (see :class:`FusedMLPClassifier`). The shipped profiles use 3
        (``app.fitting.profile_fit.STORE_MEMBERS``, where the measurement is); the default
        here stays 1, the cheapest fit, for quick experiments and the tests.
    """

    hidden: tuple[int, ...] = (32,)
    epochs: int = 60
    batch_size: int = 256
    learning_rate: float = 3e-3
    l2: float = 1e-4
    class_weight_power: float = 0.5
    max_rows_per_class: int = 12000
    classes: str = "labelled"
    min_class_rows: int = 400
    features: tuple[str, ...] = DEFAULT_FEATURES
    params: FeatureParams = field(default_factory=FeatureParams)
    smoothing: SmoothingParams = field(default_factory=SmoothingParams)
    coarse_copies: tuple[int, ...] = (2,)
    seed: int = 0
    members: int = 1

    def __post_init__(self) -> None:
        check_feature_names(self.features)
        if not 1 <= int(self.members) <= MAX_MEMBERS:
            raise InvalidParameter(f"members must be 1..{MAX_MEMBERS}, got {self.members}")
        if any(not 2 <= int(k) <= 8 for k in self.coarse_copies) or (
                list(self.coarse_copies) != sorted(set(self.coarse_copies))):
            raise InvalidParameter(
                f"coarse_copies must be increasing factors in 2..8, got {list(self.coarse_copies)}")
        if self.max_rows_per_class < 10:
            raise InvalidParameter("max_rows_per_class must be at least 10")
        if self.classes not in ("labelled", "paper"):
            raise InvalidParameter(f"classes must be 'labelled' or 'paper', got {self.classes!r}")
        if self.min_class_rows < 1:
            raise InvalidParameter("min_class_rows must be at least 1")

    def estimator(self) -> FusedMLPClassifier:
        return FusedMLPClassifier(
            hidden=self.hidden, epochs=self.epochs, batch_size=self.batch_size,
            learning_rate=self.learning_rate, l2=self.l2,
            class_weight_power=self.class_weight_power, seed=self.seed, members=self.members,
        )

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["features"] = list(self.features)
        d["coarse_copies"] = list(self.coarse_copies)
        if self.members == 1:
            del d["members"]  # one network: as every model of before the option records it
        return d


def _side_by_side(
    coefs: Sequence[Sequence[F64]], intercepts: Sequence[Sequence[F64]]
) -> tuple[list[F64], list[F64]]:
    """One ReLU network computing the mean output of several of the same shape (per member
    ``coefs``/``intercepts`` as scikit-learn holds them: (in, out) matrices and (out,)
    biases): first layers side by side, inner layers block-diagonal, last layers stacked and
    averaged. One member is returned as it is."""
    n = len(coefs)
    if n == 1:
        return list(coefs[0]), list(intercepts[0])
    depth = len(coefs[0])
    out_w: list[F64] = []
    out_b: list[F64] = []
    for i in range(depth):
        ws = [c[i] for c in coefs]
        bs = [b[i] for b in intercepts]
        if i == depth - 1:
            w = np.vstack(ws) / n
            b = np.mean(bs, axis=0)
        elif i == 0:
            w, b = np.hstack(ws), np.concatenate(bs)
        else:
            rows, cols = ws[0].shape
            w = np.zeros((rows * n, cols * n))
            for k, wk in enumerate(ws):
                w[k * rows:(k + 1) * rows, k * cols:(k + 1) * cols] = wk
            b = np.concatenate(bs)
        out_w.append(w)
        out_b.append(b)
    return out_w, out_b


class FusedMLPClassifier:
    """Standardised inputs -> fully connected ReLU layers -> softmax over the classes.

    Hyper-parameters: ``hidden`` layer widths, ``epochs`` of Adam with mini-batches of
    ``batch_size`` and step ``learning_rate``, L2 penalty ``l2``, class weights
    ``(n / (K n_c)) ** class_weight_power`` (1: balanced, 0: none), ``seed``, ``members``.

    ``members`` networks are trained on the same standardised rows with seeds ``seed``,
    ``seed + 1``, ...; the model's logits are the mean of theirs (so its probabilities are the
    normalised geometric mean of theirs). That mean is itself one ReLU network, the members
    side by side: first layers concatenated, inner layers block-diagonal, last layers stacked
    and divided by ``members`` — what ``coefs_`` holds and the ONNX graph computes (hidden
    widths ``members`` times ``hidden``). Why (measured, RELLIS OS1-64, held-out 45° blocks,
    paper protocol, the OS1 model fitted on the scan's blocks; single networks of seeds 0 / 1 /
    2 against their 3-member average): blocks 38.26 / 38.18 / 37.82 against 38.20, 2x coarser
    sampling 36.52 / 37.22 / 36.41 against 37.31, the VLP-32C scan (another sensor) 26.32 /
    24.03 / 28.95 against 28.78: one network's transfer depends on its seed by 5 points, the
    average's is at the top of that range (``app.fitting.profile_fit.STORE_MEMBERS`` for the
    whole store).

    Learned attributes: ``classes_`` (K,) int64 label ids, ``class_counts_`` (K,) int64
    training rows per class, ``mean_``/``scale_`` (F,) float64 standardisation,
    ``coefs_``/``intercepts_`` per layer of the averaged network (float32),
    ``n_features_in_``, ``loss_curve_`` (the members' mean training loss per epoch).
    """

    def __init__(
        self,
        hidden: tuple[int, ...] = (32,),
        epochs: int = 60,
        batch_size: int = 256,
        learning_rate: float = 3e-3,
        l2: float = 1e-4,
        class_weight_power: float = 0.5,
        seed: int = 0,
        members: int = 1,
    ) -> None:
        self.hidden = hidden
        self.epochs = epochs
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.l2 = l2
        self.class_weight_power = class_weight_power
        self.seed = seed
        self.members = members

    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters (as scikit-learn's ``get_params``)."""
        return {
            "hidden": tuple(int(h) for h in self.hidden), "epochs": self.epochs,
            "batch_size": self.batch_size, "learning_rate": self.learning_rate, "l2": self.l2,
            "class_weight_power": self.class_weight_power, "seed": self.seed,
            "members": self.members,
        }

    def _validate_params(self) -> None:
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise InvalidParameter(f"hidden must be positive layer widths, got {self.hidden}")
        if int(self.epochs) < 1 or int(self.batch_size) < 1:
            raise InvalidParameter("epochs and batch_size must be >= 1")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise InvalidParameter(f"learning_rate must be > 0, got {self.learning_rate}")
        if not (np.isfinite(self.l2) and self.l2 >= 0):
            raise InvalidParameter(f"l2 must be >= 0, got {self.l2}")
        if not (0 <= self.class_weight_power <= 1):
            raise InvalidParameter("class_weight_power must be in [0, 1]")
        if not 1 <= int(self.members) <= MAX_MEMBERS:
            raise InvalidParameter(f"members must be 1..{MAX_MEMBERS}, got {self.members}")

    @staticmethod
    def _check_x(X: npt.ArrayLike, n_features: int | None = None) -> F64:
        x = np.asarray(X, dtype=np.float64)
        if x.ndim != 2 or (n_features is not None and x.shape[1] != n_features):
            want = f"(M, {n_features})" if n_features is not None else "(M, F)"
            raise BadInput(f"X must have shape {want}, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise BadInput("X holds non-finite feature values")
        return x

    def fit(self, X: npt.ArrayLike, y: npt.ArrayLike) -> FusedMLPClassifier:
        """Train on feature rows ``X`` (M, F) and label ids ``y`` (M,) (at least 2 classes)."""
        from sklearn.neural_network import MLPClassifier  # fitting-only dependency

        self._validate_params()
        x = self._check_x(X)
        labels = np.asarray(y)
        if labels.shape != (x.shape[0],) or not np.issubdtype(labels.dtype, np.integer):
            raise BadInput(f"y must be (M,) integer label ids for the {x.shape[0]} rows")
        classes, counts = np.unique(labels, return_counts=True)
        if classes.size < 2:
            raise InvalidParameter(
                f"the fused model needs labelled points of at least 2 classes, got "
                f"{[int(c) for c in classes]}"
            )
        mean = x.mean(axis=0)
        scale = x.std(axis=0)
        scale = np.where(scale > 1e-6, scale, 1.0)
        w_class = (counts.sum() / (classes.size * counts)) ** float(self.class_weight_power)
        weights = w_class[np.searchsorted(classes, labels)]
        nets = []
        for k in range(int(self.members)):
            net = MLPClassifier(
                hidden_layer_sizes=tuple(int(h) for h in self.hidden), activation="relu",
                alpha=float(self.l2), batch_size=int(self.batch_size),
                learning_rate_init=float(self.learning_rate), max_iter=int(self.epochs),
                shuffle=True, random_state=int(self.seed) + k, tol=0.0,
                n_iter_no_change=10**9,
            )
            with warnings.catch_warnings():
                # max_iter is the epoch budget: reaching it is the plan, not a convergence
                # issue.
                warnings.simplefilter("ignore")
                net.fit((x - mean) / scale, labels, sample_weight=weights)
            nets.append(net)
        self.classes_ = classes.astype(np.int64)
        self.class_counts_ = counts.astype(np.int64)
        self.mean_ = mean
        self.scale_ = scale
        coefs, intercepts = _side_by_side(
            [[np.asarray(c, dtype=np.float64) for c in n.coefs_] for n in nets],
            [[np.asarray(b, dtype=np.float64) for b in n.intercepts_] for n in nets])
        self.coefs_ = [c.astype(np.float32) for c in coefs]
        self.intercepts_ = [b.astype(np.float32) for b in intercepts]
        self.n_features_in_ = int(x.shape[1])
        self.loss_curve_ = [float(v) for v in
                            np.mean([n.loss_curve_ for n in nets], axis=0)]
        return self

    def _require_fitted(self) -> None:
        if getattr(self, "coefs_", None) is None:
            raise NotFitted("the fused classifier is not fitted yet; call fit first")

    def predict_proba(self, X: npt.ArrayLike) -> F32:
        """(M, K) float32 class probabilities (columns in ``classes_`` order): the softmax of
        :meth:`predict_logits` (one network: scikit-learn's own probabilities)."""
        z = self.predict_logits(X).astype(np.float64)
        z -= z.max(axis=1, keepdims=True)
        p = np.exp(z)
        return (p / p.sum(axis=1, keepdims=True)).astype(np.float32)

    def predict_logits(self, X: npt.ArrayLike) -> F32:
        """(M, K) float32 logits, exactly what the ONNX export computes (softmax of them is
        :meth:`predict_proba`; binary models: [0, z])."""
        self._require_fitted()
        x = self._check_x(X, self.n_features_in_)
        h = x
        layers = self._folded_layers()
        for i, (w, b) in enumerate(layers):
            h = h @ w.astype(np.float64) + b.astype(np.float64)
            if i < len(layers) - 1:
                h = np.maximum(h, 0.0)
        return h.astype(np.float32)

    def predict(self, X: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """(M,) label ids of the most probable class."""
        return self.classes_[np.argmax(self.predict_proba(X), axis=1)]

    def _folded_layers(self) -> list[tuple[F32, F32]]:
        """Layers with the standardisation folded into the first: W1' = W1 / s,
        b1' = b1 - (m / s) W1; binary models get a zero logit column (softmax([0, z]) equals
        scikit-learn's logistic output [1 - σ(z), σ(z)])."""
        self._require_fitted()
        layers = [(w.astype(np.float64), b.astype(np.float64))
                  for w, b in zip(self.coefs_, self.intercepts_, strict=True)]
        w1, b1 = layers[0]
        w1f = w1 / self.scale_[:, None]
        b1f = b1 - (self.mean_ / self.scale_) @ w1
        layers[0] = (w1f, b1f)
        if self.classes_.size == 2:
            w, b = layers[-1]
            layers[-1] = (np.concatenate([np.zeros_like(w), w], axis=1),
                          np.concatenate([np.zeros_like(b), b]))
        return [(w.astype(np.float32), b.astype(np.float32)) for w, b in layers]

    def weights_sha256(self) -> str:
        """SHA-256 of the exported float32 weights — the model's identity."""
        h = hashlib.sha256()
        for w, b in self._folded_layers():
            h.update(np.ascontiguousarray(w, dtype="<f4").tobytes())
            h.update(np.ascontiguousarray(b, dtype="<f4").tobytes())
        return h.hexdigest()

    def to_onnx(self, manifest: dict[str, Any]) -> bytes:
        """Serialised ONNX model (opset :data:`ONNX_OPSET`, IR :data:`ONNX_IR_VERSION`), the
        manifest stored as JSON under ``metadata_props["manifest"]``; checked by onnx.checker.

        ``manifest`` must be a :func:`fused_manifest` (features, class ids, smoothing...).
        """
        import onnx  # fitting-only dependency: never imported by the serving path
        from onnx import TensorProto, helper, numpy_helper

        layers = self._folded_layers()
        n_in = self.n_features_in_
        n_out = int(layers[-1][0].shape[1])
        try:
            text = json.dumps(manifest, allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise InvalidParameter(
                f"the fused model manifest is not JSON-serialisable: {exc}"
            ) from exc
        nodes, inits = [], []
        h = FUSED_INPUT_NAME
        last = len(layers) - 1
        for i, (w, b) in enumerate(layers):
            inits.append(numpy_helper.from_array(np.ascontiguousarray(w), name=f"W{i}"))
            inits.append(numpy_helper.from_array(np.ascontiguousarray(b), name=f"b{i}"))
            z = FUSED_OUTPUT_NAME if i == last else f"z{i}"
            nodes.append(helper.make_node("Gemm", [h, f"W{i}", f"b{i}"], [z]))
            h = z
            if i < last:
                nodes.append(helper.make_node("Relu", [h], [f"h{i}"]))
                h = f"h{i}"
        graph = helper.make_graph(
            nodes, "lidarseg_fused_mlp",
            [helper.make_tensor_value_info(FUSED_INPUT_NAME, TensorProto.FLOAT, ["N", n_in])],
            [helper.make_tensor_value_info(FUSED_OUTPUT_NAME, TensorProto.FLOAT, ["N", n_out])],
            initializer=inits,
        )
        model = helper.make_model(
            graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)], producer_name="lidarseg",
            doc_string="Fused intensity + geometry classifier; see the manifest.",
        )
        model.ir_version = ONNX_IR_VERSION
        helper.set_model_props(model, {"manifest": text})
        onnx.checker.check_model(model, full_check=True)
        return bytes(model.SerializeToString())


def training_rows(
    feats: PointFeatures, labels: npt.ArrayLike, mask: npt.ArrayLike, cfg: FusedConfig
) -> tuple[F32, npt.NDArray[np.int64]]:
    """Training rows of one scan: the feature rows of its labelled points inside ``mask``.

    Args:
        feats: the scan's features. labels: (N,) semantic ids. mask: (N,) bool, the points
            that may be used (a fold's training sectors).
        cfg: ``classes="labelled"`` takes every labelled point (id != 0), ``"paper"`` only the
            points of the five classes.
    Returns:
        (X (R, F) float32, y (R,) int64 label ids).
    """
    m = np.asarray(mask, dtype=bool)
    n = feats.valid.shape[0]
    if m.shape != (n,):
        raise BadInput(f"labels and mask must have one entry per point ({n})")
    known, lp = labelled_rows(feats, labels, cfg)
    keep = m[feats.points] & known
    return feats.matrix[keep], lp[keep]


def labelled_rows(
    feats: PointFeatures, labels: npt.ArrayLike, cfg: FusedConfig
) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.int64]]:
    """((M,) bool: the feature rows that are training rows, (M,) int64: every row's label id)
    of one scan: rows of labelled points (``classes="labelled"``) or of the five classes."""
    lab = np.asarray(labels)
    n = feats.valid.shape[0]
    if lab.shape != (n,):
        raise BadInput(f"labels and mask must have one entry per point ({n})")
    lp = lab[feats.points].astype(np.int64)
    if cfg.classes == "paper":
        return np.isin(lp, np.asarray(list(PAPER_CLASSES.values()), dtype=np.int64)), lp
    return lp != OTHER_ID, lp


def fit_fused(
    rows: Sequence[tuple[F32, npt.NDArray[np.int64]]], cfg: FusedConfig
) -> FusedMLPClassifier:
    """Fit the fused network on the training rows of several scans (see
    :func:`training_rows`): classes with fewer than ``cfg.min_class_rows`` rows are not
    learned, the others get at most ``cfg.max_rows_per_class`` rows (the seeded bottom-k
    sample of :mod:`app.fitting.reservoir`, as a streaming fit takes them)."""
    if not rows:
        raise InvalidParameter("no labelled scans to fit the fused model on")
    sample = RowSample.empty(cfg.max_rows_per_class, 1, len(cfg.features))
    sample.merge(*(RowSample.of_rows(cfg.max_rows_per_class, 1, x, y,
                                     row_keys("rows", cfg.seed, i, len(y)),
                                     np.ones(len(y), dtype=np.uint32))
                   for i, (x, y) in enumerate(rows)))
    x, y = sample.subset(0)
    return fit_fused_sample(x, y, sample.seen_counts(0), cfg)


def fit_fused_sample(
    x: F32, y: npt.NDArray[np.int64], seen: dict[int, int], cfg: FusedConfig
) -> FusedMLPClassifier:
    """Fit the fused network on a sample of rows: (R, F) float32 ``x``, (R,) int64 class ids
    ``y`` (at most ``cfg.max_rows_per_class`` per class) and ``seen``, the rows of each class
    before the cap; classes seen fewer than ``cfg.min_class_rows`` times are not learned."""
    if not seen or sum(seen.values()) == 0:
        raise InvalidParameter(
            "none of the uploaded points carries a label (all are 0 / void); upload labelled "
            "scans"
        )
    learned = [c for c, n in sorted(seen.items()) if n >= cfg.min_class_rows]
    if len(learned) < 2:
        raise InvalidParameter(
            f"the fused model needs at least 2 classes with {cfg.min_class_rows} or more "
            f"labelled points; the uploads have {dict(sorted(seen.items()))}"
        )
    keep = np.isin(y, np.asarray(learned, dtype=np.int64))
    return cfg.estimator().fit(x[keep], y[keep])


def fused_manifest(
    model: FusedMLPClassifier,
    cfg: FusedConfig,
    *,
    training_data: Sequence[str],
    metrics: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The manifest of a fitted model (the contract :class:`app.pipeline.fused.FusedModel`
    checks, plus provenance)."""
    model._require_fitted()
    class_ids = [int(c) for c in model.classes_]
    return {
        "format": FUSED_FORMAT,
        "format_version": 1,
        "input": {"name": FUSED_INPUT_NAME, "dtype": "float32",
                  "shape": ["N", len(cfg.features)]},
        "output": {"name": FUSED_OUTPUT_NAME, "dtype": "float32",
                   "shape": ["N", len(class_ids)], "columns": "class_ids",
                   "meaning": "logits: class probabilities are their softmax"},
        "features": {
            "names": list(cfg.features),
            "params": cfg.params.to_dict(),
            "definitions": "app.pipeline.features (FEATURE_NAMES); intensity in reference "
            "sensor raw counts (Velodyne after Q(r)), lengths in metres",
        },
        "class_ids": class_ids,
        "class_names": [class_name(c) for c in class_ids],
        "smoothing": cfg.smoothing.to_dict(),
        "architecture": {
            "type": "mlp",
            "layers": [len(cfg.features), *(int(h) * cfg.members for h in cfg.hidden),
                       len(class_ids)],
            "activation": "relu", "output": "logits (softmax gives the probabilities)",
            "standardisation": "folded into the first layer",
            **({"members": cfg.members,
                "members_combined": "the mean of the members' logits, as one network (the "
                                    "members side by side)"} if cfg.members > 1 else {}),
        },
        "training": cfg.to_dict(),
        "training_data": list(training_data),
        "metrics": dict(metrics or {}),
        "weights_sha256": model.weights_sha256(),
    }
