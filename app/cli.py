"""The ``lidarseg`` command (SPEC "Python package and CLI").

Exit status: 0 success, 2 bad usage or bad input (one line on stderr, no traceback), 1 for an
internal failure (also one line; the traceback only with ``--debug``).

Long runs report on stderr: ``segment DIR --out DIR`` (in-process or ``--url`` with
``--concurrency N`` scans in flight) and fits over many scans show tqdm progress bars
(``TQDM_DISABLE=1`` hides them) and end with a summary; a folder run goes on past a file it
cannot label and lists it in the summary. ``fit ... --report DIR`` writes the new version's
calibration report (``index.html`` + PNGs, :mod:`app.reports`).

Where each sub-command lives: ``serve`` and ``segment`` of scan files here; recordings and
``profiles`` in :mod:`app.recordings.cli`; ``eval``, ``fit`` and ``transfer-labels`` in
:mod:`app.fitting.cli`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np

from app.config import Settings
from app.errors import (
    HTTP_STATUS,
    BadInput,
    InvalidParameter,
    LidarSegError,
    is_client_error,
)
from app.fitting.cli import add_fit_parsers
from app.profiles import EgoBox
from app.recordings.cli import add_profiles_parser, add_recording_arguments


def _store(arg: str | None) -> Path:
    """--store, else LIDARSEG_STORE, else the repository's model_store/."""
    return Path(arg) if arg else Settings().store


def _service(store: str | None) -> Any:
    """The service over an existing model store (InvalidParameter, exit 2, when there is
    none: an empty listing or "no profile is loaded" would hide a mistyped path)."""
    from app.service import LidarSegService

    root = _store(store)
    if not root.is_dir():
        raise InvalidParameter(f"no model store at {root}: give --store DIR (a folder of "
                               "profiles) or set LIDARSEG_STORE")
    svc = LidarSegService(Settings(store=root))
    svc.start()
    return svc


# ------------------------------------------------------------------ option checks
def finite_float(minimum: float = 0.0, *, inclusive: bool = True) -> Callable[[str], float]:
    """An argparse ``type``: a finite float >= ``minimum`` (> it unless ``inclusive``).

    NaN, infinities and values out of range are usage errors (exit 2 at parsing, one
    sentence): ``float`` alone lets ``nan`` through, and every comparison with NaN is false,
    so e.g. ``--min-range nan`` silently scored no point and printed ``"miou": NaN``.
    """
    bound = f"{'at least' if inclusive else 'greater than'} {minimum:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not (math.isfinite(value) and (value >= minimum if inclusive else value > minimum)):
            raise argparse.ArgumentTypeError(f"must be a finite number {bound}, got {text!r}")
        return value

    return parse


def server_url(text: str) -> str:
    """An argparse ``type`` for ``--url``: ``http(s)://HOST[:PORT]`` (a path prefix allowed,
    e.g. behind a proxy). Anything else is a usage error, not an unreachable server: httpx
    would take ``notaurl`` as a relative URL and fail to connect."""
    try:
        parts = urlsplit(text)
        port = parts.port  # ValueError for a port that is not 0-65535
    except ValueError:
        parts, port = None, None
    if (parts is None or parts.scheme not in ("http", "https") or not parts.hostname
            or parts.query or parts.fragment or port == 0):
        raise argparse.ArgumentTypeError(
            f"must be http://HOST[:PORT] or https://HOST[:PORT], e.g. http://127.0.0.1:8000, "
            f"got {text!r}")
    return text


def output_folder(path: Path, what: str, hint: str = "") -> Path:
    """``path`` checked as a folder the command can write into, before any work is done
    (a command that fails after a fit has already published a version for good).

    It may not exist yet (it is made when written, with its parents): the missing folders are
    made to check that they can be, then removed again, so a failing command leaves nothing
    behind (``os.access`` alone says yes to root under /proc). InvalidParameter (exit 2)
    naming ``what`` (e.g. ``--report``) otherwise; ``hint``: what to do instead.
    """
    made: list[Path] = []  # innermost first
    p = path.absolute()
    while not p.exists() and p != p.parent:
        made.append(p)
        p = p.parent
    try:
        for d in reversed(made):
            d.mkdir()
        if not path.is_dir():
            raise InvalidParameter(f"{what} {path} exists and is not a folder{hint}")
        if not os.access(path, os.W_OK | os.X_OK):
            raise InvalidParameter(f"{what} {path} is not writable{hint}")
    except OSError as exc:
        raise InvalidParameter(f"{what} {path} cannot be made a folder "
                               f"({exc.strerror or exc}){hint}") from exc
    finally:
        for d in made:
            try:
                d.rmdir()
            except OSError:
                break  # not made by us after all (or no longer empty): left as it is
    return path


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
    os.environ["LIDARSEG_STORE"] = str(_store(args.store).resolve())
    # The workers share the machine's cores: each sizes its pipeline slots from this.
    os.environ["LIDARSEG_SERVER_WORKERS"] = str(max(1, args.workers))
    metrics_dir = None
    if args.workers > 1 and "PROMETHEUS_MULTIPROC_DIR" not in os.environ:
        # Each worker writes its metrics here; /metrics aggregates them (prometheus-client).
        # Removed when the server stops (one folder was left in /tmp per start).
        metrics_dir = tempfile.mkdtemp(prefix="lidarseg-metrics-")
        os.environ["PROMETHEUS_MULTIPROC_DIR"] = metrics_dir
    try:
        _run_uvicorn(args)
    finally:
        if metrics_dir is not None:
            shutil.rmtree(metrics_dir, ignore_errors=True)
    return 0


def _run_uvicorn(args: argparse.Namespace) -> None:
    import uvicorn

    from app.api.protocol import LimitedHttpToolsProtocol
    from app.logs import uvicorn_log_config

    settings = Settings()
    uvicorn.run(
        "app.main:app_factory",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        log_level=settings.log_level,
        log_config=uvicorn_log_config(settings.log_level),
        access_log=False,  # the app writes its own structured request log
        # No WebSocket endpoint: an Upgrade request is served as the plain HTTP request it
        # also is (as h2c already was). With websockets installed uvicorn handed it to its
        # WebSocket protocol, which answered a plain-text 403 past this app's limits and log.
        ws="none",
        # Head size / header count / head timeout / open-connection limits (app/api/protocol.py).
        http=LimitedHttpToolsProtocol,
        # SIGTERM: in-flight requests get this long, then the worker exits (the pipeline
        # children with it), well inside an orchestrator's grace period.
        timeout_graceful_shutdown=max(1, math.ceil(settings.graceful_shutdown_s)),
    )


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

            from app.client import LidarSegHTTPError, LidarSegProtocolError

            try:
                resp = self.client.segment_file(
                    path, sensor=self.sensor, intensity_scale=self.intensity_scale,
                    fields=self.fields, ego_box=self.ego_box_text,
                )
            except LidarSegHTTPError as exc:
                raise _client_error(exc) from exc
            except LidarSegProtocolError as exc:
                raise _Unreachable(f"{self.url}: {exc}") from exc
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

        from app.client import LidarSegProtocolError

        try:
            self.client.health()
        except httpx.TransportError as exc:
            raise _Unreachable(f"cannot reach the server at {self.url}: {exc}") from exc
        except LidarSegProtocolError as exc:
            raise _Unreachable(f"{self.url}: {exc}") from exc
        except Exception as exc:
            raise _client_error(exc) from exc

    def close(self) -> None:
        if self.client is not None:
            self.client.close()


class _Unreachable(LidarSegError):
    """The server cannot be reached, or what answers is no lidarseg server: stops a folder
    run (every other file would fail too)."""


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
    if many:
        assert out is not None
        output_folder(out, "--out", " (a folder run writes one .label file per scan there)")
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


# ------------------------------------------------------------------ parser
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
    s.add_argument("--url", type=server_url,
                   help="segment through a running server (http://HOST:PORT) instead of "
                   "in-process")
    s.add_argument("--concurrency", type=int, default=1,
                   help="scans in flight at once for a folder (threads; with --url, parallel "
                   "requests)")
    s.add_argument("--timeout", type=finite_float(0.0, inclusive=False), default=60.0,
                   help="seconds to wait for the server's answer per scan (with --url)")
    s.add_argument("--intensity-scale", type=float, default=None)
    s.add_argument("--fields", help="row layout of .bin files, e.g. x,y,z,intensity,ring")
    s.add_argument("--ego-box", default=None,
                   help="the vehicle's own returns, labelled 0: x_min,x_max,y_min,y_max,z_min,"
                   "z_max in metres (sensor frame), or 'none' (default: the profile's box)")
    add_recording_arguments(s)
    s.set_defaults(func=cmd_segment)
    add_profiles_parser(sub)

    add_fit_parsers(sub)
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
