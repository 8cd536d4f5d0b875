"""The fused classifier: intensity + geometry features -> ONNX model -> neighbourhood smoothing.

Serving needs onnxruntime only (no onnx, sklearn): the model is loaded from ``fused.onnx`` with
the session options of the α model (:func:`app.pipeline.alpha.open_session`).

Input contract of every fused model (its manifest, checked on load): one input ``features``
float32 ``[N, F]`` whose columns are the manifest's ``features.names`` (entries of
:data:`app.pipeline.features.FEATURE_NAMES`, computed with the manifest's
``features.params``), one output ``logits`` float32 ``[N, K]`` whose columns are the manifest's
``class_ids`` (RELLIS-3D ids; 0 stands for "none of the profile's classes" when the model was
trained with an *other* class); the class probabilities are their softmax.

Smoothing (:class:`SmoothingParams`): the logits (log-probabilities up to a per-point
constant) of every cell are summed over its depth-gated neighbourhood (the same windows the
features used; the centre counted ``centre_weight`` times), ``passes`` times, and each cell
takes the class with the largest sum: a product-of-experts vote. A single noisy label among
consistent neighbours is outvoted; a depth edge is never crossed. (On the RELLIS scan's spatial
folds summing log-probabilities, probabilities or one-hot votes validated within 1.3 mIoU of
each other; logits need no softmax, which cost 0.8 ms per scan inside the ONNX graph.)
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from app.errors import BadInput, InvalidParameter, ModelLoadError
from app.pipeline.alpha import open_session, read_model_file
from app.pipeline.features import (
    FeatureParams,
    Physics,
    PointFeatures,
    check_feature_names,
    compute_features,
)
from app.pipeline.kernels import features as kern
from app.pipeline.scratch import scratch
from app.scan import Grid

F32 = npt.NDArray[np.float32]
Labels = npt.NDArray[np.uint32]

FUSED_INPUT_NAME = "features"
FUSED_OUTPUT_NAME = "logits"
FUSED_FORMAT = "lidarseg.fused-classifier"
#: Label written for the "other" class (none of the profile's classes).
OTHER_ID = 0


@dataclass(frozen=True)
class SmoothingParams:
    """Neighbourhood smoothing of the predicted class scores (0 passes: none)."""

    passes: int = 1
    centre_weight: float = 2.0

    def __post_init__(self) -> None:
        if not (0 <= self.passes <= 5):
            raise InvalidParameter(f"smoothing passes must be 0..5, got {self.passes}")
        if not (0 <= self.centre_weight <= 100):
            raise InvalidParameter(
                f"smoothing centre_weight must be in [0, 100], got {self.centre_weight}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SmoothingParams:
        try:
            return cls(**d)
        except TypeError as exc:
            raise InvalidParameter(f"invalid smoothing parameters: {exc}") from exc


class ScoreModel(Protocol):
    """Anything mapping a feature matrix (M, F) float32 to class logits (M, K)."""

    def predict_logits(self, X: F32) -> F32: ...


def softmax(logits: F32) -> F32:
    """(M, K) probabilities from (M, K) logits (row-wise, numerically stable)."""
    z = np.asarray(logits, dtype=np.float32)
    e = np.exp(z - z.max(axis=1, keepdims=True))
    return (e / e.sum(axis=1, keepdims=True)).astype(np.float32)


class FusedModel:
    """A fused ONNX model served by onnxruntime, with its manifest.

    Build with :meth:`from_bytes` / :meth:`from_path`; ModelLoadError (with the reason) for
    corrupt files, graphs that break the contract (module docstring) or manifests whose
    features this pipeline cannot compute.
    """

    #: Rows per onnxruntime call (activations stay cache-resident).
    chunk_rows: int = 16384

    def __init__(self, session: ort.InferenceSession, manifest: dict[str, Any]) -> None:
        self._session = session
        self._manifest = manifest
        try:
            feats = manifest["features"]
            self.names = check_feature_names(feats["names"])
            self.params = FeatureParams.from_dict(dict(feats["params"]))
            self.class_ids: tuple[int, ...] = tuple(int(c) for c in manifest["class_ids"])
            self.smoothing = SmoothingParams.from_dict(dict(manifest.get("smoothing", {})))
        except (KeyError, TypeError, ValueError, InvalidParameter) as exc:
            raise ModelLoadError(f"fused model manifest is invalid: {exc}") from exc
        if not self.class_ids or len(set(self.class_ids)) != len(self.class_ids):
            raise ModelLoadError("fused model manifest needs distinct class_ids")
        _check_shapes(session, len(self.names), len(self.class_ids))

    @classmethod
    def from_path(cls, path: str | Path, threads: int = 1) -> FusedModel:
        return cls.from_bytes(read_model_file(path, "fused model"), threads=threads)

    @classmethod
    def from_bytes(cls, data: bytes, threads: int = 1) -> FusedModel:
        """Load a serialised ONNX fused model."""
        session = open_session(data, threads, "fused model")
        raw = session.get_modelmeta().custom_metadata_map.get("manifest")
        if raw is None:
            raise ModelLoadError("fused model has no 'manifest' metadata; refit it")
        try:
            manifest = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ModelLoadError(f"fused model manifest is not valid JSON: {exc.msg}") from exc
        if not isinstance(manifest, dict) or manifest.get("format") != FUSED_FORMAT:
            raise ModelLoadError(f"fused model manifest must be a {FUSED_FORMAT} object")
        return cls(session, manifest)

    @property
    def manifest(self) -> dict[str, Any]:
        """The model's manifest (features, classes, training data, metrics), a copy."""
        return json.loads(json.dumps(self._manifest))

    def predict_proba(self, X: F32) -> F32:
        """(M, K) float32 class probabilities (softmax of :meth:`predict_logits`)."""
        return softmax(self.predict_logits(X))

    def predict_logits(self, X: F32) -> F32:
        """Class logits.

        Args:
            X: (M, F) float32 feature rows (columns = ``names``).
        Returns:
            (M, K) float32 logits, columns in ``class_ids`` order.
        """
        x = np.asarray(X, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != len(self.names):
            raise BadInput(f"features must have shape (M, {len(self.names)}), got {x.shape}")
        out = np.empty((x.shape[0], len(self.class_ids)), dtype=np.float32)
        x = np.ascontiguousarray(x)
        for a in range(0, x.shape[0], self.chunk_rows):
            res = self._session.run(
                [FUSED_OUTPUT_NAME], {FUSED_INPUT_NAME: x[a : a + self.chunk_rows]}
            )
            out[a : a + self.chunk_rows] = res[0]
        return out

    def warmup(self, n_rows: int = 2048) -> None:
        """One inference so that the first scan does not pay allocation costs."""
        self.predict_logits(np.zeros((n_rows, len(self.names)), dtype=np.float32))


def _check_shapes(session: ort.InferenceSession, n_features: int, n_classes: int) -> None:
    inputs, outputs = session.get_inputs(), session.get_outputs()
    if len(inputs) != 1 or inputs[0].name != FUSED_INPUT_NAME:
        raise ModelLoadError(f"fused model must have exactly one input named {FUSED_INPUT_NAME!r}")
    if inputs[0].type != "tensor(float)" or len(inputs[0].shape) != 2 or (
        inputs[0].shape[1] != n_features
    ):
        raise ModelLoadError(
            f"fused model input must be float32 [N, {n_features}], it is {inputs[0].type} "
            f"{inputs[0].shape}"
        )
    out = [o for o in outputs if o.name == FUSED_OUTPUT_NAME]
    if not out or out[0].type != "tensor(float)" or len(out[0].shape) != 2 or (
        out[0].shape[1] != n_classes
    ):
        raise ModelLoadError(
            f"fused model needs an output {FUSED_OUTPUT_NAME!r} float32 [N, {n_classes}]"
        )


def smooth_labels(
    scores: F32, feats: PointFeatures, class_ids: tuple[int, ...], smoothing: SmoothingParams
) -> Labels:
    """Per-point labels from per-row class scores, after neighbourhood smoothing.

    Args:
        scores: (M, K) float32 logits or log-probabilities (any score invariant to a per-row
            shift), one row per row of ``feats.matrix``.
        feats: the scan's features (rows, neighbourhood, valid points).
        class_ids: K label ids of the probability columns.
        smoothing: passes and centre weight (0 passes: the most probable class of each row).
    Returns:
        (N,) uint32 labels: every valid point gets one of ``class_ids``; others 0.
    """
    nbh = feats.neighbourhood
    per_row = np.asarray(scores, dtype=np.float32).T
    if smoothing.passes == 0:
        return feats.labels_from_rows(best_class(per_row, class_ids))
    cw = smoothing.centre_weight
    with scratch() as ws:
        cells = feats.to_cells(per_row, out=ws.get("scores", (per_row.shape[0],
                                                              feats.row_of_cell.size)))
        # Every pass but the last over all cells; the last one only at the rows, fused with
        # the argmax (no (K, total) sums written).
        for i in range(smoothing.passes - 1):
            if i:
                nbh.fill_padding(cells)
            cells = nbh.window_sums(cells, centre_weight=cw)
        if smoothing.passes > 1:
            nbh.fill_padding(cells)
        row_labels = nbh.window_labels(cells, feats.rows,
                                       np.asarray(class_ids, dtype=np.uint32), cw)
    return feats.labels_from_rows(row_labels)


def best_class(scores: F32, class_ids: tuple[int, ...]) -> Labels:
    """(M,) uint32 id of the largest of the K rows of (K, M) float32 scores, per column (the
    first on ties, like ``np.argmax(axis=0)``)."""
    s = np.asarray(scores, dtype=np.float32)
    out = np.empty(s.shape[1], dtype=np.uint32)
    kern.argmax_labels(s, np.arange(s.shape[1], dtype=np.intp),
                       np.asarray(class_ids, dtype=np.uint32), out)
    return out


class FusedClassifier:
    """Features -> model -> smoothing for whole scans (the segmenter's "fused" stage).

    Args:
        model: the score model (usually a :class:`FusedModel`).
        names, params: the features the model reads (columns) and their parameters.
        class_ids: the label of each probability column.
        smoothing: the smoothing applied after the model.
    """

    def __init__(
        self, model: ScoreModel, names: tuple[str, ...], params: FeatureParams,
        class_ids: tuple[int, ...], smoothing: SmoothingParams = SmoothingParams(),
    ) -> None:
        self.model = model
        self.names = check_feature_names(names)
        self.params = params
        self.class_ids = tuple(int(c) for c in class_ids)
        self.smoothing = smoothing

    @classmethod
    def from_model(
        cls, model: FusedModel, smoothing: SmoothingParams | None = None
    ) -> FusedClassifier:
        """The classifier a loaded model's manifest describes (``smoothing`` overrides)."""
        return cls(model, model.names, model.params, model.class_ids,
                   model.smoothing if smoothing is None else smoothing)

    def features(self, xyz: F32, physics: Physics, grid: Grid | None) -> PointFeatures:
        """The scan's feature matrix (see :func:`app.pipeline.features.compute_features`)."""
        return compute_features(xyz, physics, grid, self.params, self.names)

    def predict(
        self, xyz: F32, physics: Physics, grid: Grid | None, *,
        min_confidence: float = 0.0, want_confidence: bool = False,
    ) -> tuple[Labels, F32 | None, dict[str, float]]:
        """Labels of a whole scan, and (when wanted) each point's confidence.

        Args:
            xyz: (N, 3) float32 metres. physics: the scan's ScanFeatures. grid: its layout
                if organised.
            min_confidence: points whose confidence is below this get label 0 (0: none).
            want_confidence: return the confidences (computed anyway when
                ``min_confidence`` > 0).
        Returns:
            ((N,) uint32 labels, every valid point labelled unless below ``min_confidence``;
            (N,) float32 confidence or None: the model's top class probability at the cell
            the point takes its label from (:func:`point_confidence`), NaN for points
            without a return; timing in ms of ``features``, ``fused_model``, ``smoothing``
            and ``confidence``).
        """
        t0 = time.perf_counter()
        feats = self.features(xyz, physics, grid)
        t1 = time.perf_counter()
        logits = (self.model.predict_logits(feats.matrix) if feats.matrix.shape[0]
                  else np.zeros((0, len(self.class_ids)), dtype=np.float32))
        t2 = time.perf_counter()
        labels = smooth_labels(logits, feats, self.class_ids, self.smoothing)
        t3 = time.perf_counter()
        timing = {
            "features": (t1 - t0) * 1e3,
            "fused_model": (t2 - t1) * 1e3,
            "smoothing": (t3 - t2) * 1e3,
        }
        confidence = None
        if want_confidence or min_confidence > 0:
            confidence = point_confidence(logits, feats)
            if min_confidence > 0:
                with np.errstate(invalid="ignore"):
                    labels[confidence < np.float32(min_confidence)] = 0
            timing["confidence"] = (time.perf_counter() - t3) * 1e3
        return labels, confidence, timing


def point_confidence(logits: F32, feats: PointFeatures) -> F32:
    """(N,) float32 confidence of every point: the top softmax probability of the model at the
    feature row the point takes its label from (its cell's, or for a secondary point across
    a depth edge the neighbouring cell's, exactly as :meth:`PointFeatures.labels_from_rows`
    routes labels); NaN for points without a row (no return).

    Args:
        logits: (M, K) float32 model logits, one row per row of ``feats.matrix``.
        feats: the scan's features.
    """
    m = logits.shape[0]
    top = np.empty(m + 1, dtype=np.float32)
    top[0] = np.nan
    if m:
        top[1:] = softmax(logits).max(axis=1)
    # Row numbers (1-based, 0 = none) travel the label routing, so a point's confidence comes
    # from the very row its label came from.
    src = feats.labels_from_rows(np.arange(1, m + 1, dtype=np.uint32))
    return top[src]
