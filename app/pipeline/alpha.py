"""Angle of incidence α per point: the ONNX α network (paper §2.2) or plain geometry.

Serving needs onnxruntime only: this module must not import onnx, sklearn or torch.

Input contract of every α model (stored in the model's manifest and checked on load):
the network reads one float32 row ``[nx, ny, nz, lx, ly, lz]`` per point, where ``n`` is the
unit surface normal in the sensor frame *oriented towards the sensor* (``n · l <= 0``) and
``l = p / |p|`` is the unit beam vector from the sensor origin to the point. It returns α in
radians, in ``[0, π/2]``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from app.errors import BadInput, ModelLoadError
from app.pipeline.kernels.points import incidence_alpha

F32 = npt.NDArray[np.float32]

ALPHA_INPUT_NAME = "nl"
ALPHA_OUTPUT_NAME = "alpha"
ALPHA_FEATURES: tuple[str, ...] = ("nx", "ny", "nz", "lx", "ly", "lz")
NORMAL_ORIENTATION = "towards-sensor"

#: The input/output contract written into every α model's manifest (see module docstring).
ALPHA_CONTRACT: dict[str, Any] = {
    "input": {
        "name": ALPHA_INPUT_NAME,
        "dtype": "float32",
        "shape": ["N", len(ALPHA_FEATURES)],
        "features": list(ALPHA_FEATURES),
        "normal_orientation": NORMAL_ORIENTATION,
        "normal": "unit surface normal, sensor frame, oriented towards the sensor (n.l <= 0)",
        "beam": "unit beam vector l = p/|p| from the sensor origin to the point, sensor frame",
        "units": "dimensionless unit vectors",
    },
    "output": {
        "name": ALPHA_OUTPUT_NAME,
        "dtype": "float32",
        "shape": ["N"],
        "units": "rad",
        "range": [0.0, math.pi / 2],
    },
}


class AlphaPredictor(Protocol):
    """Anything that maps (normals, beams) to α (what the segmenter needs)."""

    def predict(self, normals: F32, beams: F32) -> F32: ...


def _check_pair(normals: npt.ArrayLike, beams: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    n = np.asarray(normals)
    b = np.asarray(beams)
    if n.ndim != 2 or n.shape[1] != 3 or b.shape != n.shape:
        raise BadInput(
            f"normals and beam vectors must both have shape (N, 3), got {n.shape} and {b.shape}"
        )
    return n, b


def _session_options(threads: int) -> ort.SessionOptions:
    """One-core-per-worker session options, chosen by measurement.

    Measured (CPU time, median of 25, 65,000 rows in 8,192-row chunks, one intra-op thread,
    the store's 6-32-32-1 network; the machine shared with other jobs, so ±3 %): graph
    optimisation ALL 7.2 ms (MatMul+Add+Relu fused into FusedGemm), EXTENDED 7.2, BASIC 7.3,
    DISABLE_ALL 11.3; memory arena off 7.1, memory pattern off 7.0; parallel execution mode
    7.0; spinning on 6.9. Every variant returns bit-identical α. So: full graph optimisation
    (the one option that matters), sequential execution and inter-op 1 (the graph is a chain:
    nothing to run in parallel across nodes), arena and pattern left on (no difference), and
    spinning off: with one intra-op thread there is no pool to spin (hence no difference);
    with more, spinning pool threads keep cores busy after each call, which a second worker
    on a 2-core machine would feel.
    """
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3  # warnings about unused initialisers etc. are not actionable
    return so


def read_model_file(path: str | Path, what: str) -> bytes:
    """The bytes of an ONNX model file; ModelLoadError naming ``what`` when unreadable."""
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise ModelLoadError(f"cannot read {what} {path}: {exc.strerror or exc}") from exc


def open_session(data: bytes, threads: int, what: str) -> ort.InferenceSession:
    """One CPU onnxruntime session over serialised ONNX ``data`` with the measured options.

    Every ONNX model of a profile (α network, fused classifier) is opened here, so they share
    session options and error handling: ModelLoadError naming ``what`` for unloadable bytes.
    """
    if threads < 1:
        raise ModelLoadError(f"onnxruntime needs at least one thread, got {threads}")
    try:
        return ort.InferenceSession(
            bytes(data), sess_options=_session_options(threads),
            providers=["CPUExecutionProvider"],
        )
    except Exception as exc:  # onnxruntime raises its own types (InvalidProtobuf, Fail, ...)
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelLoadError(f"{what} is not a loadable ONNX model: {first}") from exc


class AlphaModel:
    """The α network served by onnxruntime (one session, CPU provider).

    Build with :meth:`from_path` or :meth:`from_bytes`; both raise ModelLoadError (with the
    reason) for corrupt files, graphs that do not honour the input contract (input ``nl``
    float32 ``[N, 6]``, output ``alpha`` ``[N]`` or ``[N, 1]``) or a missing/incompatible
    manifest.
    """

    #: Rows per onnxruntime call. The (rows, 32) activations of an 8k-row chunk stay in the
    #: CPU cache: measured 13.9 ms instead of 19.3 ms for 131,072 rows in one call (1 thread);
    #: on 65,000 rows (CPU ms) 1k: 8.8, 2k: 7.8, 4k: 7.4, 8k: 7.0, 16k: 7.1, 32k: 8.1,
    #: 64k: 10.0 — every chunking gives bit-identical α (rows are independent).
    chunk_rows: int = 8192

    def __init__(self, session: ort.InferenceSession, manifest: dict[str, Any]) -> None:
        self._session = session
        self._manifest = manifest
        self._output = session.get_outputs()[0].name

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_path(cls, path: str | Path, threads: int = 1) -> AlphaModel:
        """Load ``path`` (an ``.onnx`` file)."""
        return cls.from_bytes(read_model_file(path, "α model"), threads=threads)

    @classmethod
    def from_bytes(cls, data: bytes, threads: int = 1) -> AlphaModel:
        """Load a serialised ONNX model."""
        session = open_session(data, threads, "α model")
        _check_signature(session)
        manifest = _read_manifest(session)
        return cls(session, manifest)

    @property
    def manifest(self) -> dict[str, Any]:
        """The model's manifest (input contract, training data, metrics), a copy."""
        return json.loads(json.dumps(self._manifest))

    # ------------------------------------------------------------------ inference
    def predict(self, normals: F32, beams: F32) -> F32:
        """α per point.

        Args:
            normals: (N, 3) float32 unit normals, sensor frame, oriented towards the sensor.
            beams: (N, 3) float32 unit beam vectors (point / range).
        Returns:
            (N,) float32 α in radians, [0, π/2]; NaN for rows with a non-finite input.
        """
        n, b = _check_pair(normals, beams)
        count = n.shape[0]
        if count == 0:
            return np.empty(0, dtype=np.float32)
        x = np.empty((count, 6), dtype=np.float32)
        x[:, :3] = n
        x[:, 3:] = b
        # The whole-array check is ~20x cheaper than the per-row one; rows only when needed.
        all_finite = bool(np.isfinite(x).all())
        finite = None
        if not all_finite:
            finite = np.isfinite(x).all(axis=1)
            x[~finite] = 0.0  # keep NaN out of the graph; those rows are set to NaN below
        alpha = np.empty(count, dtype=np.float32)
        step = self.chunk_rows
        for start in range(0, count, step):
            out = self._session.run([self._output], {ALPHA_INPUT_NAME: x[start : start + step]})
            alpha[start : start + step] = np.asarray(out[0], dtype=np.float32).reshape(-1)
        if finite is not None:
            alpha[~finite] = np.nan
        return alpha

    def warmup(self, n_points: int = 4096) -> None:
        """Run one inference so that the first real scan does not pay allocation costs."""
        rng = np.random.default_rng(0)
        beams = rng.normal(size=(n_points, 3)).astype(np.float32)
        beams /= np.linalg.norm(beams, axis=1, keepdims=True)
        self.predict(-beams, beams)


def _check_signature(session: ort.InferenceSession) -> None:
    inputs = session.get_inputs()
    outputs = session.get_outputs()
    if len(inputs) != 1:
        raise ModelLoadError(f"α model must have exactly one input, it has {len(inputs)}")
    inp = inputs[0]
    if inp.name != ALPHA_INPUT_NAME:
        raise ModelLoadError(
            f"α model input is named {inp.name!r}; the contract needs {ALPHA_INPUT_NAME!r}"
        )
    if inp.type != "tensor(float)":
        raise ModelLoadError(f"α model input must be float32, it is {inp.type}")
    shape = list(inp.shape)
    if len(shape) != 2 or shape[1] != len(ALPHA_FEATURES):
        raise ModelLoadError(f"α model input must have shape [N, 6], it has {shape}")
    if len(outputs) < 1:
        raise ModelLoadError("α model has no output")
    out = outputs[0]
    oshape = list(out.shape)
    if out.name != ALPHA_OUTPUT_NAME:
        raise ModelLoadError(
            f"α model output is named {out.name!r}; the contract needs {ALPHA_OUTPUT_NAME!r}"
        )
    if out.type != "tensor(float)" or not (
        len(oshape) == 1 or (len(oshape) == 2 and oshape[1] == 1)
    ):
        raise ModelLoadError(
            f"α model output must be float32 [N] or [N, 1], it is {out.type} {oshape}"
        )


def _read_manifest(session: ort.InferenceSession) -> dict[str, Any]:
    meta = session.get_modelmeta().custom_metadata_map
    raw = meta.get("manifest")
    if raw is None:
        raise ModelLoadError(
            "α model has no 'manifest' metadata: its input contract is unknown, refit it"
        )
    try:
        manifest = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise ModelLoadError(f"α model manifest is not valid JSON: {exc.msg}") from exc
    if not isinstance(manifest, dict):
        raise ModelLoadError("α model manifest must be a JSON object")
    inp = manifest.get("input")
    if not isinstance(inp, dict):
        raise ModelLoadError("α model manifest has no 'input' contract")
    if list(inp.get("features", [])) != list(ALPHA_FEATURES):
        raise ModelLoadError(
            f"α model expects features {inp.get('features')}, the pipeline provides "
            f"{list(ALPHA_FEATURES)}"
        )
    if inp.get("normal_orientation") != NORMAL_ORIENTATION:
        raise ModelLoadError(
            f"α model expects normals oriented {inp.get('normal_orientation')!r}, the pipeline "
            f"provides {NORMAL_ORIENTATION!r}"
        )
    return manifest


class GeometricAlpha:
    """α straight from geometry: ``α = arccos |n · l|`` (no learned model).

    The absolute value makes it independent of the normal's orientation. Inputs are assumed
    unit length; ``|n · l|`` is clipped to [0, 1].
    """

    @property
    def manifest(self) -> dict[str, Any]:
        return {"kind": "geometric", "formula": "alpha = arccos(|n . l|)", **ALPHA_CONTRACT}

    def predict(self, normals: F32, beams: F32) -> F32:
        """α per point.

        Args:
            normals: (N, 3) float32 unit normals.
            beams: (N, 3) float32 unit beam vectors.
        Returns:
            (N,) float32 α in radians, [0, π/2] (NaN where an input is not finite).
        """
        n, b = _check_pair(normals, beams)
        dot = np.einsum(
            "ij,ij->i", n.astype(np.float32, copy=False), b.astype(np.float32, copy=False)
        )
        with np.errstate(invalid="ignore"):
            cos = np.minimum(np.abs(dot), np.float32(1.0))
        return np.arccos(cos).astype(np.float32, copy=False)

    def predict_at(self, normals: F32, beams: F32, idx: npt.NDArray[np.intp]) -> F32:
        """``predict(normals[idx], beams[idx])`` without the gathers, in one compiled pass
        (0.56 ms against 2.2 ms with the gathers on the 45,570 selected points of the RELLIS
        OS1 scan).

        Args:
            normals, beams: (N, 3) float32 unit vectors. idx: (M,) point indices.
        Returns:
            (M,) float32 α in radians, the same bits as :meth:`predict`.
        """
        n, b = _check_pair(normals, beams)
        ii = np.asarray(idx, dtype=np.intp)
        if ii.ndim != 1 or (ii.size and (ii.min() < 0 or ii.max() >= n.shape[0])):
            raise BadInput(f"point indices must lie in [0, {n.shape[0]})")
        out = np.empty(ii.size, dtype=np.float32)
        incidence_alpha(
            np.ascontiguousarray(n, dtype=np.float32), np.ascontiguousarray(b, dtype=np.float32),
            np.ascontiguousarray(ii), out,
        )
        return out

    def warmup(self) -> None:
        """Nothing to warm up (kept for interface symmetry with :class:`AlphaModel`)."""
