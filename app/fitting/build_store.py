"""``make model-store``: fit every default profile from ../shared/data with the project's code.

    python -m app.fitting.build_store --data ../shared/data --store model_store [--workers N]

The fits run on a Dask ``LocalCluster`` of ``--workers`` single-threaded processes (default:
the usable cores; 1: in this process). Every fit is seeded and single-threaded, so the store's
bytes do not depend on N (on 2 cores: 19 min 57 s with 2 workers, 43.5 min in one process;
with one network per fused model instead of three, 6 min 55 s and 14 min 54 s).

Three labelled recordings, three sensors:

* RELLIS-3D ``os1/000001`` (Ouster OS1-64, off-road, RELLIS-3D ids) -> ``ouster-os1-64``:
  α network + mode table + fused model.
* RELLIS-3D ``vlp32c/vel000104`` (Velodyne VLP-32C, the same scene; no labels of its own: the
  Ouster labels transferred through ``vel2os1.yaml``) -> ``velodyne-vlp32c``: Q(r) from the
  paired scans (paper §3.1), α model and mode table of the Ouster version, a fused model
  fitted on the transferred labels.
* SemanticKITTI ``seq00/00000{0,1,2}`` (Velodyne HDL-64E, urban, SemanticKITTI ids mapped by
  :mod:`app.datasets.semantickitti`; three consecutive frames = one recording) ->
  ``velodyne-hdl64e``: Q(r) fitted like the VLP-32C's but from the class maxima of grass and
  tree on *different* scenes (KITTI terrain/vegetation against RELLIS grass/tree: there is no
  paired scene), α model and mode table of the Ouster version, a fused model fitted on the
  KITTI labels.

Every fit is validated on held-out blocks of its own recording (``validation``). Then every
fused model is run, as it ships, on the *other* recordings through their own profiles'
physics (``held_out_recordings``: another recording and, here, always another sensor), and
pooling another sensor's recording into a profile's training data is measured on the
held-out blocks (``pooled_training``): pooled only where it helps there. Before that, each
fused model is refitted without its coarse copies (``coarse_copies_selection``): shipped
without them where they cost held-out-block accuracy or gain nothing at coarser sampling.
Each run publishes new versions (never edits old ones).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.datasets import semantickitti
from app.errors import BadInput, InvalidParameter, LidarSegError
from app.fitting.cluster import InProcessMapper, ScanMapper, make_mapper
from app.fitting.fused_train import FusedConfig
from app.fitting.labelled import LabelledScan, point_features, prepare
from app.fitting.profile_fit import (
    DEFAULT_FUSED,
    STORE_MEMBERS,
    FittedVersion,
    fit_reference_version,
)
from app.fitting.protocols import ProtocolScorers
from app.fitting.qr import QFitter
from app.fitting.refit import refit_fused, refit_q
from app.fitting.transfer import load_rigid_transform, transfer_labels
from app.formats import read_labels, read_scan, semantic_ids
from app.pipeline.features import TRANSFERABLE_FEATURES, FeatureParams
from app.pipeline.segmenter import FUSED_FILE, PROFILE_FILE, REPORT_FILE, Segmenter
from app.profiles import SensorProfile, builtin_profiles
from app.scan import Scan
from app.store import ModelStore

OS1_SCAN = "rellis3d/os1/000001.bin"
OS1_LABELS = "rellis3d/os1/000001.label"
VLP_SCAN = "rellis3d/vlp32c/vel000104.bin"
VEL2OS1 = "rellis3d/vel2os1.yaml"
KITTI_FRAMES = tuple(f"semantickitti/seq00/00000{i}" for i in range(3))
TRANSFER_MAX_DISTANCE_M = 0.5
#: The Velodyne fused models: windows of the scan's projection into 1024 azimuth bins x its
#: beams (measured on the VLP-32C's transferred labels, earlier interleaved-sector protocol:
#: 1024 bins 49.5 mIoU, 512 bins 46.1; k-nearest-neighbour windows 50.6 but ~140 ms of KD-tree
#: search per 37k-point scan against ~7 ms for the projection).
VELODYNE_FUSED = FusedConfig(params=FeatureParams(target_cols=1024), members=STORE_MEMBERS)
#: The HDL-64E's: the same windows on every transferable feature (see
#: ``app.pipeline.features.TRANSFERABLE_FEATURES`` for the measurement).
HDL64E_FUSED = FusedConfig(features=TRANSFERABLE_FEATURES,
                           params=FeatureParams(target_cols=1024), members=STORE_MEMBERS)
def kitti_q_fitter() -> QFitter:
    """Q(r) of the HDL-64E from unpaired scenes: the two classes both datasets have (RELLIS
    grass and tree, KITTI terrain and vegetation/trunk), 6-40 m (KITTI has few returns of
    either class beyond), degree 4."""
    return QFitter(degree=4, classes={"grass": 3, "tree": 4}, r_min=6.0, r_max=40.0)


@dataclass
class LabelledRecording:
    """One labelled recording, prepared by its own sensor's profile (for the scores across
    recordings and the pooled fits)."""

    name: str
    data: list[LabelledScan]


def load_pairs(files: Sequence[tuple[str, str]]) -> list[tuple[Scan, np.ndarray]]:
    """Read (scan, labels) file pairs; label counts are checked against point counts."""
    out = []
    for scan_path, label_path in files:
        scan = read_scan(scan_path)
        out.append((scan, read_labels(label_path, n_points=len(scan))))
    return out


def load_q_sets(
    os_scans: Sequence[str], os_labels: Sequence[str], vel_scans: Sequence[str],
    vel_labels: Sequence[str],
) -> list[tuple[Scan, np.ndarray, Scan, np.ndarray]]:
    if not (len(os_scans) == len(os_labels) == len(vel_scans) == len(vel_labels)):
        raise BadInput("give the same number of --ouster-scan, --ouster-labels, "
                       "--velodyne-scan and --velodyne-labels")
    sets = []
    for a, b, c, d in zip(os_scans, os_labels, vel_scans, vel_labels, strict=True):
        (s1, l1), (s2, l2) = load_pairs([(a, b), (c, d)])
        sets.append((s1, l1, s2, l2))
    return sets


def score_model_on(
    model_files: dict[str, bytes], target_files: dict[str, bytes], rec: LabelledRecording,
) -> dict[str, Any]:
    """Scores of the fused model of ``model_files`` (with its own ``min_confidence``) run on
    every scan of ``rec`` through the profile of ``target_files`` (its Q(r), normals, range
    limits): what a user of that sensor would get from the model as it ships."""
    source = SensorProfile.model_validate_json(model_files[PROFILE_FILE])
    files = dict(target_files)
    files.pop("checksums.json", None)
    files[FUSED_FILE] = model_files[FUSED_FILE]
    profile = SensorProfile.model_validate_json(files[PROFILE_FILE])
    files[PROFILE_FILE] = profile.model_copy(update={
        "classifier": "fused", "min_confidence": source.min_confidence,
    }).model_dump_json().encode()
    seg = Segmenter.from_files(files)
    scorer = ProtocolScorers(profile.near_range_m, rec.data[0].truth is not None)
    for d in rec.data:
        res = seg.segment(d.scan)
        scorer.add(d.labels, res.labels, res.features.rng, truth=d.truth)
    out = scorer.result()
    for entry in out.values():
        entry.pop("confusion", None)
    return out


def build(data: Path, store_root: Path, *, activate: bool = True,
          mapper: ScanMapper | None = None) -> dict[str, Any]:
    """Fit and publish the three default profiles; returns what was published.

    ``mapper``: where the fused fits' per-scan work and fold models run (default in this
    process). The models do not depend on it: every fit is single-threaded and seeded.
    """
    mapper = mapper or InProcessMapper()
    kitti_files = [(f"{f}.bin", f"{f}.label") for f in KITTI_FRAMES]
    for rel in (OS1_SCAN, OS1_LABELS, VLP_SCAN, VEL2OS1, *(p for f in kitti_files for p in f)):
        if not (data / rel).exists():
            raise BadInput(f"missing {data / rel}: point --data at the shared data folder")
    profiles = builtin_profiles()
    ouster, velodyne, hdl = (profiles[n] for n in
                             ("ouster-os1-64", "velodyne-vlp32c", "velodyne-hdl64e"))

    # --- Ouster OS1-64: the reference profile, from its own recording.
    (os_scan, os_labels), = load_pairs([(str(data / OS1_SCAN), str(data / OS1_LABELS))])
    os_fit = fit_reference_version(ouster, [(os_scan, os_labels)], sources=[OS1_SCAN],
                                   interleaved=True, mapper=mapper)
    os_files = dict(os_fit.files)

    # --- Velodyne VLP-32C: Q(r) on the paired scans, fused model on the transferred labels.
    vel_scan = read_scan(data / VLP_SCAN)
    rotation, translation = load_rigid_transform(data / VEL2OS1)
    vel_labels = transfer_labels(os_scan.xyz, semantic_ids(os_labels), vel_scan.xyz, rotation,
                                 translation, max_distance_m=TRANSFER_MAX_DISTANCE_M)
    source = (f"{OS1_SCAN} + {VLP_SCAN} (labels transferred via {VEL2OS1}, "
              f"max {TRANSFER_MAX_DISTANCE_M} m)")
    q_fit = refit_q({PROFILE_FILE: velodyne.model_dump_json(indent=2).encode()}, os_files,
                    [(os_scan, os_labels, vel_scan, vel_labels)], sources=[source],
                    take_reference_parts=True)
    vel_fit = refit_fused(q_fit.files, [(vel_scan, vel_labels)], sources=[source],
                          cfg=VELODYNE_FUSED, mapper=mapper)
    vel_fit.report = q_fit.report | {
        k: vel_fit.report[k] for k in ("fused_model", "classifier_selection",
                                       "min_confidence_selection", "validation")
    }
    vel_fit.report["kind"] = (str(q_fit.report["kind"])
                              + " + fused model fitted on the transferred labels")
    vel_fit.report["transferred_labels"] = int((vel_labels != 0).sum())

    # --- Velodyne HDL-64E: Q(r) from class maxima of unpaired scenes, fused on KITTI labels.
    kitti = load_pairs([(str(data / s), str(data / lab)) for s, lab in kitti_files])
    kitti_rellis = [(s, semantickitti.to_rellis(semantic_ids(lab))) for s, lab in kitti]
    q_sets = [(os_scan, os_labels, s, lab) for s, lab in kitti_rellis]
    kq_fit = refit_q({PROFILE_FILE: hdl.model_dump_json(indent=2).encode()}, os_files, q_sets,
                     sources=[f"{OS1_SCAN} (grass, tree) + {s} (terrain, vegetation, trunk)"
                              for s, _ in kitti_files],
                     take_reference_parts=True, fitter=kitti_q_fitter(), paired=False)
    kitti_sources = [f"{s} (SemanticKITTI ids mapped to RELLIS-3D)" for s, _ in kitti_files]
    hdl_fit = refit_fused(kq_fit.files, kitti, sources=kitti_sources, cfg=HDL64E_FUSED,
                          ontology="semantickitti", mapper=mapper)
    hdl_fit.report = kq_fit.report | {
        k: hdl_fit.report[k] for k in ("fused_model", "classifier_selection",
                                       "min_confidence_selection", "validation")
    }
    hdl_fit.report["kind"] = (str(kq_fit.report["kind"])
                              + " + fused model fitted on the SemanticKITTI labels")
    hdl_fit.report["ontology_map"] = {
        f"{k} {semantickitti.NAMES[k]}": v for k, v in semantickitti.TO_RELLIS.items()
    }

    # --- Across recordings and sensors: every model on every other labelled recording.
    recordings = {
        ouster.name: LabelledRecording("RELLIS-3D os1/000001 (Ouster OS1-64)",
                                       prepare(ouster, [(os_scan, os_labels)], [OS1_SCAN])),
        velodyne.name: LabelledRecording(
            "RELLIS-3D vlp32c/vel000104 (VLP-32C, transferred labels)",
            prepare(velodyne, [(vel_scan, vel_labels)], [source],
                    q=Segmenter.from_files(vel_fit.files).q)),
        hdl.name: LabelledRecording("SemanticKITTI seq00 frames 0-2 (HDL-64E)",
                                    prepare(hdl, kitti, kitti_sources,
                                            q=Segmenter.from_files(hdl_fit.files).q,
                                            ontology="semantickitti")),
    }
    fits = {ouster.name: os_fit, velodyne.name: vel_fit, hdl.name: hdl_fit}
    uploads = {
        ouster.name: Upload([(os_scan, os_labels)], [OS1_SCAN], "rellis", DEFAULT_FUSED),
        velodyne.name: Upload([(vel_scan, vel_labels)], [source], "rellis", VELODYNE_FUSED),
        hdl.name: Upload(list(kitti), kitti_sources, "semantickitti", HDL64E_FUSED),
    }
    _select_coarse_copies(fits, uploads, mapper)
    # The VLP-32C's labels are the Ouster scan's, transferred: never pooled with it.
    _pooled(fits, recordings, {k: v for k, v in uploads.items() if k != velodyne.name}, mapper)
    for name, fit in fits.items():  # after pooling: the held-out recordings of what ships
        fit.report["held_out_recordings"] = {
            "computed_on": "held-out recordings: the model as it ships run on each other "
            "labelled recording (another sensor) through that sensor's profile (its Q(r), "
            "normals and range limits); no point of the target recording was seen by the fit",
            **{rec.name: score_model_on(fit.files, fits[other].files, rec)
               for other, rec in recordings.items() if other != name},
        }

    store = ModelStore(store_root)
    published: dict[str, Any] = {}
    for name, fit in fits.items():
        files = dict(fit.files)
        files[REPORT_FILE] = json.dumps(fit.report, indent=2, default=float).encode()
        version = store.publish(name, files, activate=activate)
        published[name] = {
            "version": version, "classifier": fit.report["classifier_selection"]["selected"],
            "held_out_blocks": {k: fit.report["validation"]["fused_smoothed"][k]["miou"]
                                for k in fit.report["validation"]["fused_smoothed"]},
        }
    return published


@dataclass
class Upload:
    """What a profile's fused model was fitted on (to refit it with more data)."""

    pairs: list[tuple[Scan, np.ndarray]]
    sources: list[str]
    ontology: str
    cfg: FusedConfig


#: A profile ships its fused model without coarse copies when those lower its held-out-block
#: paper-protocol mIoU by more than this (the one-point rule of the ``min_confidence``
#: selection) or do not raise its mean over the coarser-sampling blocks.
COPIES_MAX_LOSS = 1.0


def _coarser_mean(validation: dict[str, Any]) -> float:
    coarse = validation.get("coarser_sampling") or {}
    scores = [v["paper_protocol"]["miou"] for k, v in coarse.items() if k != "computed_on"]
    return float(np.mean(scores)) if scores else float("nan")


def _paper_miou(validation: dict[str, Any]) -> float:
    return float(validation["fused_smoothed"]["paper_protocol"]["miou"])


def keep_coarse_copies(with_copies: dict[str, Any], without: dict[str, Any]) -> bool:
    """:data:`COPIES_MAX_LOSS`'s rule on two fused validation entries of the same blocks."""
    return (_paper_miou(with_copies) >= _paper_miou(without) - COPIES_MAX_LOSS
            and _coarser_mean(with_copies) > _coarser_mean(without))


def _select_coarse_copies(fits: dict[str, FittedVersion], uploads: dict[str, Upload],
                          mapper: ScanMapper) -> None:
    """Refit each profile's fused model without coarse copies (``FusedConfig.coarse_copies``)
    on the same held-out blocks, ship the better by :data:`COPIES_MAX_LOSS`'s rule and record
    both in the report's ``coarse_copies_selection`` (``uploads[name].cfg`` becomes the
    shipped configuration)."""
    for name, up in uploads.items():
        fit, copies = fits[name], up.cfg.coarse_copies
        if not copies:
            continue
        plain = dataclasses.replace(up.cfg, coarse_copies=())
        other = refit_fused({k: v for k, v in fit.files.items() if k != "checksums.json"},
                            up.pairs, cfg=plain, ontology=up.ontology, sources=up.sources,
                            mapper=mapper)
        own, without = fit.report["validation"], other.report["validation"]
        scores = {label: {"paper_protocol_miou": _paper_miou(v),
                          "coarser_sampling_mean_miou": round(_coarser_mean(v), 2)}
                  for label, v in (("with", own), ("without", without))}
        keep = keep_coarse_copies(own, without)
        if not keep:
            merged = fit.report | {k: other.report[k] for k in (
                "fused_model", "classifier_selection", "min_confidence_selection")}
            merged["validation"] = own | without
            if "validation_interleaved" in merged:
                merged["validation_interleaved"]["note"] = (
                    "computed with the coarse copies, which this version does not ship")
            fits[name] = FittedVersion(other.files, merged)
            up.cfg = plain
        fits[name].report["coarse_copies_selection"] = {
            "computed_on": own["computed_on"],
            "candidates": {f"coarse copies {list(copies)}": scores["with"],
                           "no coarse copies": scores["without"]},
            "shipped": "with the coarse copies" if keep else "without coarse copies",
            "criterion": f"with, unless they lower the held-out-block paper-protocol mIoU by "
            f"more than {COPIES_MAX_LOSS:g} or do not raise the mean over the 2x and 3x "
            "coarser-sampling blocks",
        }


def _pooled(
    fits: dict[str, FittedVersion], recordings: dict[str, LabelledRecording],
    uploads: dict[str, Upload], mapper: ScanMapper,
) -> None:
    """Measure, on each recording's held-out blocks, a fused model whose training data also
    holds every labelled point of the other sensors' recordings, and record it in the report's
    ``pooled_training``. The shipped models stay the unpooled ones unless pooling validates
    better on the held-out paper protocol."""
    for name, up in uploads.items():
        fit = fits[name]
        # The VLP-32C's labels are the Ouster scan's, transferred: never pooled with it.
        others = [r for n, r in recordings.items() if n not in (name, "velodyne-vlp32c")]
        extra = [(d, pf) for rec in others
                 for pf, d in zip(point_features(rec.data, up.cfg), rec.data, strict=True)]
        pooled = refit_fused(
            {k: v for k, v in fit.files.items() if k != "checksums.json"}, up.pairs,
            cfg=up.cfg, ontology=up.ontology, extra=extra, sources=up.sources, mapper=mapper,
        )
        own = fit.report["validation"]["fused_smoothed"]
        more = pooled.report["validation"]["fused_smoothed"]
        better = more["paper_protocol"]["miou"] > own["paper_protocol"]["miou"]
        if better:
            fits[name] = FittedVersion(pooled.files, fit.report | {
                k: pooled.report[k] for k in ("fused_model", "classifier_selection",
                                              "min_confidence_selection", "validation")
            })
        fits[name].report["pooled_training"] = {
            "computed_on": pooled.report["validation"]["computed_on"],
            "added": [rec.name for rec in others],
            "fused_smoothed_miou": {k: {"own_recording_only": own[k]["miou"],
                                        "with_other_recordings": more[k]["miou"]}
                                    for k in own},
            "shipped": "with the other recordings" if better else "own recording only",
            "criterion": "the better held-out-block paper-protocol mIoU",
        }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--store", default="model_store")
    p.add_argument("--no-activate", action="store_true")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes for the fits (a dask LocalCluster; default: the "
                   "cores this process may use; 1: everything in this process). The store's "
                   "bytes do not depend on it")
    args = p.parse_args(argv)
    workers = args.workers if args.workers is not None else len(os.sched_getaffinity(0))
    try:
        if workers < 1:
            raise InvalidParameter(f"--workers must be >= 1, got {workers}")
        mapper = make_mapper(workers if workers > 1 else None)
        try:
            result = build(Path(args.data), Path(args.store), activate=not args.no_activate,
                           mapper=mapper)
        finally:
            mapper.close()
    except LidarSegError as exc:
        print(f"build_store: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
