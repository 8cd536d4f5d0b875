"""Training the α model: ground truth from intensities (paper eq. 6) and the α network.

Ground truth (:func:`alpha_ground_truth`): per class, points are binned by range; the brightest
return of each bin is taken as ``cos α = 1``, so ``α_gt = arccos(I / max_I(bin))``.

Network (:class:`AlphaNetRegressor`): a small fully connected network from the 6 numbers
``[nx, ny, nz, lx, ly, lz]`` (see :data:`app.pipeline.alpha.ALPHA_CONTRACT`) to α, trained
with the paper's L1 loss (MAE) and exported to ONNX for serving.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
from collections.abc import Iterable, Mapping
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter, NotFitted
from app.fitting.stats import RangeBinnedMax, class_id_tuple, class_index
from app.pipeline.alpha import ALPHA_CONTRACT, ALPHA_FEATURES, ALPHA_INPUT_NAME, ALPHA_OUTPUT_NAME

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

#: ONNX opset and IR version of exported models: opset 17 / IR 8 load in every onnxruntime
#: since 1.14 (pyproject allows >= 1.17; 1.32 is installed).
ONNX_OPSET = 17
ONNX_IR_VERSION = 8


# ---------------------------------------------------------------------------- ground truth
def alpha_ground_truth(
    intensity: npt.ArrayLike,
    rng: npt.ArrayLike,
    labels: npt.ArrayLike,
    classes: Mapping[str, int] | Iterable[int],
    bin_width_m: float = 0.5,
    min_range_m: float = 6.0,
    max_range_m: float = 60.0,
    min_points_per_bin: int = 5,
    *,
    range_compensate: bool = False,
    reference: RangeBinnedMax | None = None,
) -> tuple[F32, npt.NDArray[np.bool_]]:
    """Ground-truth angle of incidence from intensities, paper eq. 6.

    For every class and range bin ``[k w, (k+1) w)`` (absolute bins, ``w = bin_width_m``) the
    brightest return is taken as ``cos α = 1``; each point of that class in that bin gets
    ``α_gt = arccos(I / max_I(bin))``.

    Accuracy (what the method can and cannot give): if every bin holds a point seen head-on
    (α = 0) and the class has one reflectivity, ``I ∝ ρ cos α / R²`` gives
    ``cos α_gt = cos α · (R_max / R)²`` with ``R_max`` the range of the brightest point. So α
    is exact for points at the brightest point's range, and otherwise the cosine is off by at
    most the factor ``((r + w) / r)²`` across a bin at range r (e.g. 0.5 m bins at 6 m: up to
    17 %; at 30 m: 3.4 %). ``range_compensate=True`` (an extension, not the paper) compares
    ``I R²`` instead of ``I`` and removes this within-bin range term: then ``cos α_gt = cos α``
    exactly under the same assumptions.

    Args:
        intensity: (N,) float raw intensity (Ouster raw counts; any linear unit works).
        rng: (N,) float range in metres.
        labels: (N,) integer semantic ids.
        classes: ``{name: id}`` or ids of the classes to compute α for.
        bin_width_m: range bin width (m).
        min_range_m, max_range_m: only points with ``min_range_m < R < max_range_m`` (the
            paper's 6-60 m window, outside the near-range zone where η(R) != 1).
        min_points_per_bin: bins of a class with fewer points are left out (the maximum of a
            handful of points is not a head-on return).
        range_compensate: compare ``I R²`` rather than ``I`` inside a bin (see above).
        reference: optional precomputed maxima (e.g. over a whole sequence, built with the same
            classes and ``bin_width_m`` from the same quantity: ``I``, or ``I R²`` when
            ``range_compensate``), to use instead of this batch's own maxima — the two-pass,
            bounded-memory form of eq. 6 over many scans. Its counts gate
            ``min_points_per_bin``.

    Returns:
        ``(alpha_gt, mask)``: (N,) float32 α in radians (NaN where mask is False) and (N,) bool,
        False outside the range window, for other classes, non-finite or negative intensity,
        bins with too few points or a zero maximum.
    """
    if min_points_per_bin < 1:
        raise InvalidParameter(f"min_points_per_bin must be >= 1, got {min_points_per_bin}")
    if not (0 <= min_range_m < max_range_m):
        raise InvalidParameter(
            f"need 0 <= min_range_m < max_range_m, got {min_range_m} and {max_range_m}"
        )
    inten = np.asarray(intensity, dtype=np.float64)
    r = np.asarray(rng, dtype=np.float64)
    lab = np.asarray(labels)
    if inten.ndim != 1 or r.shape != inten.shape or lab.shape != inten.shape:
        raise BadInput(
            "intensity, rng and labels must be 1-D arrays of one length, got "
            f"{inten.shape}, {r.shape}, {lab.shape}"
        )
    ids = class_id_tuple(classes)
    with np.errstate(invalid="ignore", over="ignore"):
        value = inten * r * r if range_compensate else inten
        window = (r > min_range_m) & (r < max_range_m) & np.isfinite(value) & (inten >= 0)
    if reference is None:
        stats = RangeBinnedMax(bin_width_m, max_range_m, ids)
        stats.update(value[window], r[window], lab[window])
    else:
        if reference.bin_width_m != float(bin_width_m) or not set(ids) <= set(
            reference.class_ids
        ):
            raise InvalidParameter(
                "reference maxima must use the same bin width and cover the requested classes"
            )
        stats = reference
    rows = class_index(lab, tuple(stats.class_ids))
    wanted = np.isin(lab.astype(np.int64, copy=False), np.asarray(ids, dtype=np.int64))
    b = stats.bin_index(r)
    maxima = stats.all_maxima
    counts = stats.counts
    ok = window & wanted & (rows >= 0) & (b >= 0)
    idx_r = np.where(ok, rows, 0)
    idx_b = np.where(ok, b, 0)
    mx = maxima[idx_r, idx_b]
    cnt = counts[idx_r, idx_b]
    ok &= (cnt >= min_points_per_bin) & np.isfinite(mx) & (mx > 0)
    alpha = np.full(inten.shape, np.nan, dtype=np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.clip(value[ok] / mx[ok], 0.0, 1.0)  # > 1 only with a foreign reference
    alpha[ok] = np.arccos(ratio).astype(np.float32)
    return alpha, ok


# ---------------------------------------------------------------------------- network
Activation = Literal["relu", "tanh"]


class AlphaNetRegressor:
    """Fully connected α network ``[nx, ny, nz, lx, ly, lz] -> α`` trained with L1 loss.

    Architecture: ``6 -> hidden[0] -> ... -> hidden[-1] -> 1`` with ``activation`` after each
    hidden layer, a linear output, and at prediction time a clip to ``[0, π/2]`` (the ONNX
    export ends with the same ``Clip``). Training minimises the (sample-weighted) mean absolute
    error, the paper's loss, with Adam and a cosine learning-rate decay to 5 % of
    ``learning_rate``; the output is not clipped while training so the gradient never
    vanishes.

    Why numpy and not torch: the paper's loss is plain L1, which scikit-learn's MLPRegressor
    cannot optimise (squared loss only); the network is tiny (~1.3k parameters), so a numpy
    forward/backward pass with Adam trains ~70k rows in a few seconds on one core; and the
    project does not need a multi-gigabyte torch dependency for fitting, while serving needs
    onnxruntime only (:meth:`to_onnx`).

    Training is deterministic given ``seed`` (initialisation and batch order come from one
    ``numpy.random.Generator``; all arithmetic is float64).

    Learned attributes: ``weights_`` (list of ``(W (in, out) f32, b (out,) f32)`` per layer),
    ``loss_curve_`` (training MAE in radians after each epoch), ``n_features_in_`` (6),
    ``n_iter_`` (epochs run).
    """

    def __init__(
        self,
        hidden: tuple[int, ...] = (32, 32),
        epochs: int = 40,
        batch_size: int = 256,
        learning_rate: float = 3e-3,
        activation: Activation = "relu",
        seed: int = 0,
    ) -> None:
        self.hidden = hidden
        self.epochs = epochs
        self.batch_size = batch_size
        self.learning_rate = learning_rate
        self.activation = activation
        self.seed = seed

    # ------------------------------------------------------------------ helpers
    def get_params(self) -> dict[str, Any]:
        """Hyper-parameters (as scikit-learn's ``get_params``)."""
        return {
            "hidden": tuple(self.hidden),
            "epochs": self.epochs,
            "batch_size": self.batch_size,
            "learning_rate": self.learning_rate,
            "activation": self.activation,
            "seed": self.seed,
        }

    def _validate_params(self) -> None:
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise InvalidParameter(f"hidden must be positive layer widths, got {self.hidden}")
        if int(self.epochs) < 1:
            raise InvalidParameter(f"epochs must be >= 1, got {self.epochs}")
        if int(self.batch_size) < 1:
            raise InvalidParameter(f"batch_size must be >= 1, got {self.batch_size}")
        if not (math.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise InvalidParameter(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.activation not in ("relu", "tanh"):
            raise InvalidParameter(f"activation must be 'relu' or 'tanh', got {self.activation}")

    @staticmethod
    def _check_x(x: npt.ArrayLike) -> F64:
        arr = np.asarray(x, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] != len(ALPHA_FEATURES):
            raise BadInput(f"X must have shape (N, 6) [nx, ny, nz, lx, ly, lz], got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise BadInput("X holds non-finite values; drop points without a normal first")
        return arr

    def _act(self, z: F64) -> F64:
        return np.maximum(z, 0.0) if self.activation == "relu" else np.tanh(z)

    # ------------------------------------------------------------------ fit
    def fit(
        self, X: npt.ArrayLike, y: npt.ArrayLike, sample_weight: npt.ArrayLike | None = None
    ) -> AlphaNetRegressor:
        """Train on ``X`` (N, 6) float (the contract's rows) and ``y`` (N,) α in radians.

        ``sample_weight``: optional (N,) non-negative weights of each row in the L1 loss.
        """
        self._validate_params()
        x = self._check_x(X)
        t = np.asarray(y, dtype=np.float64)
        if t.shape != (x.shape[0],):
            raise BadInput(f"y must have one α per row of X ({x.shape[0]}), got {t.shape}")
        if x.shape[0] == 0:
            raise InvalidParameter("cannot fit the α network on zero rows")
        if not np.all(np.isfinite(t)):
            raise BadInput("y holds non-finite α values; drop them with the ground-truth mask")
        if sample_weight is None:
            w = np.ones_like(t)
        else:
            w = np.asarray(sample_weight, dtype=np.float64)
            if w.shape != t.shape or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise BadInput("sample_weight must be (N,) finite non-negative weights")
            if w.sum() <= 0:
                raise InvalidParameter("sample_weight sums to zero: nothing to fit")

        gen = np.random.default_rng(self.seed)
        sizes = [x.shape[1], *(int(h) for h in self.hidden), 1]
        n_layers = len(sizes) - 1
        # All parameters live in one flat vector (views per layer) so that Adam is a handful
        # of vector operations per step instead of a Python loop over tensors.
        shapes: list[tuple[int, ...]] = []
        for a, b in itertools.pairwise(sizes):
            shapes += [(a, b), (b,)]
        total = sum(int(np.prod(s)) for s in shapes)
        theta = np.zeros(total)
        grad = np.zeros(total)
        views: list[F64] = []
        gviews: list[F64] = []
        off = 0
        for s in shapes:
            size = int(np.prod(s))
            views.append(theta[off : off + size].reshape(s))
            gviews.append(grad[off : off + size].reshape(s))
            off += size
        for i in range(n_layers):
            fan_in, fan_out = sizes[i], sizes[i + 1]
            lim = (
                math.sqrt(6.0 / fan_in)
                if self.activation == "relu"
                else math.sqrt(6.0 / (fan_in + fan_out))
            )
            views[2 * i][...] = gen.uniform(-lim, lim, size=(fan_in, fan_out))
        # Start the output at the weighted median: the L1 optimum of a constant model.
        order = np.argsort(t)
        cw = np.cumsum(w[order])
        views[-1][...] = t[order][np.searchsorted(cw, 0.5 * cw[-1])]

        m = np.zeros(total)
        v = np.zeros(total)
        beta1, beta2, eps = 0.9, 0.999, 1e-8
        n = x.shape[0]
        bs = min(int(self.batch_size), n)
        steps_per_epoch = math.ceil(n / bs)
        total_steps = steps_per_epoch * int(self.epochs)
        step = 0
        curve: list[float] = []
        for _ in range(int(self.epochs)):
            perm = gen.permutation(n)
            abs_sum = 0.0
            for s0 in range(0, n, bs):
                idx = perm[s0 : s0 + bs]
                xb, tb, wb = x[idx], t[idx], w[idx]
                wsum = wb.sum()
                if wsum <= 0:
                    continue
                # forward
                acts = [xb]
                h = xb
                for i in range(n_layers - 1):
                    h = self._act(h @ views[2 * i] + views[2 * i + 1])
                    acts.append(h)
                out = (h @ views[-2] + views[-1])[:, 0]
                err = out - tb
                abs_sum += float(np.abs(err) @ wb)
                # backward: d mean_w|err| / d out = w sign(err) / sum(w)
                g = (np.sign(err) * (wb / wsum))[:, None]
                for i in range(n_layers - 1, -1, -1):
                    np.matmul(acts[i].T, g, out=gviews[2 * i])
                    gviews[2 * i + 1][...] = g.sum(axis=0)
                    if i > 0:
                        g = g @ views[2 * i].T
                        if self.activation == "relu":
                            g *= acts[i] > 0
                        else:
                            g *= 1.0 - acts[i] ** 2
                step += 1
                lr = self.learning_rate * (
                    0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * step / total_steps))
                )
                m *= beta1
                m += (1.0 - beta1) * grad
                v *= beta2
                v += (1.0 - beta2) * grad * grad
                m_hat = m / (1.0 - beta1**step)
                v_hat = v / (1.0 - beta2**step)
                theta -= lr * m_hat / (np.sqrt(v_hat) + eps)
            curve.append(abs_sum / float(w.sum()))

        self.weights_: list[tuple[F32, F32]] = [
            (views[2 * i].astype(np.float32), views[2 * i + 1].astype(np.float32))
            for i in range(n_layers)
        ]
        self.loss_curve_: list[float] = curve
        self.n_features_in_: int = len(ALPHA_FEATURES)
        self.n_iter_: int = int(self.epochs)
        return self

    # ------------------------------------------------------------------ predict
    def _require_fitted(self) -> list[tuple[F32, F32]]:
        w = getattr(self, "weights_", None)
        if w is None:
            raise NotFitted("the α network is not fitted; call fit(X, y) first")
        return w

    def predict(self, X: npt.ArrayLike, beams: npt.ArrayLike | None = None) -> F32:
        """α (N,) float32 radians in [0, π/2].

        Two call forms: ``predict(X)`` with rows ``X`` (N, 6) ``[nx, ny, nz, lx, ly, lz]``
        (scikit-learn style), or ``predict(normals, beams)`` with (N, 3) each — the
        :class:`app.pipeline.alpha.AlphaPredictor` protocol, so a freshly trained network can
        stand in for the served ONNX model during fitting and validation.
        Computed in float32 with the float32 weights, exactly what the ONNX export computes.
        """
        weights = self._require_fitted()
        if beams is not None:
            n = np.asarray(X, dtype=np.float32)
            b = np.asarray(beams, dtype=np.float32)
            if n.ndim != 2 or n.shape[1] != 3 or b.shape != n.shape:
                raise BadInput(
                    f"normals and beams must both have shape (N, 3), got {n.shape} and {b.shape}"
                )
            x = np.concatenate([n, b], axis=1)
        else:
            x = np.asarray(X, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != len(ALPHA_FEATURES):
            raise BadInput(f"X must have shape (N, 6), got {x.shape}")
        h = x
        for i, (w, b_) in enumerate(weights):
            h = h @ w + b_
            if i < len(weights) - 1:
                h = np.maximum(h, np.float32(0)) if self.activation == "relu" else np.tanh(h)
        return np.clip(h[:, 0], np.float32(0.0), np.float32(math.pi / 2)).astype(np.float32)

    def weights_sha256(self) -> str:
        """SHA-256 of the float32 weights (little-endian, layer order) — the model's identity."""
        h = hashlib.sha256()
        for w, b in self._require_fitted():
            h.update(np.ascontiguousarray(w, dtype="<f4").tobytes())
            h.update(np.ascontiguousarray(b, dtype="<f4").tobytes())
        return h.hexdigest()

    # ------------------------------------------------------------------ export
    def manifest(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """The manifest stored with the ONNX export: contract, architecture, ``extra``.

        ``extra`` (training data, metrics, ...) is merged on top, except that the input/output
        contract keys cannot be overridden.
        """
        base: dict[str, Any] = {
            "format": "lidarseg.alpha-net",
            "format_version": 1,
            "architecture": {
                "type": "mlp",
                "layers": [len(ALPHA_FEATURES), *(int(h) for h in self.hidden), 1],
                "activation": self.activation,
                "output": "linear, clipped to [0, pi/2]",
            },
            "training": {"loss": "l1 (mean absolute error, rad)", **self.get_params()},
            "weights_sha256": self.weights_sha256(),
        }
        merged = {**base, **dict(extra or {})}
        merged.update(json.loads(json.dumps(ALPHA_CONTRACT)))
        if getattr(self, "loss_curve_", None):
            merged.setdefault("metrics", {})
            if isinstance(merged["metrics"], dict):
                merged["metrics"].setdefault("train_mae_rad", self.loss_curve_[-1])
        return merged

    def to_onnx(self, manifest: Mapping[str, Any] | None = None) -> bytes:
        """Serialised ONNX model of the fitted network.

        Graph: input ``nl`` float32 ``[N, 6]`` -> (MatMul, Add, Relu|Tanh)* -> MatMul, Add ->
        Clip[0, π/2] -> Squeeze(axis 1) -> output ``alpha`` float32 ``[N]`` (1-D). Opset
        :data:`ONNX_OPSET`, IR :data:`ONNX_IR_VERSION`; checked with ``onnx.checker``. The
        manifest (:meth:`manifest` of ``manifest``) is stored as JSON under
        ``metadata_props["manifest"]``.
        """
        import onnx  # fitting-only dependency: never imported by the serving path
        from onnx import TensorProto, helper, numpy_helper

        weights = self._require_fitted()
        full_manifest = self.manifest(manifest)
        try:
            manifest_json = json.dumps(full_manifest, allow_nan=False, sort_keys=True)
        except (TypeError, ValueError) as exc:
            raise InvalidParameter(f"the α model manifest is not JSON-serialisable: {exc}") from exc

        inits = []
        nodes = []
        h = ALPHA_INPUT_NAME
        for i, (w, b) in enumerate(weights):
            inits.append(numpy_helper.from_array(np.ascontiguousarray(w), name=f"W{i}"))
            inits.append(numpy_helper.from_array(np.ascontiguousarray(b), name=f"b{i}"))
            nodes.append(helper.make_node("MatMul", [h, f"W{i}"], [f"mm{i}"]))
            nodes.append(helper.make_node("Add", [f"mm{i}", f"b{i}"], [f"z{i}"]))
            h = f"z{i}"
            if i < len(weights) - 1:
                op = "Relu" if self.activation == "relu" else "Tanh"
                nodes.append(helper.make_node(op, [h], [f"h{i}"]))
                h = f"h{i}"
        inits.append(numpy_helper.from_array(np.array(0.0, dtype=np.float32), name="clip_lo"))
        inits.append(
            numpy_helper.from_array(np.array(math.pi / 2, dtype=np.float32), name="clip_hi")
        )
        inits.append(numpy_helper.from_array(np.array([1], dtype=np.int64), name="squeeze_axes"))
        nodes.append(helper.make_node("Clip", [h, "clip_lo", "clip_hi"], ["alpha_2d"]))
        nodes.append(helper.make_node("Squeeze", ["alpha_2d", "squeeze_axes"], [ALPHA_OUTPUT_NAME]))
        graph = helper.make_graph(
            nodes,
            "lidarseg_alpha_net",
            [helper.make_tensor_value_info(ALPHA_INPUT_NAME, TensorProto.FLOAT, ["N", 6])],
            [helper.make_tensor_value_info(ALPHA_OUTPUT_NAME, TensorProto.FLOAT, ["N"])],
            initializer=inits,
        )
        model = helper.make_model(
            graph,
            opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
            producer_name="lidarseg",
            doc_string="Angle of incidence α (rad) from [nx, ny, nz, lx, ly, lz]; see manifest.",
        )
        model.ir_version = ONNX_IR_VERSION
        helper.set_model_props(model, {"manifest": manifest_json})
        onnx.checker.check_model(model, full_check=True)
        return bytes(model.SerializeToString())
