"""The overload phase of ``make bench`` (issue 15): a worker under more load than it can take.

``python -m bench.overload --data ../shared/data`` runs it alone; ``bench/run.py`` calls
:func:`run` and files the result under ``"overload"``. Against the real server
(``python -m app serve``, 1 worker, default settings, a copy of the store), loopback only:

1. **64 clients x 10 s** on the real OS1-64 scan, each a closed loop over its own keep-alive
   connection: the next scan as soon as the last answer is in, or, after a 503, after the
   ``Retry-After`` it names (a client that ignores it and re-sends at once makes the worker
   spend its CPU receiving 2 MiB bodies only to discard them; ``--no-backoff`` measures that
   too, as ``clients64_no_backoff``, without targets). A probe asks ``/healthz``
   every 10 ms on its own connection. Recorded: statuses, latency of the 200s and of the 503s,
   connection errors, Retry-After on every 503, /healthz latency, the peak resident memory of
   the worker and of its pipeline processes (VmHWM each; their sum counts shared pages more
   than once, so the proportional set size at the end is reported too).
2. **Transport floor** (information, no target): the same clients for 3 s against a server
   that answers every request with a 503 from its head and does nothing else. Its 503
   latencies are the clients' own cost of getting a refusal (each writes its whole 2 MiB body
   before it reads any answer, as httpx does), the floor under the real server's.
3. **Pathological scans**, one at a time with the /healthz probe running: 80,000 identical
   points; an ascii PLY of 1,999,999 lines ``1 2 3 4``; 2M random points. Recorded: status,
   time to answer, /healthz latency during it.

The targets (issue 15) are checked into ``targets``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import multiprocessing
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Coroutine
from pathlib import Path
from typing import Any, TypeVar

import h11
import httpx
import numpy as np
import psutil

from app.client import parse_server_timing
from bench.expect_client import ExpectClient
from bench.results_doc import lookup

T = TypeVar("T")
REPO = Path(__file__).resolve().parents[1]
OS1 = "rellis3d/os1/000001.bin"
OCTET = "application/octet-stream"
MIB = 1 << 20

#: Requests sent this long after the clients' common start are also reported on their own.
STEADY_AFTER_S = 1.0

#: (name, key path in the result, comparison, bound).
TARGETS: tuple[tuple[str, str, str, float], ...] = (
    ("64 clients: p99 of the 200 answers (ms)", "clients64.ok_latency_ms.p99", "<=", 250),
    ("64 clients: slowest 503 (ms)", "clients64.rejected_latency_ms.max", "<=", 50),
    ("64 clients: connection errors", "clients64.errors", "<=", 0),
    ("64 clients: 503s without Retry-After", "clients64.rejected_without_retry_after", "<=", 0),
    ("64 clients: /healthz p99 (ms)", "clients64.healthz_ms.p99", "<=", 50),
    ("64 clients: peak RSS of the worker process (MiB)", "clients64.peak_rss_mib.worker",
     "<=", 400),
    # The same clients with Expect: 100-continue: a refusal is answered from the head, so its
    # latency is the server's, not the client's 2 MiB upload (see the transport floor).
    ("64 Expect clients: p99 of the 200 answers (ms)", "clients64_expect.ok_latency_ms.p99",
     "<=", 250),
    ("64 Expect clients: slowest 503 (ms)", "clients64_expect.rejected_latency_ms.max", "<=",
     50),
    ("64 Expect clients: connection errors", "clients64_expect.errors", "<=", 0),
    ("64 Expect clients: 503s without Retry-After",
     "clients64_expect.rejected_without_retry_after", "<=", 0),
    ("64 Expect clients: /healthz p99 (ms)", "clients64_expect.healthz_ms.p99", "<=", 50),
    ("80k identical points: answer (s)", "pathological.identical_80k.seconds", "<=", 2),
    ("80k identical points: /healthz p99 (ms)", "pathological.identical_80k.healthz_ms.p99",
     "<=", 50),
    ("1,999,999-line ascii PLY: /healthz p99 (ms)", "pathological.ascii_ply_2m.healthz_ms.p99",
     "<=", 50),
    ("2M random points: /healthz p99 (ms)", "pathological.random_2m.healthz_ms.p99", "<=", 50),
)


def percentiles(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {"n": int(a.size), "p50": round(float(p50), 2), "p90": round(float(p90), 2),
            "p99": round(float(p99), 2), "max": round(float(a.max()), 2)}


def _probe(url: str, stop: Any, out: Any) -> None:
    """The probe process: GET /healthz every 10 ms until ``stop`` is set; sends (latencies in
    ms, failures) through ``out``."""
    ms: list[float] = []
    failures = 0
    with httpx.Client(base_url=url, timeout=30) as http:
        out.send("started")
        while not stop.is_set():
            t0 = time.perf_counter()
            try:
                ok = http.get("/healthz").status_code == 200
            except httpx.HTTPError:
                ok = False
            ms.append((time.perf_counter() - t0) * 1e3)
            failures += not ok
            time.sleep(0.01)
    out.send((ms, failures))


_FLOOR_503 = (b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\n"
              b"content-length: 2\r\nretry-after: %d\r\n\r\n{}")


def _floor_server(out: Any) -> None:
    """The transport floor's server process: answers every request at once with a 503 from its
    head, ``Retry-After`` 1, 2, 3, 1, ... (the spread of the admission's draws from [1, 3]),
    then reads and drops the body on the kept-alive connection (what uvicorn does after the
    gate's refusal), and does nothing else. Sends its port through ``out``."""
    answers = itertools.count()

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = 0
                for line in head.split(b"\r\n"):
                    if line.lower().startswith(b"content-length:"):
                        length = int(line.split(b":", 1)[1])
                writer.write(_FLOOR_503 % (1 + next(answers) % 3))
                while length > 0:
                    chunk = await reader.read(min(length, 1 << 18))
                    if not chunk:
                        return
                    length -= len(chunk)
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    async def serve() -> None:
        server = await asyncio.start_server(handle, "127.0.0.1", 0, backlog=1024)
        out.send(server.sockets[0].getsockname()[1])
        await asyncio.Event().wait()

    run_clients(serve())


def transport_floor(body: bytes, clients: int, duration_s: float = 3.0) -> dict[str, Any]:
    """The same clients against :func:`_floor_server`: how long a 503 takes to reach them when
    the server spends nothing on it (the uploads of 2 MiB bodies they make before reading any
    answer, on this machine). A lower bound for the real server's 503s, not a target."""
    ctx = multiprocessing.get_context("spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_floor_server, args=(send,), daemon=True)
    proc.start()
    try:
        if not recv.poll(60):
            raise RuntimeError("the transport floor's server did not start")
        url = f"http://127.0.0.1:{recv.recv()}"
        res = run_clients(_clients(url, body, clients, duration_s))
    finally:
        proc.kill()
        proc.join(10)
    return {"duration_s": duration_s, "rejected": res["rejected"], "errors": res["errors"],
            "rejected_latency_ms": res["rejected_latency_ms"],
            "after_first_second": res["after_first_second"]["rejected_latency_ms"]}


class HealthProbe:
    """GET /healthz every 10 ms on its own connection, in its own process: in a thread of the
    clients' process it shared their GIL, and each side's wait for it counted as latency on the
    other (Python switches threads every 5 ms)."""

    def __init__(self, url: str) -> None:
        self.url, self.failures = url, 0
        self.ms: list[float] = []
        ctx = multiprocessing.get_context("spawn")
        self._stop = ctx.Event()
        self._recv, send = ctx.Pipe(duplex=False)
        self._p = ctx.Process(target=_probe, args=(url, self._stop, send), daemon=True)

    def __enter__(self) -> HealthProbe:
        self._p.start()
        # No phase starts before the probe does (a new interpreter takes ~0.5 s).
        if self._recv.poll(60):
            self._recv.recv()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._recv.poll(60):
            self.ms, self.failures = self._recv.recv()
        self._p.join(30)


def _tree_cpu(pid: int) -> float:
    """CPU seconds of ``pid`` and its descendants (living ones)."""
    total = 0.0
    with contextlib.suppress(psutil.Error):
        main = psutil.Process(pid)
        for p in [main, *main.children(recursive=True)]:
            with contextlib.suppress(psutil.Error):
                t = p.cpu_times()
                total += t.user + t.system
    return total


def _vmhwm_mib(pid: int) -> float:
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def _pss_mib(pid: int) -> float:
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024.0
    return 0.0


def memory(server_pid: int) -> dict[str, Any]:
    """Peak RSS of the worker and of each pipeline process (forkserver and slots), PSS now."""
    main = psutil.Process(server_pid)
    kids = [c.pid for c in main.children(recursive=True)]
    return {
        "worker": round(_vmhwm_mib(server_pid), 1),
        "pipeline_processes": [round(_vmhwm_mib(p), 1) for p in kids],
        "sum_of_peaks": round(_vmhwm_mib(server_pid) + sum(_vmhwm_mib(p) for p in kids), 1),
        "pss_total_now": round(_pss_mib(server_pid) + sum(_pss_mib(p) for p in kids), 1),
    }


class _HttpxPoster:
    """One httpx connection (writes the whole body before reading any answer)."""

    def __init__(self, url: str) -> None:
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        self.http = httpx.AsyncClient(base_url=url, timeout=60, limits=limits)

    async def post(self, body: bytes) -> tuple[int, dict[str, str]]:
        r = await self.http.post("/segment", content=body, headers={"Content-Type": OCTET})
        return r.status_code, {k.lower(): v for k, v in r.headers.items()}

    async def close(self) -> None:
        await self.http.aclose()


class _ExpectPoster:
    """One connection that uploads only after 100 Continue (:mod:`bench.expect_client`)."""

    def __init__(self, url: str) -> None:
        self.client = ExpectClient(url)

    async def post(self, body: bytes) -> tuple[int, dict[str, str]]:
        a = await asyncio.wait_for(
            self.client.post("/segment", body, {"Content-Type": OCTET}), timeout=60)
        return a.status, a.headers

    async def close(self) -> None:
        await self.client.close()


#: Errors a client counts as connection errors.
CLIENT_ERRORS = (httpx.HTTPError, OSError, h11.ProtocolError, asyncio.TimeoutError)


async def _clients(url: str, body: bytes, clients: int, duration_s: float,
                   backoff: bool = True, expect: bool = False) -> dict[str, Any]:
    ok_ms: list[float] = []
    rej_ms: list[float] = []
    queue_ms: list[float] = []
    pipeline_ms: list[float] = []
    other: dict[str, int] = {}
    errors: list[str] = []
    no_retry_after = 0
    # Made before the clock starts: an httpx client costs ~15 ms of CPU to make (its SSL
    # context), which the first scans of the others waited for when each client made its own
    # (measured: the first 503s took 1.5 s).
    posters = [(_ExpectPoster if expect else _HttpxPoster)(url) for _ in range(clients)]
    begin = time.perf_counter()
    end = time.monotonic() + duration_s
    # (status, latency ms) of the requests sent after the first second: the clients all start
    # at one instant, and that first burst (every client's 2 MiB at once) is reported apart.
    later: list[tuple[int, float]] = []

    async def client(poster: _HttpxPoster | _ExpectPoster) -> None:
        nonlocal no_retry_after
        try:
            while time.monotonic() < end:
                t0 = time.perf_counter()
                try:
                    status, headers = await poster.post(body)
                except CLIENT_ERRORS as exc:
                    errors.append(repr(exc))
                    continue
                dt = (time.perf_counter() - t0) * 1e3
                if t0 - begin >= STEADY_AFTER_S:
                    later.append((status, dt))
                if status == 200:
                    ok_ms.append(dt)
                    timing = parse_server_timing(headers.get("server-timing", ""))
                    queue_ms.append(timing.get("queue", 0.0))
                    pipeline_ms.append(timing.get("pipeline", 0.0))
                elif status == 503:
                    rej_ms.append(dt)
                    retry = headers.get("retry-after", "")
                    no_retry_after += not retry.isdigit()
                    if backoff and retry.isdigit():
                        await asyncio.sleep(min(float(retry), max(0.0, end - time.monotonic())))
                else:
                    other[str(status)] = other.get(str(status), 0) + 1
        finally:
            await poster.close()

    await asyncio.gather(*(client(p) for p in posters))
    return {"ok": len(ok_ms), "rejected": len(rej_ms), "other_statuses": other,
            "errors": len(errors), "error_examples": errors[:3],
            "rejected_without_retry_after": no_retry_after,
            "ok_latency_ms": percentiles(ok_ms), "rejected_latency_ms": percentiles(rej_ms),
            "after_first_second": {
                "ok_latency_ms": percentiles([d for st, d in later if st == 200]),
                "rejected_latency_ms": percentiles([d for st, d in later if st == 503])},
            # The server's own view of the 200s (Server-Timing): queue wait and pipeline.
            "ok_queue_ms": percentiles(queue_ms), "ok_pipeline_ms": percentiles(pipeline_ms),
            "ok_per_s": round(len(ok_ms) / duration_s, 1)}


def run_clients(main: Coroutine[Any, Any, T]) -> T:
    """Runs the clients on uvloop when it is installed (the server's own loop), else on
    asyncio's: 64 clients pushing 2 MiB bodies through one Python loop should measure the
    server, not their own loop."""
    try:
        import uvloop
    except ImportError:
        return asyncio.run(main)
    with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
        return runner.run(main)


def _pathological_bodies() -> dict[str, tuple[bytes, str]]:
    n = 1_999_999
    ply = (b"ply\nformat ascii 1.0\nelement vertex %d\nproperty float x\nproperty float y\n"
           b"property float z\nproperty float intensity\nend_header\n" % n + b"1 2 3 4\n" * n)
    rng = np.random.default_rng(0)
    rows = rng.uniform(-50, 50, (2_000_000, 4)).astype("<f4")
    rows[:, 3] = rng.integers(0, 256, 2_000_000)
    return {
        "identical_80k": (np.tile(np.array([10, 0, 0, 100], "<f4"), (80_000, 1)).tobytes(),
                          OCTET),
        "ascii_ply_2m": (ply, "application/x-ply"),
        "random_2m": (rows.tobytes(), OCTET),
    }


def rejected_by_reason(metrics: str) -> dict[str, float]:
    """``lidarseg_rejected_total`` by ``reason`` from a /metrics text (since the server
    started: the warm-up sends none)."""
    found = re.findall(r'^lidarseg_rejected_total\{reason="(\w+)"\} ([0-9.e+]+)$', metrics,
                       re.M)
    return {reason: float(value) for reason, value in found}


def check(doc: dict[str, Any]) -> list[dict[str, Any]]:
    out = []
    for name, path, op, bound in TARGETS:
        value = lookup(doc, path)
        ok = value is not None and (value <= bound if op == "<=" else value >= bound)
        out.append({"target": name, "key": path, "bound": bound, "op": op, "value": value,
                    "pass": bool(ok)})
    return out


def _measured_phase(server: Any, body: bytes, clients: int, duration_s: float, *,
                    backoff: bool = True, expect: bool = False) -> dict[str, Any]:
    """One closed-loop phase of ``clients`` against ``server`` with the /healthz probe: the
    clients' result plus where the CPU went, /healthz latency, refusals by reason (since the
    server started) and peak memory (peaks since the server started)."""
    cpu0, own0, srv0 = psutil.cpu_times(), _tree_cpu(os.getpid()), _tree_cpu(server.proc.pid)
    with HealthProbe(server.url) as probe:
        res = run_clients(_clients(server.url, body, clients, duration_s, backoff, expect))
    cpu1, own1, srv1 = psutil.cpu_times(), _tree_cpu(os.getpid()), _tree_cpu(server.proc.pid)
    busy = sum(cpu1) - cpu1.idle - (sum(cpu0) - cpu0.idle)
    # Where the machine's CPU went: the server (worker + pipeline), this benchmark's own
    # clients (same machine), everything else (other jobs: the numbers are disturbed).
    res["cpu_cores"] = {
        "server": round((srv1 - srv0) / duration_s, 2),
        "bench_clients": round((own1 - own0 - (srv1 - srv0)) / duration_s, 2),
        "other_processes": round((busy - (own1 - own0)) / duration_s, 2),
    }
    res["healthz_ms"] = percentiles(probe.ms)
    res["healthz_failures"] = probe.failures
    res["rejected_by_reason"] = rejected_by_reason(httpx.get(server.url + "/metrics").text)
    res["peak_rss_mib"] = memory(server.proc.pid)
    res["machine_busy_cores"] = round(busy / duration_s, 2)
    return res


def _print_phase(title: str, res: dict[str, Any]) -> None:
    print(f"{title}: {res['ok']} answers (p99 {res['ok_latency_ms'].get('p99')} ms), "
          f"{res['rejected']} 503s (max {res['rejected_latency_ms'].get('max')} ms), "
          f"{res['errors']} errors; /healthz p99 {res['healthz_ms'].get('p99')} ms; peak RSS "
          f"{res['peak_rss_mib']}", flush=True)
    later = res["after_first_second"]
    print(f"  after the first second: 200s p99 {later['ok_latency_ms'].get('p99')} ms, "
          f"503s p50 {later['rejected_latency_ms'].get('p50')} max "
          f"{later['rejected_latency_ms'].get('max')} ms; server-side 200s: queue p99 "
          f"{res['ok_queue_ms'].get('p99')} ms, pipeline p99 "
          f"{res['ok_pipeline_ms'].get('p99')} ms; refusals {res['rejected_by_reason']}; "
          f"cores {res['cpu_cores']}", flush=True)


def run(data: Path, store: Path, work: Path, *, clients: int = 64,
        duration_s: float = 10.0, no_backoff: bool = False) -> dict[str, Any]:
    """Both parts against one fresh single-worker server; returns the result document."""
    sys.path.insert(0, str(REPO))
    from tests.e2e.server import start_server, stop_server

    body = (data / OS1).read_bytes()
    folder = Path(tempfile.mkdtemp(prefix="overload-", dir=work))
    env = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "LIDARSEG_ORT_THREADS": "1", "LIDARSEG_RELOAD_INTERVAL_S": "1.0"}
    server = start_server((store, True), folder, env=env)
    doc: dict[str, Any] = {"clients": clients, "duration_s": duration_s}
    try:
        ready = httpx.get(server.url + "/readyz").json()
        doc["pipeline"] = ready.get("pipeline")
        with httpx.Client(base_url=server.url, timeout=60) as http:  # warm every slot
            for _ in range(10):
                http.post("/segment", content=body, headers={"Content-Type": OCTET})
        res = _measured_phase(server, body, clients, duration_s)
        doc["clients64" if clients == 64 else f"clients{clients}"] = res
        _print_phase(f"overload {clients} clients x {duration_s:g} s", res)
        # The same clients sending Expect: 100-continue (curl's way): a refusal costs no upload.
        res = _measured_phase(server, body, clients, duration_s, expect=True)
        doc[f"clients{clients}_expect"] = res
        _print_phase(f"overload {clients} clients x {duration_s:g} s, Expect: 100-continue",
                     res)

        if no_backoff:
            hammer = _measured_phase(server, body, clients, duration_s, backoff=False)
            doc[f"clients{clients}_no_backoff"] = hammer
            _print_phase("overload without backoff", hammer)

        # What the same 64 clients' 503s cost with a server that does nothing but refuse them.
        floor = doc["transport_floor"] = transport_floor(body, clients)
        print(f"transport floor ({clients} clients, a server that only refuses): 503s p50 "
              f"{floor['rejected_latency_ms'].get('p50')} max "
              f"{floor['rejected_latency_ms'].get('max')} ms; after the first second max "
              f"{floor['after_first_second'].get('max')} ms", flush=True)

        doc["pathological"] = {}
        for name, (payload, media_type) in _pathological_bodies().items():
            with HealthProbe(server.url) as probe:
                t0 = time.perf_counter()
                r = httpx.post(server.url + "/segment", content=payload,
                               headers={"Content-Type": media_type}, timeout=300)
                seconds = time.perf_counter() - t0
                time.sleep(0.2)
            entry: dict[str, Any] = {
                "status": r.status_code, "seconds": round(seconds, 3),
                "answer": r.text[:160] if r.status_code != 200 else "labels",
                "healthz_ms": percentiles(probe.ms), "healthz_failures": probe.failures}
            doc["pathological"][name] = entry
            print(f"pathological {name}: {r.status_code} in {seconds:.2f} s; /healthz p99 "
                  f"{entry['healthz_ms'].get('p99')} ms", flush=True)
        doc["peak_rss_mib_after_pathological"] = memory(server.proc.pid)
    finally:
        stop_server(server)
        shutil.rmtree(folder, ignore_errors=True)
    doc["targets"] = check(doc)
    return doc


def table(doc: dict[str, Any]) -> str:
    lines = ["overload targets (issue 15)"]
    for t in doc["targets"]:
        lines.append(f"  [{'PASS' if t['pass'] else 'FAIL'}] {t['target']}: {t['value']} "
                     f"{t['op']} {t['bound']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="lidarseg overload benchmark")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--store", type=Path, default=REPO / "model_store")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "overload.json")
    ap.add_argument("--clients", type=int, default=64)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--no-backoff", action="store_true",
                    help="also run the clients without honouring Retry-After")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    with tempfile.TemporaryDirectory(prefix="lidarseg-overload-") as tmp:
        doc = run(args.data, args.store, Path(tmp), clients=args.clients,
                  duration_s=args.duration, no_backoff=args.no_backoff)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print(table(doc))
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
