"""The whole paper pipeline on simulated scans with exact expectations."""

from __future__ import annotations

import numpy as np
import pytest

from app.errors import InvalidParameter
from app.fitting.transfer import load_rigid_transform, transfer_labels
from app.pipeline.alpha import GeometricAlpha
from app.pipeline.classify import ModeClassifier, ModeTable
from app.pipeline.segmenter import Segmenter
from app.profiles import PAPER_CLASSES, EgoBox, QModel, builtin_profiles
from app.scan import Scan
from app.store import ModelStore
from tests.conftest import (
    RELLIS_OS1_LABELS,
    RELLIS_OS1_SCAN,
    RELLIS_VEL2OS1,
    RELLIS_VLP_SCAN,
    REPO,
    require,
)
from tests.simulator import SimulatedScan, default_scene, simulate, unorganised

GAIN = 4.0e4  # raw counts at 1 m for rho = 1: puts intensities in the hundreds at 5-20 m
RHO = {3: 0.25, 4: 0.45, 17: 0.6, 19: 0.35, 31: 0.05}


def exact_table() -> ModeTable:
    ids = tuple(PAPER_CLASSES.values())
    return ModeTable(
        class_ids=ids,
        names=tuple(PAPER_CLASSES),
        modes=tuple(GAIN * RHO[c] for c in ids),
        spreads=tuple(0.0 for _ in ids),
        counts=tuple(1 for _ in ids),
    )


def interior(sim: SimulatedScan, rows: int = 2, cols: int = 3) -> np.ndarray:
    """(N,) bool: points whose range-image window holds only their own plane.

    At a crease (wall meets ground) every neighbourhood normal estimator mixes two planes, so
    exact expectations are taken away from creases and silhouettes.
    """
    grid = sim.scan.grid
    assert grid is not None
    img = grid.to_image(sim.labels)
    same = np.ones(img.shape, dtype=bool)
    for dr in range(-rows, rows + 1):
        for dc in range(-cols, cols + 1):
            shifted = np.roll(np.roll(img, dr, axis=0), dc, axis=1)
            same &= shifted == img
    return grid.to_flat(same)


@pytest.fixture(scope="module")
def sim() -> SimulatedScan:
    return simulate(default_scene(), gain=GAIN, quantize=True, scale=65535.0)


@pytest.fixture(scope="module")
def segmenter() -> Segmenter:
    profile = builtin_profiles()["ouster-os1-64"]
    return Segmenter(profile, GeometricAlpha(), ModeClassifier(exact_table()), version=7)


def test_rellis_scaling_is_detected_and_undone(sim: SimulatedScan, segmenter: Segmenter) -> None:
    flat = sim.scan.with_grid(None)  # as a client would send it: a bare .bin body
    res = segmenter.segment(flat)
    assert res.features.intensity_scale == 65535.0
    assert res.features.organised  # the 64 x 2048 order was recognised
    hit = sim.labels != 0
    np.testing.assert_allclose(
        res.features.intensity[hit],
        np.round(GAIN * sim.rho[hit] * np.cos(sim.alpha[hit]) / sim.range[hit] ** 2),
        rtol=1e-5,
        atol=1e-3,
    )


def test_calibration_recovers_reflectivity(sim: SimulatedScan, segmenter: Segmenter) -> None:
    feats = segmenter.features(sim.scan)
    sel = feats.selected & (sim.alpha < np.deg2rad(60)) & interior(sim)
    assert sel.sum() > 5000
    ratio = feats.reflectivity[sel] / (GAIN * sim.rho[sel])
    # quantisation of I to integer counts and range-image normals are the only error sources
    assert np.median(np.abs(ratio - 1)) < 0.01
    assert np.percentile(np.abs(ratio - 1), 95) < 0.05


def test_labels_every_point_and_recovers_classes(sim: SimulatedScan, segmenter: Segmenter) -> None:
    res = segmenter.segment(sim.scan)
    assert res.labels.shape == (len(sim.scan),) and res.labels.dtype == np.uint32
    assert np.all(res.labels[sim.labels == 0] == 0)  # no return -> 0
    near = (sim.labels != 0) & (sim.range <= 6.0)
    assert np.all(res.labels[near] == 0)  # the paper's calibration does not hold there
    sel = res.features.selected & (sim.alpha < np.deg2rad(60)) & interior(sim)
    accuracy = np.mean(res.labels[sel] == sim.labels[sel])
    assert accuracy > 0.99
    assert res.version == 7 and res.profile == "ouster-os1-64"
    assert set(res.counts) <= {"unlabelled", *PAPER_CLASSES}


def test_non_finite_points_are_labelled_zero_and_the_rest_normally(
    sim: SimulatedScan, segmenter: Segmenter
) -> None:
    xyz = sim.scan.xyz.copy()
    inten = sim.scan.intensity.copy()
    bad = np.arange(0, len(xyz), 97)
    xyz[bad[::3]] = np.nan
    xyz[bad[1::3], 0] = 1e30
    inten[bad[2::3]] = np.inf
    res = segmenter.segment(Scan(xyz, inten, sim.scan.grid))
    clean = segmenter.segment(sim.scan)
    assert np.all(res.labels[bad] == 0)
    keep = np.ones(len(xyz), dtype=bool)
    keep[bad] = False
    # labels elsewhere agree except right next to the damaged points (their normals change)
    assert np.mean(res.labels[keep] == clean.labels[keep]) > 0.97


def test_explicit_intensity_scale_and_invalid_scale(
    sim: SimulatedScan, segmenter: Segmenter
) -> None:
    res = segmenter.segment(sim.scan, intensity_scale=65535.0)
    assert res.features.intensity_scale == 65535.0
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(InvalidParameter):
            segmenter.segment(sim.scan, intensity_scale=bad)


def test_unorganised_scan_uses_kdtree_normals(sim: SimulatedScan, segmenter: Segmenter) -> None:
    uno = unorganised(sim)
    res = segmenter.segment(uno.scan)
    assert not res.features.organised
    sel = res.features.selected & (uno.alpha < np.deg2rad(60))
    assert np.mean(res.labels[sel] == uno.labels[sel]) > 0.9


def test_velodyne_q_conversion_maps_onto_the_reference_scale(sim: SimulatedScan) -> None:
    """A Velodyne-like sensor reporting I / Q(r) is calibrated back by × Q(r)."""
    q = QModel(coefficients=[3.0, 1.0], domain=(0.0, 60.0))  # Q = 3 + x, x in [-1, 1]
    uno = unorganised(sim)
    raw = np.round(GAIN * uno.rho * np.cos(uno.alpha) / np.maximum(uno.range, 1e-3) ** 2)
    vel_intensity = (raw / q(uno.range)).astype(np.float32)
    profile = builtin_profiles()["velodyne-vlp32c"]
    seg = Segmenter(profile, GeometricAlpha(), ModeClassifier(exact_table()), q=q)
    res = seg.segment(Scan(uno.scan.xyz, vel_intensity))
    hit = uno.labels != 0
    np.testing.assert_allclose(res.features.intensity[hit], raw[hit], rtol=1e-5, atol=1e-3)
    sel = res.features.selected & (uno.alpha < np.deg2rad(60))
    assert np.mean(res.labels[sel] == uno.labels[sel]) > 0.9


def test_ego_box_labels_its_points_zero_and_leaves_the_rest(
    sim: SimulatedScan, segmenter: Segmenter
) -> None:
    free = segmenter.segment(sim.scan, ego_box=None)
    # a box around some labelled points of the simulated scene (8-12 m ahead)
    box = EgoBox(x=(8.0, 12.0), y=(-3.0, 3.0), z=(-5.0, 5.0))
    boxed = segmenter.segment(sim.scan, ego_box=box)
    inside = box.contains(sim.scan.xyz, free.features.rng)
    assert np.count_nonzero(free.labels[inside]) > 100
    assert not boxed.labels[inside].any()
    rest = np.ones(len(sim.scan), dtype=bool)
    rest[inside] = False
    np.testing.assert_array_equal(boxed.labels[rest], free.labels[rest])
    # the profile's own box (the RELLIS vehicle) holds none of the simulated scene
    np.testing.assert_array_equal(segmenter.segment(sim.scan).labels, free.labels)


@pytest.mark.data
def test_the_shipped_ego_box_holds_exactly_the_void_vehicle_returns_of_rellis() -> None:
    require(RELLIS_OS1_SCAN, RELLIS_OS1_LABELS)
    store = ModelStore(REPO / "model_store")
    version = store.active_version("ouster-os1-64")
    if version is None:
        pytest.skip("the repository model store is not built (make model-store)")
    seg = Segmenter.from_files(store.verify("ouster-os1-64", version), version=version)
    rows = np.fromfile(RELLIS_OS1_SCAN, "<f4").reshape(-1, 4)
    truth = np.fromfile(RELLIS_OS1_LABELS, "<u4") & 0xFFFF
    scan = Scan(rows[:, :3], rows[:, 3])
    boxed, free = seg.segment(scan), seg.segment(scan, ego_box=None)
    changed = boxed.labels != free.labels
    assert seg.profile.ego_box is not None
    # every return the box silences is void in the ground truth (the vehicle itself)...
    assert changed.sum() > 15000 and (truth[changed] == 0).all() and not boxed.labels[changed].any()
    # ...and without it they would all be called a class (the fused path labels every return)
    assert (free.labels[changed] != 0).all()


@pytest.mark.data
def test_the_shipped_velodyne_ego_box_is_the_structure_around_the_sensor() -> None:
    """vel000104 has no ground truth: the box is the one around its returns within 2.1 m."""
    require(RELLIS_VLP_SCAN)
    box = builtin_profiles()["velodyne-vlp32c"].ego_box
    assert box is not None
    xyz = np.fromfile(RELLIS_VLP_SCAN, "<f4").reshape(-1, 4)[:, :3]
    rng = np.linalg.norm(xyz, axis=1).astype(np.float32)
    inside = box.contains(xyz, rng)
    near = np.flatnonzero(rng < 2.1)
    assert near.size == 8853 and np.isin(near, inside).all() and inside.size == 8860
    assert rng[inside].max() < 2.25  # nothing of the scene farther out is silenced


@pytest.mark.data
def test_the_velodyne_ego_box_silences_only_what_the_ouster_ground_truth_calls_void() -> None:
    """An independent check of the VLP-32C box (derived from the VLP scan's geometry alone):
    the OS1-64 ground truth of the same scene, carried over by the sensors' rigid transform,
    labels none of the returns inside it — while 51 labelled returns lie within 3 m outside."""
    require(RELLIS_VLP_SCAN, RELLIS_OS1_SCAN, RELLIS_OS1_LABELS, RELLIS_VEL2OS1)
    box = builtin_profiles()["velodyne-vlp32c"].ego_box
    assert box is not None
    vel = np.fromfile(RELLIS_VLP_SCAN, "<f4").reshape(-1, 4)[:, :3]
    os1 = np.fromfile(RELLIS_OS1_SCAN, "<f4").reshape(-1, 4)[:, :3]
    truth = np.fromfile(RELLIS_OS1_LABELS, "<u4") & 0xFFFF
    rotation, translation = load_rigid_transform(RELLIS_VEL2OS1)
    carried = transfer_labels(os1, truth, vel, rotation, translation, max_distance_m=0.5)
    rng = np.linalg.norm(vel, axis=1).astype(np.float32)
    inside = np.zeros(len(vel), dtype=bool)
    inside[box.contains(vel, rng)] = True
    assert inside.sum() == 8860 and not carried[inside].any()
    assert int(((carried != 0) & ~inside & (rng < 3.0)).sum()) == 51


@pytest.mark.data
def test_a_scan_never_changes_the_labels_of_the_next() -> None:
    """A segmenter kept the destagger shifts of one scan for the next ones of its grid and
    only re-checked them loosely: a scan with 19 of its 64 beams rolled one column (an
    audit's crafted request, or a damaged frame) left shifts one column off, every clean
    scan after it passed the re-check, and 1,555 labels of the RELLIS scan changed (2,010
    through the audit's request) until the server restarted. Labels depend on the request
    alone."""
    require(RELLIS_OS1_SCAN)
    store = ModelStore(REPO / "model_store")
    version = store.active_version("ouster-os1-64")
    if version is None:
        pytest.skip("the repository model store is not built (make model-store)")
    files = store.verify("ouster-os1-64", version)
    rows = np.fromfile(RELLIS_OS1_SCAN, "<f4").reshape(-1, 4)
    clean = Scan(rows[:, :3], rows[:, 3])
    img = rows.reshape(2048, 64, 4).copy()  # [column, beam]
    for beam in np.random.default_rng(0).choice(64, 19, replace=False):
        img[:, beam] = np.roll(img[:, beam], 1, axis=0)
    rolled = Scan(img.reshape(-1, 4)[:, :3], img.reshape(-1, 4)[:, 3])
    alone = Segmenter.from_files(files, version=version).segment(clean).labels
    seg = Segmenter.from_files(files, version=version)
    seg.segment(rolled)
    after = seg.segment(clean).labels
    assert int((after != alone).sum()) == 0
