"""Serving-side α: the onnxruntime model loader/predictor and geometric α."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from app.errors import BadInput, ModelLoadError
from app.fitting.alpha_train import AlphaNetRegressor
from app.pipeline.alpha import ALPHA_CONTRACT, AlphaModel, GeometricAlpha

REPO = Path(__file__).resolve().parents[2]


def _unit(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=1, keepdims=True)).astype(np.float32)


@pytest.fixture(scope="module")
def net() -> AlphaNetRegressor:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2_000, 6)).astype(np.float32)
    return AlphaNetRegressor(hidden=(8, 8), epochs=2).fit(x, rng.uniform(0, 1.5, 2_000))


@pytest.fixture(scope="module")
def blob(net: AlphaNetRegressor) -> bytes:
    return net.to_onnx({"training_data": "unit test"})


def _linear_model(
    input_name: str = "nl",
    width: int = 6,
    output_name: str = "alpha",
    manifest: dict[str, Any] | None = ALPHA_CONTRACT,
) -> bytes:
    """A hand-built one-layer graph (to break one part of the contract at a time)."""
    w = numpy_helper.from_array(np.full((width, 1), 0.1, dtype=np.float32), "W")
    graph = helper.make_graph(
        [helper.make_node("MatMul", [input_name, "W"], [output_name])],
        "g",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["N", width])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["N", 1])],
        initializer=[w],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    if manifest is not None:
        helper.set_model_props(model, {"manifest": json.dumps(manifest)})
    return model.SerializeToString()


def test_serving_module_does_not_import_training_libraries() -> None:
    code = (
        "import sys, app.pipeline.alpha, app.pipeline.calibration, app.pipeline.classify;"
        "bad = [m for m in ('onnx', 'sklearn', 'torch', 'skl2onnx') if m in sys.modules];"
        "print(','.join(bad))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == ""


def test_predict_shapes_nan_rows_and_chunking(net: AlphaNetRegressor, blob: bytes) -> None:
    model = AlphaModel.from_bytes(blob)
    rng = np.random.default_rng(1)
    beams = _unit(rng.normal(size=(20_000, 3)))
    normals = -_unit(rng.normal(size=(20_000, 3)))
    ref = net.predict(normals, beams)
    got = model.predict(normals, beams)
    assert got.shape == (20_000,) and got.dtype == np.float32
    np.testing.assert_allclose(got, ref, atol=1e-5)

    model.chunk_rows = 777  # several ORT calls must give the same answer as one
    np.testing.assert_array_equal(model.predict(normals, beams), got)

    empty = model.predict(np.empty((0, 3), np.float32), np.empty((0, 3), np.float32))
    assert empty.shape == (0,) and empty.dtype == np.float32

    normals_nan = normals.copy()
    normals_nan[[3, 10]] = np.nan
    out = model.predict(normals_nan, beams)
    assert np.isnan(out[[3, 10]]).all()
    keep = np.ones(20_000, bool)
    keep[[3, 10]] = False
    np.testing.assert_array_equal(out[keep], got[keep])
    # the caller's arrays are untouched
    assert np.isnan(normals_nan[3]).all()

    with pytest.raises(BadInput):
        model.predict(normals[:, :2], beams[:, :2])
    with pytest.raises(BadInput):
        model.predict(normals, beams[:5])
    model.warmup()


def test_from_path_and_threads(tmp_path: Path, blob: bytes) -> None:
    p = tmp_path / "alpha.onnx"
    p.write_bytes(blob)
    one = AlphaModel.from_path(p)
    two = AlphaModel.from_path(p, threads=2)
    x = _unit(np.random.default_rng(2).normal(size=(100, 3)))
    np.testing.assert_allclose(one.predict(-x, x), two.predict(-x, x), atol=1e-6)
    assert one.manifest["training_data"] == "unit test"
    with pytest.raises(ModelLoadError, match="cannot read"):
        AlphaModel.from_path(tmp_path / "missing.onnx")
    with pytest.raises(ModelLoadError):
        AlphaModel.from_bytes(blob, threads=0)


def test_manifest_is_a_copy(blob: bytes) -> None:
    model = AlphaModel.from_bytes(blob)
    m = model.manifest
    m["input"]["features"] = []
    assert model.manifest["input"]["features"] == ["nx", "ny", "nz", "lx", "ly", "lz"]


@pytest.mark.parametrize(
    "data",
    [b"", b"not an onnx model at all", b"\x08\x07" + bytes(range(256)) * 4],
    ids=["empty", "text", "garbage"],
)
def test_corrupt_bytes_raise_model_load_error(data: bytes) -> None:
    with pytest.raises(ModelLoadError, match="not a loadable ONNX model"):
        AlphaModel.from_bytes(data)


def test_truncated_model_raises_model_load_error(blob: bytes) -> None:
    with pytest.raises(ModelLoadError):
        AlphaModel.from_bytes(blob[: len(blob) // 2])


def test_contract_violations_raise_model_load_error() -> None:
    # the contract itself loads, and an [N, 1] output is flattened to [N]
    x = np.arange(12, dtype=np.float32).reshape(2, 6)
    out = AlphaModel.from_bytes(_linear_model()).predict(x[:, :3], x[:, 3:])
    np.testing.assert_allclose(out, [1.5, 5.1], rtol=1e-6)  # 0.1 * row sums
    with pytest.raises(ModelLoadError, match=r"'x'.*'nl'"):
        AlphaModel.from_bytes(_linear_model(input_name="x"))
    with pytest.raises(ModelLoadError, match=r"\[N, 6\]"):
        AlphaModel.from_bytes(_linear_model(width=5))
    with pytest.raises(ModelLoadError, match="'alpha'"):
        AlphaModel.from_bytes(_linear_model(output_name="y"))
    with pytest.raises(ModelLoadError, match="no 'manifest'"):
        AlphaModel.from_bytes(_linear_model(manifest=None))
    swapped = json.loads(json.dumps(ALPHA_CONTRACT))
    swapped["input"]["features"] = ["lx", "ly", "lz", "nx", "ny", "nz"]
    with pytest.raises(ModelLoadError, match="features"):
        AlphaModel.from_bytes(_linear_model(manifest=swapped))
    away = json.loads(json.dumps(ALPHA_CONTRACT))
    away["input"]["normal_orientation"] = "away-from-sensor"
    with pytest.raises(ModelLoadError, match="oriented"):
        AlphaModel.from_bytes(_linear_model(manifest=away))


def test_manifest_not_json_raises() -> None:
    model = onnx.load_from_string(_linear_model(manifest=None))
    helper.set_model_props(model, {"manifest": "{not json"})
    with pytest.raises(ModelLoadError, match="not valid JSON"):
        AlphaModel.from_bytes(model.SerializeToString())


def test_geometric_alpha_is_the_angle_between_normal_and_beam() -> None:
    rng = np.random.default_rng(3)
    n = 1_000
    beams = _unit(rng.normal(size=(n, 3))).astype(np.float64)
    theta = rng.uniform(0, np.pi / 2, n)
    # a unit vector perpendicular to each beam, then the normal at angle θ from -beam
    perp = np.cross(beams, rng.normal(size=(n, 3)))
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    normals = -np.cos(theta)[:, None] * beams + np.sin(theta)[:, None] * perp
    g = GeometricAlpha()
    got = g.predict(normals.astype(np.float32), beams.astype(np.float32))
    assert got.dtype == np.float32
    # float32 inputs: |Δ cos| ~ 1e-7 -> |Δα| <= 1e-7 / sin α, worst near α = 0
    np.testing.assert_allclose(got, theta, atol=1e-3)
    np.testing.assert_allclose(got[theta > 0.1], theta[theta > 0.1], atol=3e-6)
    # orientation does not matter
    flipped = g.predict(-normals.astype(np.float32), beams.astype(np.float32))
    np.testing.assert_array_equal(flipped, got)
    # |n·l| slightly above 1 from rounding is clipped to α = 0, not NaN
    b = np.array([[0.0, 0.0, 1.0]], np.float32)
    assert g.predict(b * np.float32(1.0000001), b)[0] == 0.0
    assert g.predict(np.empty((0, 3), np.float32), np.empty((0, 3), np.float32)).shape == (0,)
    with pytest.raises(BadInput):
        g.predict(np.zeros((3, 3), np.float32), np.zeros((2, 3), np.float32))
    assert g.manifest["input"]["features"] == ["nx", "ny", "nz", "lx", "ly", "lz"]


def test_geometric_predict_at_equals_predict_of_the_gathered_rows() -> None:
    """The compiled pass gives predict()'s bits, NaN rows and grazing/clipped dots included."""
    g = np.random.default_rng(5)
    n = g.normal(size=(3000, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    b = g.normal(size=(3000, 3)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    b[::10] = -n[::10] * np.float32(1.0000001)  # |n . l| just above 1: clipped to α = 0
    n[5::97] = np.nan
    idx = np.sort(g.choice(3000, 1700, replace=False))
    geo = GeometricAlpha()
    got = geo.predict_at(n, b, idx)
    want = geo.predict(n[idx], b[idx])
    np.testing.assert_array_equal(got, want)
    assert np.isnan(got).any() and (got == 0).any()
    with pytest.raises(BadInput):
        geo.predict_at(n, b, np.array([3000]))
