"""The optimised segment path gives the same labels as the straightforward one.

The straightforward path is spelled out here, independently of the optimised code:

* point preparation: ``sqrt(einsum("ij,ij->i", x, x))`` ranges, numpy masks for validity,
  beam vectors by a masked divide of the zeroed invalid points into zeros (the served code
  does it in one compiled pass, :func:`app.pipeline.geometry.prepare_points`);
* organised normals ("smooth", served by compiled kernels): whole-image numpy on the
  destaggered (H, W) range image, every neighbour by ``np.roll`` (columns wrap) or a
  zero-padded row shift — no cached index maps, no flat padded layout;
* the α network: one onnxruntime call on all rows with default session options (no chunks);
* Velodyne: the projected range image materialised as (H, W) arrays from
  :func:`ring_projection`, then the same plain normals with the per-row vertical gates.

Both paths then share calibration and the mode classifier (that is not what is optimised).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import onnxruntime as ort
import pytest

from app.pipeline import segmenter as segmenter_module
from app.pipeline.alpha import AlphaModel, GeometricAlpha
from app.pipeline.geometry import (
    PreparedPoints,
    beam_directions,
    prepare_points,
    ranges,
    ring_projection,
    stagger_shifts,
)
from app.pipeline.geometry.organised import _smooth_half_cols
from app.pipeline.segmenter import PROFILE_FILE, Segmenter
from app.profiles import NormalParams, SensorProfile
from app.scan import Scan
from app.store import ModelStore
from tests.conftest import RELLIS_OS1_SCAN, RELLIS_VLP_SCAN, REPO, require
from tests.simulator import default_scene, simulate, unorganised

F32 = npt.NDArray[np.float32]
STORE = REPO / "model_store"


# ---------------------------------------------------------------------------- plain path
def plain_ranges(xyz: F32) -> F32:
    x = np.asarray(xyz, dtype=np.float32)
    return np.sqrt(np.einsum("ij,ij->i", x, x)).astype(np.float32)


def plain_beams(xyz: F32, rng: F32) -> F32:
    out = np.zeros(xyz.shape, dtype=np.float32)
    usable = (rng > 0) & np.isfinite(rng)
    np.divide(xyz, rng[:, None], out=out, where=usable[:, None])
    return out


def plain_prepare(
    xyz: F32, intensity: F32, scale: float, min_range_m: float, max_range_m: float
) -> PreparedPoints:
    inten = np.asarray(intensity, np.float32) * np.float32(scale)
    rng = plain_ranges(xyz)
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(rng) & np.isfinite(inten)
        valid = finite & (rng >= min_range_m) & (rng <= max_range_m) & (inten >= 0)
    safe_xyz = np.where(valid[:, None], xyz, np.float32(0.0)).astype(np.float32)
    beams = plain_beams(safe_xyz, np.where(valid, rng, np.float32(0.0)))
    inten = np.where(finite, inten, np.float32(np.nan)).astype(np.float32)
    return PreparedPoints(rng, inten, finite, valid, beams)


def shift(img: np.ndarray, dr: int, dc: int) -> np.ndarray:
    """out[r, c] = img[r + dr, (c + dc) % W]; rows outside the image are 0 (no return)."""
    out = np.roll(img, -dc, axis=1)
    if dr == 0:
        return out
    res = np.zeros_like(out)
    if dr > 0:
        res[:-dr] = out[dr:]
    else:
        res[-dr:] = out[:dr]
    return res


def plain_smooth_normals(
    x_img: F32, r_img: F32, valid: np.ndarray, j: float, vertical: F32 | None = None
) -> tuple[F32, np.ndarray]:
    """The "smooth" organised estimator on a full (H, W) image, straight from its definition.

    Args:
        x_img: (H, W, 3) f32 points. r_img: (H, W) f32 ranges. valid: (H, W) bool.
        j: depth gate. vertical: optional (2, H) f32 gates towards the row above / below.
    Returns:
        (H, W, 3) f32 unit normals towards the sensor (zeros where not ok), (H, W) bool ok.
    """
    h, w = r_img.shape
    r = np.where(valid, r_img, np.float32(0.0)).astype(np.float32)
    x = np.where(valid[..., None], x_img, np.float32(0.0)).astype(np.float32)
    lo = r * np.float32(1.0 - j)
    hi = r * np.float32(1.0 + j)
    if vertical is None:
        lo_up = lo_dn = lo
        hi_up = hi_dn = hi
    else:
        ju, jd = vertical[0][:, None], vertical[1][:, None]
        lo_up, hi_up = r * (1.0 - ju), r * (1.0 + ju)
        lo_dn, hi_dn = r * (1.0 - jd), r * (1.0 + jd)

    def gate(dr: int, dc: int) -> np.ndarray:
        nb = shift(r, dr, dc)
        low, high = (lo, hi) if dr == 0 else ((lo_up, hi_up) if dr < 0 else (lo_dn, hi_dn))
        return (nb > low) & (nb < high)

    def pair_mean(values: np.ndarray, offsets: list[tuple[int, int]]) -> np.ndarray:
        out = values.copy()
        count = np.zeros((h, w), np.float32)
        for dr, dc in offsets:
            both = gate(dr, dc) & gate(-dr, -dc)
            pair = shift(values, dr, dc) + shift(values, -dr, -dc)
            pair *= both
            out += pair
            count += both
        count *= 2.0
        count += 1.0
        return out / count

    half = _smooth_half_cols(w)
    rh = pair_mean(r, [(0, d) for d in range(1, half + 1)])
    rs = pair_mean(rh, [(1, 0)])
    ratio = rs / (r + (r == 0))
    xs = x * ratio[..., None]
    g = {o: gate(*o) for o in ((0, 1), (0, -1), (1, 0), (-1, 0))}
    th = (shift(xs, 0, 1) - xs) * g[0, 1][..., None] + (xs - shift(xs, 0, -1)) * g[0, -1][..., None]
    tv = (shift(xs, 1, 0) - xs) * g[1, 0][..., None] + (xs - shift(xs, -1, 0)) * g[-1, 0][..., None]
    ok = (g[0, 1] | g[0, -1]) & (g[1, 0] | g[-1, 0])
    n = np.stack([th[..., (i + 1) % 3] * tv[..., (i + 2) % 3]
                  - th[..., (i + 2) % 3] * tv[..., (i + 1) % 3] for i in range(3)], axis=-1)
    # Dot products over channel-first copies, the memory layout the served code reduces over
    # (einsum's summation order follows the layout).
    def cf(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.moveaxis(a, -1, 0))

    nn = np.einsum("ihw,ihw->hw", cf(n), cf(n))
    td = np.einsum("ihw,ihw->hw", cf(th), cf(tv))
    ok &= nn > td * td * np.float32(1e-6)
    inv = np.sqrt(nn + ~ok)
    inv = ok / inv
    dot = -np.einsum("ihw,ihw->hw", cf(n), cf(xs))
    inv = np.copysign(inv, dot).astype(np.float32)
    return (n * inv[..., None]).astype(np.float32), ok


def plain_estimate_normals(
    scan: Scan, rng: F32, valid: np.ndarray, params: NormalParams, shifts: object = None
) -> tuple[F32, np.ndarray]:
    """Organised scans: destagger into an (H, W) image (shifts measured on this scan: no
    cache), plain normals, back to scan order. Unorganised ring scans: materialise the
    projected image, plain normals, back."""
    n_pts = len(scan)
    normals = np.zeros((n_pts, 3), np.float32)
    ok = np.zeros(n_pts, bool)
    valid = valid & (rng > 0)
    if scan.grid is not None:
        grid = scan.grid
        x_img, r_img, v_img = grid.to_image(scan.xyz), grid.to_image(rng), grid.to_image(valid)
        sh = stagger_shifts(x_img, v_img)
        cols = (np.arange(grid.cols)[None, :] + sh[:, None]) % grid.cols  # D[r,c]=X[r,c+s]
        take = np.take_along_axis
        n_img, ok_img = plain_smooth_normals(
            take(x_img, cols[..., None], axis=1), take(r_img, cols, axis=1),
            take(v_img, cols, axis=1), params.max_range_jump)
        back = np.empty_like(n_img)
        back_ok = np.empty_like(ok_img)
        rows = np.arange(grid.rows)[:, None]
        back[rows, cols] = n_img
        back_ok[rows, cols] = ok_img
        return grid.to_flat(back), grid.to_flat(back_ok)
    proj = ring_projection(scan.xyz, rng, valid)
    assert proj is not None, "the test scans are ring scans"
    h, w = proj.rows, proj.cols
    x_img = np.zeros((h * w, 3), np.float32)
    r_img = np.zeros(h * w, np.float32)
    x_img[proj.cells] = scan.xyz[proj.points]
    r_img[proj.cells] = rng[proj.points]
    n_img, ok_img = plain_smooth_normals(
        x_img.reshape(h, w, 3), r_img.reshape(h, w), r_img.reshape(h, w) > 0,
        params.max_range_jump, proj.vertical_jumps(params.max_range_jump))
    n_flat, ok_flat = n_img.reshape(-1, 3), ok_img.reshape(-1)
    normals[proj.points] = n_flat[proj.cells]
    ok[proj.points] = ok_flat[proj.cells]
    if proj.shared.size:
        r_own = r_img[proj.shared_cells]
        same = ok_flat[proj.shared_cells] & (
            np.abs(rng[proj.shared] - r_own) < np.float32(params.max_range_jump) * r_own)
        normals[proj.shared[same]] = n_flat[proj.shared_cells[same]]
        ok[proj.shared[same]] = True
    return normals, ok


class PlainAlpha:
    """The α network in one onnxruntime call with default session options."""

    def __init__(self, data: bytes) -> None:
        self.session = ort.InferenceSession(data, providers=["CPUExecutionProvider"])

    def predict(self, normals: F32, beams: F32) -> F32:
        x = np.concatenate([normals, beams], axis=1).astype(np.float32)
        if len(x) == 0:
            return np.empty(0, np.float32)
        return np.asarray(self.session.run(None, {"nl": x})[0], np.float32).reshape(-1)


# ---------------------------------------------------------------------------- fixtures
def modes_files(profile: str) -> dict[str, bytes]:
    """The active version of the repository store, with the mode-table classifier."""
    store = ModelStore(STORE)
    version = store.active_version(profile)
    assert version is not None
    files = store.verify(profile, version)
    prof = SensorProfile.model_validate_json(files[PROFILE_FILE])
    files[PROFILE_FILE] = prof.model_copy(update={"classifier": "modes"}).model_dump_json().encode()
    return files


def both_paths(
    files: dict[str, bytes], scan: Scan, monkeypatch: pytest.MonkeyPatch
) -> tuple[Any, Any]:
    fast = Segmenter.from_files(files).segment(scan)
    plain_seg = Segmenter.from_files(files)
    plain_seg.alpha_model = PlainAlpha(files["alpha.onnx"])
    with monkeypatch.context() as m:
        m.setattr(segmenter_module, "prepare_points", plain_prepare)
        m.setattr(segmenter_module, "estimate_normals", plain_estimate_normals)
        plain = plain_seg.segment(scan)
    return fast, plain


def kitti(path: Path) -> Scan:
    rows = np.fromfile(path, dtype="<f4").reshape(-1, 4)
    return Scan(rows[:, :3], rows[:, 3])


def assert_same(fast: Any, plain: Any) -> None:
    f, p = fast.features, plain.features
    np.testing.assert_array_equal(f.rng, p.rng)
    np.testing.assert_array_equal(f.valid, p.valid)
    np.testing.assert_array_equal(f.intensity, p.intensity)
    np.testing.assert_array_equal(f.beams, p.beams)
    np.testing.assert_array_equal(f.normal_ok, p.normal_ok)
    np.testing.assert_array_equal(f.normals[f.normal_ok], p.normals[p.normal_ok])
    np.testing.assert_array_equal(f.alpha, p.alpha)
    np.testing.assert_array_equal(fast.labels, plain.labels)


# ---------------------------------------------------------------------------- tests
def test_plain_helpers_match_the_fast_ones() -> None:
    g = np.random.default_rng(0)
    xyz = (g.normal(size=(5000, 3)) * 20).astype(np.float32)
    xyz[::50] = 0.0
    r = ranges(xyz)
    np.testing.assert_array_equal(r, plain_ranges(xyz))
    np.testing.assert_array_equal(beam_directions(xyz, r), plain_beams(xyz, r))
    rows = np.ascontiguousarray(np.c_[xyz, np.ones(5000)].astype(np.float32))
    np.testing.assert_array_equal(ranges(rows[:, :3]), r)  # strided view, same bits


def test_prepare_points_equals_the_numpy_masks_on_hostile_values() -> None:
    """Every branch of the compiled pass: in/out of range, NaN/inf coordinates and
    intensities, negative intensity, the origin, a strided view of decoded rows."""
    g = np.random.default_rng(3)
    rows = (g.normal(size=(4000, 4)) * 30).astype(np.float32)
    rows[::7, :3] = 0.0
    rows[1::11, 0] = np.nan
    rows[2::13, 1] = np.inf
    rows[3::17, 3] = np.nan
    rows[4::19, 3] = -np.inf
    rows[5::23, :3] = 1e30
    rows[:, 3] = np.abs(rows[:, 3])
    rows[6::29, 3] = -1.0
    xyz, inten = rows[:, :3], rows[:, 3]
    for scale, lo, hi in ((1.0, 0.8, 120.0), (65535.0, 0.0, 1e9), (255.0, 5.0, 6.0)):
        fast = prepare_points(xyz, inten, scale, lo, hi)
        plain = plain_prepare(xyz, inten, scale, lo, hi)
        for name in ("rng", "intensity", "finite", "valid", "beams"):
            np.testing.assert_array_equal(getattr(fast, name), getattr(plain, name), name)
        assert 0 < fast.valid.sum() < len(xyz)


def test_fast_path_equals_plain_path_on_simulated_scans(monkeypatch: pytest.MonkeyPatch) -> None:
    require_store()
    sim = simulate(default_scene(), gain=4e4, noise_range_m=0.01, seed=2, quantize=True)
    fast, plain = both_paths(modes_files("ouster-os1-64"), sim.scan, monkeypatch)
    assert fast.features.organised and fast.features.selected.sum() > 10000
    assert_same(fast, plain)
    u = unorganised(simulate(default_scene(), rows=32, cols=1800, gain=4e4, noise_range_m=0.01,
                             elevation_deg=(-25.0, 15.0), seed=4, quantize=True))
    fast, plain = both_paths(modes_files("ouster-os1-64"), u.scan, monkeypatch)
    assert not fast.features.organised and fast.features.selected.sum() > 5000
    assert_same(fast, plain)


@pytest.mark.data
def test_fast_path_equals_plain_path_on_the_real_os1_scan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    require(RELLIS_OS1_SCAN)
    require_store()
    fast, plain = both_paths(modes_files("ouster-os1-64"), kitti(RELLIS_OS1_SCAN), monkeypatch)
    assert fast.features.organised
    assert fast.features.selected.sum() > 30000  # the α network really ran (39,351)
    assert np.count_nonzero(fast.labels) > 30000
    assert_same(fast, plain)


@pytest.mark.data
def test_fast_path_equals_plain_path_on_the_real_vlp_scan(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    require(RELLIS_VLP_SCAN)
    require_store()
    files = modes_files("velodyne-vlp32c")
    fast, plain = both_paths(files, kitti(RELLIS_VLP_SCAN), monkeypatch)
    assert not fast.features.organised
    assert fast.features.selected.sum() > 15000
    assert_same(fast, plain)


def test_alpha_chunks_equal_one_call() -> None:
    """Chunked inference with the serving session options = one default-options call."""
    require_store()
    data = modes_files("ouster-os1-64")["alpha.onnx"]
    model = AlphaModel.from_bytes(data)
    g = np.random.default_rng(1)
    b = g.normal(size=(3 * model.chunk_rows + 17, 3)).astype(np.float32)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    n = -b + np.float32(0.2) * g.normal(size=b.shape).astype(np.float32)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_array_equal(model.predict(n, b), PlainAlpha(data).predict(n, b))


def require_store() -> None:
    if not (STORE / "ouster-os1-64" / "ACTIVE").exists():
        pytest.skip("the repository model store is not built (make model-store)")


def test_modes_files_force_the_mode_table() -> None:
    require_store()
    prof = json.loads(modes_files("velodyne-vlp32c")[PROFILE_FILE])
    assert prof["classifier"] == "modes" and prof["name"] == "velodyne-vlp32c"


@pytest.mark.data
def test_geometric_alpha_of_the_served_path_equals_predict_on_the_real_scan() -> None:
    """The fused path's α (compiled, no gathers) = GeometricAlpha.predict of the rows."""
    require(RELLIS_OS1_SCAN)
    require_store()
    seg = Segmenter.from_files(modes_files("ouster-os1-64"))
    f = seg.features(kitti(RELLIS_OS1_SCAN), geometric_alpha=True)
    idx = np.flatnonzero(f.selected)
    assert idx.size > 30000
    np.testing.assert_array_equal(f.alpha[idx], GeometricAlpha().predict(f.normals[idx],
                                                                         f.beams[idx]))
    assert np.isnan(f.alpha[~f.selected]).all()
