"""The ``lidarseg`` command (SPEC "Python package and CLI").

Exit status: 0 success, 2 bad usage or bad input (one line on stderr, no traceback), 1 for an
internal failure (also one line; the traceback only with ``--debug``).

Long runs report on stderr: ``segment DIR --out DIR`` (in-process or ``--url`` with
``--concurrency N`` scans in flight) and fits over many scans show tqdm progress bars
(``TQDM_DISABLE=1`` hides them) and end with a summary; a folder run goes on past a file it
cannot label and lists it in the summary. ``fit ... --report DIR`` writes the new version's
calibration report (``index.html`` + PNGs, :mod:`app.reports`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from app.config import Settings
from app.errors import (
    HTTP_STATUS,
    BadInput,
    InvalidParameter,
    LidarSegError,
    is_client_error,
)
from app.profiles import EgoBox
from app.recordings.cli import add_profiles_parser, add_recording_arguments


def _store(arg: str | None) -> Path:
    """--store, else LIDARSEG_STORE, else the repository's model_store/."""
    return Path(arg) if arg else Settings().store


def _service(store: str | None) -> Any:
    from app.service import LidarSegService

    svc = LidarSegService(Settings(store=_store(store)))
    svc.start()
    return svc


def _scan_files(target: Path) -> list[Path]:
    from app.formats import EXTENSIONS

    if target.is_dir():
        files = sorted(p for p in target.iterdir() if p.suffix.lower() in EXTENSIONS)
        if not files:
            raise BadInput(f"no scan files ({', '.join(EXTENSIONS)}) in {target}")
        return files
    if not target.exists():
        raise BadInput(f"no such file: {target}")
    return [target]


# ------------------------------------------------------------------ commands
def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from app.api.protocol import LimitedHttpToolsProtocol

    os.environ["LIDARSEG_STORE"] = str(_store(args.store).resolve())
    # The workers share the machine's cores: each sizes its pipeline slots from this.
    os.environ["LIDARSEG_SERVER_WORKERS"] = str(max(1, args.workers))
    if args.workers > 1 and "PROMETHEUS_MULTIPROC_DIR" not in os.environ:
        # Each worker writes its metrics here; /metrics aggregates them (prometheus-client).
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="lidarseg-metrics-")
    settings = Settings()
    uvicorn.run(
        "app.main:app_factory",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=settings.log_level,
        access_log=False,  # the app writes its own structured request log
        # Head size / header count / head timeout / open-connection limits (app/api/protocol.py).
        http=LimitedHttpToolsProtocol,
        # SIGTERM: in-flight requests get this long, then the worker exits (the pipeline
        # children with it), well inside an orchestrator's grace period.
        timeout_graceful_shutdown=max(1, math.ceil(settings.graceful_shutdown_s)),
    )
    return 0


def _client_error(exc: Exception) -> LidarSegError:
    """A server's error answer as the domain error of the same HTTP status (exit 2 for 4xx)."""
    from app.client import LidarSegHTTPError

    if isinstance(exc, LidarSegHTTPError):
        for cls, status in HTTP_STATUS.items():
            if status == exc.status:
                return cls(f"the server answered {exc.status}: {exc.message}")
    return LidarSegError(str(exc))


class _Segmenter:
    """Labels one scan file, in-process or through a server; safe to call from many threads."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.sensor = args.sensor
        self.intensity_scale = args.intensity_scale
        self.ego_box_text: str | None = args.ego_box
        self.ego_box = EgoBox.from_option(args.ego_box)  # a bad value fails before any scan
        self.fields = args.fields.split(",") if args.fields else None
        self.client: Any = None
        self.svc: Any = None
        self.url: str = args.url or ""
        if args.url:
            from app.client import LidarSegClient

            # httpx.Client is thread-safe and pools keep-alive connections (one per worker).
            self.client = LidarSegClient(args.url, timeout=args.timeout)
        else:
            self.svc = _service(args.store)

    def labels(self, path: Path) -> np.ndarray:
        """(N,) uint32 labels of the scan file ``path``."""
        if self.client is not None:
            import httpx

            from app.client import LidarSegHTTPError

            try:
                resp = self.client.segment_file(
                    path, sensor=self.sensor, intensity_scale=self.intensity_scale,
                    fields=self.fields, ego_box=self.ego_box_text,
                )
            except LidarSegHTTPError as exc:
                raise _client_error(exc) from exc
            except httpx.TransportError as exc:
                raise _Unreachable(f"cannot reach the server at {self.url}: {exc}") from exc
            labels: np.ndarray = resp.labels
            return labels
        from app.formats import read_scan

        scan = read_scan(path, fields=self.fields)
        result, _ = self.svc.segment(scan, sensor=self.sensor,
                                     intensity_scale=self.intensity_scale, ego_box=self.ego_box)
        out: np.ndarray = result.labels
        return out

    def check_reachable(self) -> None:
        """With a server: fail once, clearly, before a folder run if it cannot be reached."""
        if self.client is None:
            return
        import httpx

        try:
            self.client.health()
        except httpx.TransportError as exc:
            raise _Unreachable(f"cannot reach the server at {self.url}: {exc}") from exc
        except Exception as exc:
            raise _client_error(exc) from exc

    def close(self) -> None:
        if self.client is not None:
            self.client.close()


class _Unreachable(LidarSegError):
    """The server cannot be reached: stops a folder run (every other file would fail too)."""


def _count(labels: np.ndarray) -> dict[str, int]:
    ids, counts = np.unique(labels, return_counts=True)
    return {str(int(i)): int(c) for i, c in zip(ids, counts, strict=True)}


def cmd_segment(args: argparse.Namespace) -> int:
    from app.formats import write_labels
    from app.recordings import is_recording

    if is_recording(Path(args.scan)):  # pcap / osf / ROS bag: app/recordings/cli.py
        from app.recordings.cli import segment_recording

        return segment_recording(args)
    files = _scan_files(Path(args.scan))
    out = Path(args.out) if args.out else None
    many = len(files) > 1 or Path(args.scan).is_dir()
    if many and out is None:
        raise InvalidParameter("segmenting a folder needs --out DIR for the label files")
    if args.concurrency < 1:
        raise InvalidParameter(f"--concurrency must be at least 1, got {args.concurrency}")
    seg = _Segmenter(args)
    try:
        if not many:
            labels = seg.labels(files[0])
            if out is not None:
                write_labels(out, labels)
                summary = {"files": 1, "failed": 0, "points": int(labels.size),
                           "label_counts": _count(labels)}
                print(json.dumps(summary), file=sys.stderr)
            else:
                sys.stdout.buffer.write(labels.astype("<u4").tobytes())
            return 0
        assert out is not None
        seg.check_reachable()
        out.mkdir(parents=True, exist_ok=True)
        return _segment_many(seg, files, out, args.concurrency)
    finally:
        seg.close()


def _segment_many(seg: _Segmenter, files: Sequence[Path], out: Path, concurrency: int) -> int:
    """Segment ``files`` into ``out/<stem>.label`` with a progress bar; summary on stderr.

    A file that fails (bad input, an error answer) is reported and skipped; the others go on.
    Exit status: 0 when every file was labelled, 2 when some had bad input, 1 otherwise.
    """
    from app.formats import write_labels

    totals: dict[str, int] = {}
    failed: list[dict[str, str]] = []
    points = 0
    worst = 0
    finished = 0  # counted here, not read off the bar: a disabled tqdm (TQDM_DISABLE) counts 0

    def one(path: Path) -> tuple[int, dict[str, int]]:
        labels = seg.labels(path)
        write_labels(out / (path.stem + ".label"), labels)
        return int(labels.size), _count(labels)

    bar = _bar(len(files), "segment", unit="scan")
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=concurrency, thread_name_prefix="segment") as pool:
        pending: dict[Future[Any], Path] = {}
        queue = iter(files)
        stop = False

        def refill() -> None:
            # At most 2 x concurrency files in flight: bounded memory however many files.
            while not stop and len(pending) < 2 * concurrency:
                path = next(queue, None)
                if path is None:
                    return
                pending[pool.submit(one, path)] = path

        refill()
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                path = pending.pop(fut)
                exc = fut.exception()
                if exc is None:
                    n, counts = fut.result()
                    points += n
                    for k, v in counts.items():
                        totals[k] = totals.get(k, 0) + v
                else:
                    if isinstance(exc, _Unreachable):
                        stop = True
                    # 1 (internal failure) wins over 2 (bad input) wins over 0.
                    bad_input = isinstance(exc, LidarSegError) and is_client_error(exc)
                    worst = 1 if worst == 1 or not bad_input else 2
                    msg = str(exc) if isinstance(exc, LidarSegError) else (
                        f"{type(exc).__name__}: {exc}")
                    failed.append({"file": path.name, "error": msg})
                    _bar_write(bar, f"lidarseg: error: {path.name}: {msg}")
                finished += 1
                bar.update(1)
                elapsed = max(time.perf_counter() - t0, 1e-9)
                bar.set_postfix_str(f"{points / elapsed / 1e6:.2f} Mpts/s, {len(failed)} failed",
                                    refresh=False)
            refill()
    bar.close()
    elapsed = time.perf_counter() - t0
    done_n = finished - len(failed)
    skipped = len(files) - finished
    print(
        f"segmented {done_n} of {len(files)} scans ({points:,} points) in {elapsed:.1f} s: "
        f"{done_n / elapsed if elapsed > 0 else 0:.1f} scans/s; {len(failed)} failed"
        + (f", {skipped} not tried (server unreachable)" if skipped else "")
        + f"; labels in {out}",
        file=sys.stderr,
    )
    summary = {
        "files": len(files), "labelled": done_n, "failed": len(failed), "skipped": skipped,
        "points": points, "seconds": round(elapsed, 3),
        "scans_per_s": round(done_n / elapsed, 2) if elapsed > 0 else None,
        "label_counts": dict(sorted(totals.items(), key=lambda kv: int(kv[0]))),
        "errors": failed[:20],
    }
    print(json.dumps(summary), file=sys.stderr)
    if skipped:
        return 1
    return worst


class _NoBar:
    """Stands in for tqdm when it is missing: counts, prints nothing."""

    def __init__(self, total: int) -> None:
        self.total = total
        self.n = 0

    def update(self, k: int = 1) -> None:
        self.n += k

    def set_postfix_str(self, s: str, refresh: bool = True) -> None:
        pass

    def close(self) -> None:
        pass


def _bar(total: int, desc: str, *, unit: str) -> Any:
    """A tqdm progress bar on stderr (``TQDM_DISABLE=1`` turns it off)."""
    try:
        from tqdm import tqdm
    except ImportError:
        return _NoBar(total)
    return tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True,
                mininterval=0.2)


def _bar_write(bar: Any, text: str) -> None:
    if hasattr(bar, "write"):
        bar.write(text, file=sys.stderr)
    else:
        print(text, file=sys.stderr)


def _progress(items: Iterable[Any], desc: str, *, enabled: bool = True,
              unit: str = "scan", total: int | None = None) -> Iterable[Any]:
    """``items`` wrapped in a progress bar on stderr when ``enabled`` (``total``: the length
    of an iterator that has none)."""
    if not enabled:
        return items
    try:
        from tqdm import tqdm
    except ImportError:
        return items
    return tqdm(items, total=total, desc=desc, unit=unit, file=sys.stderr, dynamic_ncols=True)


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
        print(json.dumps(result))
    else:
        print(
            f"sensor {result['sensor']} version {result['profile_version']}, "
            f"{result['points']} points, min range {min_range}"
        )
        for name, iou in result["iou"].items():
            print(f"  {name:10s} {iou if iou is not None else float('nan'):6.2f}")
        print(f"  {'mIoU':8s} {result['miou']:6.2f}")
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
    root = args.cache_dir or os.environ.get("LIDARSEG_FIT_CACHE") or str(
        Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lidarseg" / "fit")
    return FitCache(Path(root))


def _fit_streamed(args: argparse.Namespace, report_dir: Path | None, t0: float) -> int:
    """``fit modes`` / ``fit fused``: streamed scan by scan (bounded memory), on Dask with
    --workers or --scheduler, resumable through the fit cache."""
    from app.fitting.cluster import make_mapper
    from app.fitting.scans import LoadedPairs

    items = _fit_items(args)
    svc = _service(args.store)
    cache = _fit_cache(args)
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
    print(json.dumps(result, indent=2, default=float))
    return 0


def cmd_fit(args: argparse.Namespace) -> int:
    from app.fitting import build_store

    report_dir = Path(args.report) if getattr(args, "report", None) else None
    t0 = time.perf_counter()
    if args.fit_cmd == "store":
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
    print(json.dumps(result, indent=2, default=float))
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


# ------------------------------------------------------------------ parser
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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="lidarseg", description=__doc__.splitlines()[0])
    p.add_argument("--debug", action="store_true", help="show tracebacks of internal errors")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("serve", help="run the HTTP service")
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--store", default=None)
    s.add_argument("--workers", type=int, default=1)
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("segment", help="label a scan file, a folder of them, or a recording "
                       "(.pcap + --meta, .osf, ROS bag)")
    s.add_argument("scan")
    s.add_argument("--sensor", default=None, help="profile name (default: picked from the scan)")
    s.add_argument("--out", help="FILE.label, or a folder when SCAN is a folder")
    s.add_argument("--store", default=None)
    s.add_argument("--url", help="segment through a running server instead of in-process")
    s.add_argument("--concurrency", type=int, default=1,
                   help="scans in flight at once for a folder (threads; with --url, parallel "
                   "requests)")
    s.add_argument("--timeout", type=float, default=60.0,
                   help="seconds to wait for the server's answer per scan (with --url)")
    s.add_argument("--intensity-scale", type=float, default=None)
    s.add_argument("--fields", help="row layout of .bin files, e.g. x,y,z,intensity,ring")
    s.add_argument("--ego-box", default=None,
                   help="the vehicle's own returns, labelled 0: x_min,x_max,y_min,y_max,z_min,"
                   "z_max in metres (sensor frame), or 'none' (default: the profile's box)")
    add_recording_arguments(s)
    s.set_defaults(func=cmd_segment)
    add_profiles_parser(sub)

    s = sub.add_parser("eval", help="per-class IoU against labels (paper protocol)")
    s.add_argument("--sensor", required=True)
    s.add_argument("--scan", action="append", required=True)
    s.add_argument("--labels", action="append", required=True)
    s.add_argument("--min-range", type=float, default=6.0)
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
    s.add_argument("--max-distance", type=float, default=0.5)
    s.set_defaults(func=cmd_transfer)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except LidarSegError as exc:
        if args.debug:
            raise
        print(f"lidarseg: error: {exc}", file=sys.stderr)
        return 2 if is_client_error(exc) else 1
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        if args.debug:
            raise
        print(
            f"lidarseg: internal error: {type(exc).__name__}: {exc} (rerun with --debug)",
            file=sys.stderr,
        )
        return 1
