"""The fitting half of the ``lidarseg`` command: ``eval``, ``fit store|modes|fused|q`` and
``transfer-labels`` (SPEC "Python package and CLI"; exit status and errors as in
:mod:`app.cli`, which adds these sub-commands with :func:`add_fit_parsers`).

``fit ... --report DIR`` writes the new version's calibration report (``index.html`` + PNGs,
:mod:`app.reports`); fits over many scans show progress bars on stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import InvalidParameter


# The shared command helpers live in app.cli, which imports this module: looked up when called.
def _service(store: str | None) -> Any:
    from app.cli import _service as service

    return service(store)


def _progress(*args: Any, **kwargs: Any) -> Any:
    from app.cli import _progress as progress

    return progress(*args, **kwargs)


def _output_folder(path: Path, what: str, hint: str = "") -> Path:
    from app.cli import output_folder

    return output_folder(path, what, hint)


def _finite(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN: an IoU of a class with no scored point) as
    None and numpy scalars / arrays as plain Python values: what strict JSON can hold."""
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def dumps_strict(obj: Any, **kwargs: Any) -> str:
    """``obj`` as strict JSON (RFC 8259: no NaN / Infinity tokens, which ``json.loads`` of
    most other languages refuses): non-finite numbers become null; ``allow_nan=False`` makes
    any that slip through an error rather than invalid output."""
    return json.dumps(_finite(obj), allow_nan=False, **kwargs)


def cmd_eval(args: argparse.Namespace) -> int:
    from app.fitting.evaluate import evaluate_files

    if len(args.scan) != len(args.labels):
        raise InvalidParameter("give one --labels for every --scan, in the same order")
    min_range = None if args.all_ranges else args.min_range
    svc = _service(args.store)
    protocol = "semantickitti" if args.ontology == "semantickitti" else (
        "all-labelled" if args.all_labelled else "paper")
    result = evaluate_files(
        svc, args.sensor, list(zip(args.scan, args.labels, strict=True)), min_range_m=min_range,
        protocol=protocol,
    )
    if args.json:
        print(dumps_strict(result))
    else:
        print(
            f"sensor {result['sensor']} version {result['profile_version']}, "
            f"{result['points']} points, min range {min_range}"
        )
        for name, iou in result["iou"].items():
            print(f"  {name:10s} {iou if iou is not None else float('nan'):6.2f}")
        miou = result["miou"]
        print(f"  {'mIoU':8s} {miou if miou is not None else float('nan'):6.2f}")
    return 0


def _fold_miou(report: dict[str, Any]) -> str:
    """The paper-protocol held-out-block mIoU(s) of a fit report, for the summary line."""
    val = report.get("validation")
    if not isinstance(val, dict):
        return "no validation"
    parts = []
    if isinstance(val.get("paper_protocol"), dict):
        parts.append(f"mIoU {val['paper_protocol'].get('miou')}")
    for name, entry in val.items():
        if isinstance(entry, dict) and isinstance(entry.get("paper_protocol"), dict):
            parts.append(f"{name} mIoU {entry['paper_protocol'].get('miou')}")
    return ("held-out blocks (paper protocol): " + ", ".join(parts) if parts
            else "no validation")


def _write_report(store: Any, name: str, version: int, directory: Path,
                  pairs: Sequence[tuple[Any, np.ndarray]]) -> Path:
    """Write the calibration report of a published version (index.html + PNGs).

    When the version's report.json holds no plot data, it is recomputed from ``pairs`` (the
    labelled scans of the fit) with the version's own pipeline.
    """
    from app.reports.content import VersionContent
    from app.reports.html import write_report
    from app.reports.stats import plot_data_for_version

    files = store.verify(name, version)
    report = json.loads(files["report.json"])
    plot_data = None
    if not isinstance(report.get("plots"), dict) and pairs:
        plot_data = plot_data_for_version(
            files, pairs,
            progress=lambda items: _progress(list(items), "report", enabled=len(pairs) > 1),
        )
    content = VersionContent.from_files(name, version, files, plot_data=plot_data,
                                        active=store.active_version(name) == version,
                                        versions=store.versions(name))
    index = write_report(directory, content)
    print(f"report of {name} version {version}: {index}", file=sys.stderr)
    return index


def _store_report_pairs(data: Path) -> dict[str, list[tuple[Any, np.ndarray]]]:
    """The labelled scans ``fit store`` fits each default profile from (labels transferred)."""
    from app.fitting import build_store
    from app.fitting.transfer import load_rigid_transform, transfer_labels
    from app.formats import read_scan, semantic_ids

    (os_scan, os_labels), = build_store.load_pairs(
        [(str(data / build_store.OS1_SCAN), str(data / build_store.OS1_LABELS))])
    vel_scan = read_scan(data / build_store.VLP_SCAN)
    rotation, translation = load_rigid_transform(data / build_store.VEL2OS1)
    vel_labels = transfer_labels(os_scan.xyz, semantic_ids(os_labels), vel_scan.xyz, rotation,
                                 translation, max_distance_m=build_store.TRANSFER_MAX_DISTANCE_M)
    return {"ouster-os1-64": [(os_scan, os_labels)], "velodyne-vlp32c": [(vel_scan, vel_labels)]}


def _report_index(directory: Path, entries: Sequence[tuple[str, int]]) -> Path:
    """DIR/index.html linking the per-profile reports of ``fit store``."""
    import html

    items = "".join(f'<li><a href="{html.escape(n)}/index.html">{html.escape(n)} version {v}'
                    "</a></li>" for n, v in entries)
    index = directory / "index.html"
    index.write_text("<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\">"
                     "<title>lidarseg calibration reports</title></head><body>"
                     f"<h1>Calibration reports</h1><ul>{items}</ul></body></html>",
                     encoding="utf-8")
    return index


def _fit_items(args: argparse.Namespace) -> list[Any]:
    """Scan items of ``--scan``/``--labels`` pairs and ``--scans-dir`` (read where featurised)."""
    from app.fitting.scans import ScanItem, folder_items

    scans, labels = args.scan or [], args.labels or []
    if len(scans) != len(labels):
        raise InvalidParameter("give one --labels for every --scan, in the same order")
    items = [ScanItem(s, "command line", s, lab) for s, lab in zip(scans, labels, strict=True)]
    if args.scans_dir:
        items += folder_items(Path(args.scans_dir),
                              Path(args.labels_dir) if args.labels_dir else None)
    if not items:
        raise InvalidParameter("give --scan/--labels pairs or --scans-dir DIR")
    return items


def _fit_cache(args: argparse.Namespace) -> Any:
    from app.fitting.fit_cache import FitCache

    if args.no_cache:
        return None
    what = ("--cache-dir" if args.cache_dir else "the fit cache $LIDARSEG_FIT_CACHE"
            if os.environ.get("LIDARSEG_FIT_CACHE") else "the fit cache")
    root = args.cache_dir or os.environ.get("LIDARSEG_FIT_CACHE") or str(
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lidarseg" / "fit")
    # Checked before the fit: the cache is first written after a scan's work is done.
    return FitCache(_output_folder(Path(root), what,
                                   "; give --cache-dir DIR (a writable folder) or --no-cache"))


def _fit_streamed(args: argparse.Namespace, report_dir: Path | None, t0: float) -> int:
    """``fit modes`` / ``fit fused``: streamed scan by scan (bounded memory), on Dask with
    --workers or --scheduler, resumable through the fit cache."""
    from app.fitting.cluster import make_mapper
    from app.fitting.scans import LoadedPairs

    items = _fit_items(args)
    cache = _fit_cache(args)
    svc = _service(args.store)
    mapper = make_mapper(args.workers, args.scheduler)
    try:
        what = "mode table" if args.fit_cmd == "modes" else "fused classifier"
        refit = svc.calibrate_modes if args.fit_cmd == "modes" else svc.calibrate_fused
        print(f"fitting the {args.sensor} {what} on {len(items)} scans "
              f"({mapper.description}"
              + (f", cache {cache.root}" if cache is not None else ", no cache") + ")",
              file=sys.stderr)
        result = refit(
            args.sensor, [], activate=args.activate, ontology=args.ontology, items=items,
            mapper=mapper, cache=cache, skip_bad=args.skip_bad,
            progress=lambda it, n, what: _progress(it, what, total=n))
    finally:
        mapper.close()
    skipped = result.get("skipped") or []
    print(f"published {args.sensor} version {result['version']} "
          f"({'active' if result['active'] else 'not active'}) from {result['scans']} scans"
          + (f" ({len(skipped)} skipped: {', '.join(skipped[:3])})" if skipped else "")
          + f" in {time.perf_counter() - t0:.1f} s"
          + (f", {cache.hits} per-scan results reused from the cache" if cache is not None
             and cache.hits else "")
          + f"; {_fold_miou(result['report'])}", file=sys.stderr)
    if report_dir is not None:
        good = [it for it in items if it.name not in set(skipped)]
        _write_report(svc.store, args.sensor, int(result["version"]), report_dir,
                      LoadedPairs(good))
    print(dumps_strict(result, indent=2, default=float))
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from app.fitting import build_store

    report_dir = Path(args.report) if getattr(args, "report", None) else None
    if report_dir is not None:
        # Before the fit: a report that cannot be written once the version is published
        # failed the command with the new version already in the store.
        _output_folder(report_dir, "--report", " (the report is a folder: index.html + PNGs)")
    t0 = time.perf_counter()
    if args.fit_cmd == "store":
        from app.cli import _store

        store_root = _store(args.store)
        result = build_store.build(Path(args.data), store_root, activate=not args.no_activate)
        fitted = ", ".join(f"{n} version {r['version']}" for n, r in result.items())
        print(f"fitted {fitted} in {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        if report_dir is not None:
            from app.store import ModelStore

            store = ModelStore(store_root)
            by_profile = _store_report_pairs(Path(args.data))
            for name, r in result.items():
                _write_report(store, name, int(r["version"]), report_dir / name,
                              by_profile.get(name, []))
            _report_index(report_dir, [(n, int(r["version"])) for n, r in result.items()])
    elif args.fit_cmd in ("modes", "fused"):
        return _fit_streamed(args, report_dir, t0)
    else:
        svc = _service(args.store)
        sets = build_store.load_q_sets(
            args.ouster_scan, args.ouster_labels, args.velodyne_scan, args.velodyne_labels
        )
        result = svc.calibrate_q(args.sensor, sets, activate=args.activate)
        print(f"published {args.sensor} version {result['version']} "
              f"({'active' if result['active'] else 'not active'}) from {len(sets)} scan sets "
              f"in {time.perf_counter() - t0:.1f} s; {_fold_miou(result['report'])}",
              file=sys.stderr)
        if report_dir is not None:
            _write_report(svc.store, args.sensor, int(result["version"]), report_dir,
                          [(s[2], s[3]) for s in sets])
    print(dumps_strict(result, indent=2, default=float))
    return 0


def cmd_transfer(args: argparse.Namespace) -> int:
    from app.fitting.transfer import load_rigid_transform, transfer_labels
    from app.formats import read_labels, read_scan, semantic_ids, write_labels

    src = read_scan(args.from_scan)
    src_labels = semantic_ids(read_labels(args.from_labels, n_points=len(src)))
    dst = read_scan(args.to_scan)
    rotation, translation = load_rigid_transform(args.transform)
    labels = transfer_labels(
        src.xyz, src_labels, dst.xyz, rotation, translation, max_distance_m=args.max_distance
    )
    write_labels(args.out, labels)
    n = int((labels != 0).sum())
    print(
        f"labelled {n} of {len(labels)} points (max distance {args.max_distance} m)",
        file=sys.stderr,
    )
    return 0


def _labelled_scan_args(f: argparse.ArgumentParser) -> None:
    f.add_argument("--sensor", required=True)
    f.add_argument("--scan", action="append")
    f.add_argument("--labels", action="append")
    f.add_argument("--scans-dir", metavar="DIR",
                   help="fit on every scan in DIR with its <name>.label beside it")
    f.add_argument("--labels-dir", metavar="DIR", help="where the .label files of --scans-dir are")
    f.add_argument("--activate", action="store_true")
    f.add_argument("--store", default=None)
    f.add_argument("--report", metavar="DIR",
                   help="write the new version's calibration report (index.html + PNGs)")


def add_fit_parsers(sub: Any) -> None:
    """The ``eval``, ``fit`` and ``transfer-labels`` sub-commands on ``sub`` (the
    ``add_subparsers`` object of the ``lidarseg`` parser)."""
    from app.cli import finite_float  # app.cli imports this module: looked up when called

    s = sub.add_parser("eval", help="per-class IoU against labels (paper protocol)")
    s.add_argument("--sensor", required=True)
    s.add_argument("--scan", action="append", required=True)
    s.add_argument("--labels", action="append", required=True)
    s.add_argument("--min-range", type=finite_float(0.0), default=6.0, metavar="METRES")
    s.add_argument("--all-ranges", action="store_true")
    s.add_argument("--all-labelled", action="store_true",
                   help="score every labelled point: another class predicted as one of the "
                   "five is a false positive of it")
    s.add_argument("--ontology", choices=("rellis", "semantickitti"), default="rellis",
                   help="the label files' ids (semantickitti: terrain/vegetation/person groups, "
                   "every range)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--store", default=None)
    s.set_defaults(func=cmd_eval)

    s = sub.add_parser("fit", help="refit profile parts from labelled scans")
    fit = s.add_subparsers(dest="fit_cmd", required=True)
    f = fit.add_parser("store", help="fit every default profile from the shared data")
    f.add_argument("--data", default="../shared/data")
    f.add_argument("--store", default=None)
    f.add_argument("--no-activate", action="store_true")
    f.add_argument("--report", metavar="DIR",
                   help="write each profile's calibration report to DIR/<profile>/index.html")
    for kind, what in (("modes", "a mode table"),
                       ("fused", "the fused intensity+geometry classifier")):
        f = fit.add_parser(kind, help=f"refit {what} (new version)")
        _labelled_scan_args(f)
        f.add_argument("--ontology", choices=("rellis", "semantickitti"), default="rellis",
                       help="the label files' ids (semantickitti: mapped to RELLIS-3D ids)")
        f.add_argument("--workers", type=int, default=None, metavar="N",
                       help="featurise on a local Dask cluster of N worker processes "
                       "(default: in this process)")
        f.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help="featurise on an existing Dask cluster (its workers need "
                       "lidarseg installed and the scan files at the same paths)")
        f.add_argument("--cache-dir", default=None, metavar="DIR",
                       help="per-scan results kept for a restarted fit (default "
                       "$LIDARSEG_FIT_CACHE or ~/.cache/lidarseg/fit)")
        f.add_argument("--no-cache", action="store_true",
                       help="keep no per-scan results (a restarted fit starts over)")
        f.add_argument("--skip-bad", action="store_true",
                       help="leave out scans that cannot be read or whose labels do not "
                       "fit (listed in the report) instead of stopping with exit 2")
    f = fit.add_parser("q", help="refit Q(r) of a Velodyne profile (new version)")
    f.add_argument("--sensor", default="velodyne-vlp32c")
    f.add_argument("--ouster-scan", action="append", required=True)
    f.add_argument("--ouster-labels", action="append", required=True)
    f.add_argument("--velodyne-scan", action="append", required=True)
    f.add_argument("--velodyne-labels", action="append", required=True)
    f.add_argument("--activate", action="store_true")
    f.add_argument("--store", default=None)
    f.add_argument("--report", metavar="DIR",
                   help="write the new version's calibration report (index.html + PNGs)")
    s.set_defaults(func=cmd_fit)

    s = sub.add_parser("transfer-labels", help="label a scan of another sensor by rigid transform")
    s.add_argument("--from-scan", required=True)
    s.add_argument("--from-labels", required=True)
    s.add_argument("--to-scan", required=True)
    s.add_argument("--transform", required=True)
    s.add_argument("--out", required=True)
    s.add_argument("--max-distance", type=finite_float(0.0, inclusive=False), default=0.5,
                   metavar="METRES")
    s.set_defaults(func=cmd_transfer)

