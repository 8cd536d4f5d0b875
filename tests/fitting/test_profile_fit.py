"""Whole-version fits with both classifiers: selection, refits, loadable results."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.fitting.fused_stream import FusedPlan, fit_fused_streaming
from app.fitting.fused_train import FusedConfig
from app.fitting.labelled import BLOCKS, CONFIDENCE_GRID, prepare
from app.fitting.profile_fit import (
    AlphaConfig,
    FittedVersion,
    _select_classifier,
    fit_reference_version,
    validate_folds,
)
from app.fitting.refit import refit_fused, refit_modes
from app.fitting.scans import uploaded_items
from app.formats import read_labels, read_scan, semantic_ids
from app.pipeline.alpha import GeometricAlpha
from app.pipeline.segmenter import FUSED_FILE, PROFILE_FILE, Segmenter
from app.profiles import PAPER_CLASSES, SensorProfile, builtin_profiles
from tests.simulator import OUSTER_LIKE_GAIN, SimulatedScan, default_scene, simulate

PROFILE = builtin_profiles()["ouster-os1-64"]
ALPHA = AlphaConfig(hidden=(8,), epochs=2)
FUSED = FusedConfig(hidden=(8,), epochs=4, max_rows_per_class=2000, min_class_rows=50)


@pytest.fixture(scope="module")
def sim() -> SimulatedScan:
    # 64 x 1024: one of the OS1-64 grids, small enough for a quick fit (65,536 points)
    return simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, noise_range_m=0.01,
                    noise_intensity=0.05, seed=1)


@pytest.fixture(scope="module")
def reference(sim: SimulatedScan) -> FittedVersion:
    return fit_reference_version(PROFILE, [(sim.scan, sim.labels)], sources=["simulated"],
                                 cfg=ALPHA, fused=FUSED)


def res_valid(sim: SimulatedScan) -> np.ndarray:
    """The simulated scan's returns the fit sees (valid points of the OS1 profile)."""
    f = Segmenter(PROFILE, GeometricAlpha(), None).features(sim.scan, geometric_alpha=True)
    return f.valid


def _profile(files: dict[str, bytes]) -> SensorProfile:
    return SensorProfile.model_validate_json(files[PROFILE_FILE])


def test_reference_version_carries_both_classifiers_and_says_which_it_uses(
    reference: FittedVersion, sim: SimulatedScan
) -> None:
    files, report = reference.files, reference.report
    assert FUSED_FILE in files
    sel = report["classifier_selection"]
    modes = sel["candidates"]["modes"]["paper_protocol_miou"]
    fused = sel["candidates"]["fused"]["paper_protocol_miou"]
    assert sel["selected"] == ("fused" if fused > modes else "modes")
    assert _profile(files).classifier == sel["selected"] == reference.summary["classifier"]
    for key in ("alpha_model", "geometric_alpha", "fused", "fused_smoothed"):
        assert set(report["validation"][key]) >= {"paper_protocol", "all_ranges",
                                                  "all_labelled"}
    assert report["validation"]["fused_smoothed"]["paper_protocol"]["miou"] == fused
    assert report["validation"]["computed_on"].startswith("held-out blocks")
    rows = report["fused_model"]["training_rows"]
    # every labelled class of the scene (the five here) is learned, in RELLIS-3D names
    assert set(rows) == set(PAPER_CLASSES) and all(v > 0 for v in rows.values())
    # training rows never exceed the cap; the scans' own label counts are reported apart
    assert max(rows.values()) <= FUSED.max_rows_per_class
    points = report["fused_model"]["labelled_points"]
    assert points["person"] == int(np.sum(sim.labels[res_valid(sim)] == 17))
    sel = report["min_confidence_selection"]
    assert _profile(files).min_confidence == sel["selected"]
    assert set(sel["candidates"]) == {f"{t:g}" for t in CONFIDENCE_GRID}
    json.dumps(report)  # the report is plain JSON
    seg = Segmenter.from_files(files)
    res = seg.segment(sim.scan, classifier="fused")
    assert np.all(res.labels[res.features.valid] != 0)


def test_classifier_can_be_forced(sim: SimulatedScan) -> None:
    fitted = fit_reference_version(PROFILE, [(sim.scan, sim.labels)], cfg=ALPHA, fused=FUSED,
                                   classifier="modes")
    assert _profile(fitted.files).classifier == "modes"
    assert fitted.report["classifier_selection"]["criterion"] == "requested by the caller"
    paper_only = fit_reference_version(PROFILE, [(sim.scan, sim.labels)], cfg=ALPHA,
                                       fused=None)
    assert FUSED_FILE not in paper_only.files
    assert _profile(paper_only.files).classifier == "modes"


def test_selection_rule() -> None:
    val = {"m": {"paper_protocol": {"miou": 40.0}, "all_ranges": {"miou": 30.0}},
           "f": {"paper_protocol": {"miou": 60.0}, "all_ranges": {"miou": 58.0}}}
    assert _select_classifier(val, "m", "f", "auto")["selected"] == "fused"
    assert _select_classifier(val, "f", "m", "auto")["selected"] == "modes"
    tie = {"m": val["m"], "f": {"paper_protocol": {"miou": 40.0}}}
    assert _select_classifier(tie, "m", "f", "auto")["selected"] == "modes"
    assert _select_classifier(val, "m", "f", "modes")["selected"] == "modes"
    assert _select_classifier(val, "m", "missing", "auto")["selected"] == "modes"


def test_refit_fused_produces_a_loadable_version(
    reference: FittedVersion, sim: SimulatedScan
) -> None:
    other = simulate(default_scene(), cols=1024, gain=OUSTER_LIKE_GAIN, noise_range_m=0.02,
                     seed=7)
    fitted = refit_fused(reference.files, [(other.scan, other.labels)], sources=["sim 7"],
                         cfg=FUSED, classifier="fused")
    assert fitted.files[FUSED_FILE] != reference.files[FUSED_FILE]
    for name in ("alpha.onnx", "modes.json"):
        assert fitted.files[name] == reference.files[name]
    assert _profile(fitted.files).classifier == "fused"
    assert fitted.summary["classifier"] == "fused"
    assert set(fitted.summary["class_ids"]) == set(PAPER_CLASSES.values())
    val = fitted.report["validation"]
    assert {"fused", "fused_smoothed", "base_mode_table"} <= set(val)
    assert fitted.report["fused_model"]["training_rows"]["grass"] > 0
    seg = Segmenter.from_files(fitted.files)
    res = seg.segment(sim.scan)
    assert np.all(res.labels[res.features.valid] != 0)
    auto = refit_fused(reference.files, [(other.scan, other.labels)])
    sel = auto.report["classifier_selection"]
    assert _profile(auto.files).classifier == sel["selected"]
    # without a configuration the refit reuses the base model's (from its manifest)
    assert auto.report["fused_model"]["training"] == FUSED.to_dict()


def test_refit_modes_keeps_the_base_classifier_kind(
    reference: FittedVersion, sim: SimulatedScan
) -> None:
    base = dict(reference.files)
    base[PROFILE_FILE] = _profile(base).model_copy(
        update={"classifier": "fused"}).model_dump_json().encode()
    fitted = refit_modes(base, [(sim.scan, sim.labels)])
    assert _profile(fitted.files).classifier == "fused"
    assert fitted.files[FUSED_FILE] == base[FUSED_FILE]
    assert fitted.summary["classifier"] == "fused"
    Segmenter.from_files(fitted.files)


def test_fused_beats_the_mode_table_on_rellis(rellis_os1: tuple[Path, Path]) -> None:
    scan_path, label_path = rellis_os1
    scan = read_scan(scan_path)
    labels = read_labels(label_path, n_points=len(scan))
    data = prepare(PROFILE, [(scan, labels)], [scan_path.name])
    cfg = FusedConfig(hidden=(16,), epochs=10, max_rows_per_class=6000)
    val = validate_folds(data, PROFILE, None, fixed_alpha=GeometricAlpha())
    val |= fit_fused_streaming(FusedPlan(PROFILE, None, cfg, BLOCKS),
                               uploaded_items([(scan, labels)]), final=False).validation
    modes = val["alpha_model"]["paper_protocol"]["miou"]
    fused = val["fused_smoothed"]["paper_protocol"]["miou"]
    # held-out blocks (the shipped config validates at 38.6 against 14.3: report.json)
    assert fused > modes + 15, (fused, modes)
    assert val["fused_smoothed"]["all_ranges"]["miou"] > val["alpha_model"]["all_ranges"]["miou"]
    # all-labelled scores every labelled return beyond 6 m, concrete and fence included
    paper_pts = val["fused_smoothed"]["paper_protocol"]["points"]
    assert val["fused_smoothed"]["all_labelled"]["points"] == int(
        np.sum((semantic_ids(labels) != 0) & (data[0].features.rng > 6.0)))
    assert val["fused_smoothed"]["all_labelled"]["points"] > paper_pts + 15000
