"""Report fixtures: one small real fit on the simulator (α network, mode table, spatial folds),
its plot data collected the way the fit records it, and a Q(r) refit on a simulated pair.

Built once per session (a few seconds); every test reads them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.fitting.labelled import LabelledScan, prepare, reflectivity
from app.fitting.metrics import confusion_matrix, eval_mask
from app.fitting.profile_fit import AlphaConfig, FittedVersion, fit_reference_version
from app.fitting.refit import refit_q
from app.pipeline.alpha import AlphaModel
from app.pipeline.segmenter import Segmenter
from app.profiles import PAPER_CLASSES, SensorProfile, builtin_profiles
from app.reports.content import VersionContent
from app.reports.plots import Plot, render_plots
from app.reports.stats import collect_plot_data
from app.scan import Scan
from app.store import ModelStore
from tests.api.helpers import OUSTER, VELODYNE, build_store
from tests.simulator import OUSTER_LIKE_GAIN, default_scene, simulate, unorganised

#: The α settings of the small fit (recorded in the report; short training keeps tests fast).
CFG = AlphaConfig(epochs=10, hidden=(16, 16))
#: Constant Ouster/Velodyne gain ratio of the simulated pair (Velodyne = Ouster / 4).
Q_TRUE = 4.0


@dataclass
class SmallFit:
    profile: SensorProfile
    scan: Scan
    labels: np.ndarray
    fitted: FittedVersion
    data: list[LabelledScan]
    rhos: list[np.ndarray]
    alpha: AlphaModel
    plot_data: dict[str, Any]
    confusion: np.ndarray
    #: The version's files with the plot data in report.json (what a wired fit publishes).
    files: dict[str, bytes]


@pytest.fixture(scope="session")
def small_fit() -> SmallFit:
    profile = builtin_profiles()[OUSTER]
    sim = simulate(default_scene(), rows=64, cols=1024, gain=OUSTER_LIKE_GAIN, quantize=True,
                   noise_intensity=0.05, scale=65535.0)
    pairs = [(sim.scan, sim.labels)]
    fitted = fit_reference_version(profile, pairs, cfg=CFG)
    # Exactly what fit_reference_version fits the mode table from: features with geometric α,
    # ρ̂ with the trained network (here its ONNX export, which computes the same float32 math).
    data = prepare(profile, pairs)
    alpha = AlphaModel.from_bytes(fitted.files["alpha.onnx"])
    alpha_max = float(np.deg2rad(profile.alpha_max_deg))
    rhos = [reflectivity(d.features, alpha, alpha_max) for d in data]
    # A confusion matrix to draw (in-sample here; the fit records its fold confusion).
    pred = Segmenter.from_files(fitted.files).segment(sim.scan)
    m = eval_mask(sim.labels, pred.features.rng, 6.0)
    conf = confusion_matrix(sim.labels[m], pred.labels[m], list(PAPER_CLASSES.values()))
    pd = collect_plot_data(data, rhos, alpha_model=alpha, confusion={"in-sample": conf},
                           alpha_bin_width_m=CFG.bin_width_m, alpha_min_range_m=CFG.min_range_m,
                           alpha_max_range_m=CFG.max_range_m)
    import json

    report = dict(fitted.report) | {"plots": pd}
    files = dict(fitted.files) | {"report.json": json.dumps(report).encode()}
    return SmallFit(profile, sim.scan, sim.labels, fitted, data, rhos, alpha, pd, conf, files)


@pytest.fixture(scope="session")
def content(small_fit: SmallFit) -> VersionContent:
    return VersionContent.from_files(OUSTER, 1, small_fit.files, active=True, versions=[1])


@pytest.fixture(scope="session")
def plots(content: VersionContent) -> dict[str, Plot]:
    return {p.key: p for p in render_plots(content)}


@pytest.fixture(scope="session")
def fixture_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_store(tmp_path_factory.mktemp("reports-store") / "store")


@pytest.fixture(scope="session")
def q_fit(fixture_store: Path) -> FittedVersion:
    """Q(r) refitted from a simulated Ouster scan and a Velodyne-like scan of the same scene."""
    store = ModelStore(fixture_store)
    os_sim = simulate(default_scene(), rows=64, cols=2048, gain=OUSTER_LIKE_GAIN, quantize=True)
    vel = unorganised(simulate(default_scene(), rows=32, cols=1024, gain=OUSTER_LIKE_GAIN))
    vel_i = np.clip(np.round(vel.scan.intensity / Q_TRUE), 0, 255).astype(np.float32)
    vel_scan = Scan(vel.scan.xyz, vel_i)
    return refit_q(store.verify(VELODYNE, 1), store.verify(OUSTER, 1),
                   [(os_sim.scan, os_sim.labels, vel_scan, vel.labels)])
