"""End-to-end benchmark: the real server over keep-alive HTTP, per-stage timings, the reference.

``python -m bench.run --data ../shared/data --out bench/results.json`` (``make bench``):

1. copies the model store twice into a temporary folder: as it is (the *default* profile, with
   whatever classifier its active version selects) and with every active version republished
   with ``classifier = "modes"`` (the paper's mode-table path);
   Into the default copy only (never into ``--store`` itself) it registers the sensors of
   :data:`ONBOARDED` the way a user does, ``lidarseg profiles create NAME --from BASE
   --ouster-metadata META.json --store COPY`` (:mod:`app.sensors.onboarding`): the OS2-128,
   whose frame no shipped profile matches;
2. in-process, per stage (decode, the segmenter's own stages from ``features.timing_ms`` —
   prepare, normals, α, calibration, classify and any stage a classifier adds — and encode),
   on the RELLIS OS1-64 scan (131,072 points), the VLP-32C scan (37,334 points) and, with its
   registered profile, the ouster-sdk OS2-128 frame (131,072 points, 128 x 1024, beam-major,
   staggered);
3. starts the real server (``python -m app serve``, through ``tests/e2e/server.py``) with one
   worker and sends each scan many times, sequentially over one keep-alive connection
   (httpx; the OS2-128 frame too, after checking that without ``sensor=`` it routes to its
   registered profile); the mode-table store gets its own 1-worker server; then 2 workers with 4
   concurrent clients (one keep-alive connection each). Latency is client-side (request sent
   to labels received); the server's ``Server-Timing`` stages are collected too;
4. peak RSS of every worker process (``VmHWM``, start-up included, psutil finds the pids);
5. the reference-style workload (``bench.reference``) on the same scans in subprocesses with
   1 and 2 threads;
6. writes one JSON document and prints a table with the machine and the target checks.

Pinned: every server process and this process run with ``OMP_NUM_THREADS=1`` (also OpenBLAS /
MKL) and ``LIDARSEG_ORT_THREADS=1`` (onnxruntime intra-op threads), i.e. one core per worker.
Other processes on the machine disturb numbers: each phase records the CPU time used by
processes that are not ours (``foreign_cores``, averaged over the phase) and flags phases
where it exceeds 0.25 of a core. A flagged phase is measured again (``--retries``, after
``--retry-wait`` seconds); a target counts only when every phase it reads was undisturbed.

Exit status (``make bench`` fails on anything but 0): 0 every target passed and no phase was
disturbed; 1 a target failed on undisturbed measurements (or the labels over HTTP differ from
the in-process labels); 3 no target failed, but a phase was still disturbed after its retries,
so the run proves nothing either way (which phases and which targets is printed last).

Adding a phase (e.g. an overload phase from its own module): measure it in a function that
returns a dict with the :meth:`bench.measure.LoadMeter.phase` fields, call it through
``PhaseRunner.run("<section>.<case>", ...)`` in :func:`main` (the result lands in
``doc[section][case]`` and ``doc["phases"]``), and list its targets in
:data:`bench.targets.TARGETS` with that phase name in ``phases``. How phases are measured is
:mod:`bench.measure`; the targets, the verdict and the printed table are :mod:`bench.targets`.
"""

from __future__ import annotations

import os

#: Thread pinning for this process (in-process timings) and the servers: set before numpy,
#: open3d or onnxruntime load (they read it once).
PINNED_ENV: dict[str, str] = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "LIDARSEG_ORT_THREADS": "1",
}
os.environ.update(PINNED_ENV)

import argparse  # noqa: E402
import contextlib  # noqa: E402
import importlib.metadata  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import resource  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import threading  # noqa: E402
import time  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import psutil  # noqa: E402

from app.client import parse_server_timing  # noqa: E402
from app.formats import decode_scan  # noqa: E402
from app.pipeline.segmenter import PROFILE_FILE, Segmenter  # noqa: E402
from app.profiles import SensorProfile  # noqa: E402
from app.store import ModelStore  # noqa: E402
from bench import overload  # noqa: E402
from bench.measure import (  # noqa: E402
    DEFAULT_RETRIES,
    DEFAULT_RETRY_WAIT_S,
    DISTURBED_CORES,
    LoadMeter,
    PhaseRunner,
    median_stages,
    percentiles,
)
from bench.targets import (  # noqa: E402
    check_targets,
    table,
    verdict,
)

REPO = Path(__file__).resolve().parents[1]
OUSTER = "ouster-os1-64"
VELODYNE = "velodyne-vlp32c"
OCTET = "application/octet-stream"
#: The scans (relative to --data) and the profile each is sent to.
SCANS: dict[str, tuple[str, str]] = {
    "os1": ("rellis3d/os1/000001.bin", OUSTER),
    "vlp": ("rellis3d/vlp32c/vel000104.bin", VELODYNE),
}


@dataclass(frozen=True)
class Onboarded:
    """A sensor no shipped profile describes, registered into the bench's default store copy.

    Paths are relative to ``--data``: ``scan`` a KITTI-layout frame of the sensor, ``metadata``
    its ouster-sdk metadata JSON; ``profile`` the name registered ``--from`` ``base``.
    """

    scan: str
    profile: str
    base: str
    metadata: str


#: Registered sensors and their scans (1-worker default-profile phases only: ``http.<key>_default``
#: and ``inprocess.<key>_default``).
ONBOARDED: dict[str, Onboarded] = {
    "os2": Onboarded(
        scan="ouster-sdk/OS-2-128-U1_v2.3.0_1024x10_frame1259_xyz_sig65535.bin",
        profile="ouster-os2-128",
        base=OUSTER,
        metadata="ouster-sdk/recordings/OS-2-128-U1_v2.3.0_1024x10.json",
    ),
}
MIB = 1 << 20


def machine() -> dict[str, Any]:
    """Cores, CPU model (``/proc/cpuinfo``), memory, load and library versions."""
    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    versions = {}
    for dist in ("numpy", "onnxruntime", "open3d-cpu", "uvicorn", "starlette", "fastapi", "httpx"):
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            versions[dist] = importlib.metadata.version(dist)
    return {
        "cpu_model": model,
        "cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)),
        "memory_gib": round(psutil.virtual_memory().total / (1 << 30), 1),
        "python": platform.python_version(),
        "platform": platform.platform(),
        "load_avg_start": [round(x, 2) for x in os.getloadavg()],
        "versions": versions,
        "pinned_env": PINNED_ENV,
    }


def inprocess(
    files: dict[str, bytes], version: int | None, body: bytes, repeat: int, meter: LoadMeter,
    warm: int = 3,
) -> dict[str, Any]:
    """Per-stage medians (ms) of decode -> segment -> encode in this process, the labels and
    the load during the measured runs (the speed-up target divides by this total)."""
    seg = Segmenter.from_files(files, version=version, threads=1)
    out: dict[str, Any] = {"repeat": repeat}
    samples = []
    for _ in range(warm):
        res = seg.segment(decode_scan(body, OCTET))
    with meter.phase(out):
        for _ in range(repeat):
            t0 = time.perf_counter()
            scan = decode_scan(body, OCTET)
            t1 = time.perf_counter()
            res = seg.segment(scan)
            t2 = time.perf_counter()
            encoded = res.labels.astype("<u4", copy=False).tobytes()
            t3 = time.perf_counter()
            samples.append(
                {
                    "decode": (t1 - t0) * 1e3,
                    **res.features.timing_ms,
                    "encode": (t3 - t2) * 1e3,
                    "total": (t3 - t0) * 1e3,
                }
            )
            del encoded
    out.update(
        points=len(res.labels),
        classifier=seg.profile.classifier,
        intensity_scale=float(res.features.intensity_scale),
        stages_ms=median_stages(samples),
        labels=res.labels,
    )
    return out


# ---------------------------------------------------------------------------- stores
def prepare_stores(src: Path, work: Path) -> dict[str, Any]:
    """Copies of ``src``: ``default`` as it is, ``modes`` with every active version republished
    as ``classifier = "modes"`` (the same parts, the mode-table classifier). Returns the paths,
    each profile's active version and default classifier, and whether the two differ."""
    default = Path(shutil.copytree(src, work / "default", ignore=shutil.ignore_patterns(".lock")))
    modes = Path(shutil.copytree(src, work / "modes", ignore=shutil.ignore_patterns(".lock")))
    store = ModelStore(modes)
    info: dict[str, Any] = {"default": default, "modes": modes, "profiles": {}}
    differ = False
    for name in store.profiles():
        active = store.active_version(name)
        if active is None:
            continue
        files = store.verify(name, active)
        profile = SensorProfile.model_validate_json(files[PROFILE_FILE])
        entry = {"version": active, "classifier": profile.classifier}
        if profile.classifier != "modes":
            forced = profile.model_copy(update={"classifier": "modes"})
            files[PROFILE_FILE] = forced.model_dump_json(indent=2).encode()
            entry["modes_version"] = store.publish(name, files, activate=True)
            differ = True
        info["profiles"][name] = entry
    info["differ"] = differ
    return info


def onboard(store: Path, data: Path, sensors: dict[str, Onboarded] = ONBOARDED,
            protected: Path | None = None) -> dict[str, Any]:
    """Register each of ``sensors`` into ``store`` (a temporary copy) with ``lidarseg profiles
    create`` in a subprocess, as a user would; returns per key the profile, its version and
    layout. ``protected`` (the benchmark's ``--store``) is never written to."""
    if protected is not None and store.resolve() == protected.resolve():
        raise SystemExit(f"refusing to register bench sensors into {protected}: use a copy")
    out: dict[str, Any] = {}
    for key, sensor in sensors.items():
        meta = data / sensor.metadata
        if not meta.is_file():
            raise SystemExit(f"missing metadata {meta}: pass --data pointing at the shared data")
        cmd = [sys.executable, "-m", "app", "profiles", "create", sensor.profile, "--from",
               sensor.base, "--ouster-metadata", str(meta), "--store", str(store)]
        proc = subprocess.run(cmd, cwd=REPO, env={**os.environ, **PINNED_ENV},
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise SystemExit(f"lidarseg profiles create {sensor.profile} failed "
                             f"(exit {proc.returncode}): {proc.stderr.strip()[-500:]}")
        made = json.loads(proc.stdout)
        lay = made["layout"]
        out[key] = {"profile": sensor.profile, "version": made["version"], "from": sensor.base,
                    "base_version": made["base_version"], "model": lay["model"],
                    "beams": lay["beams"], "columns": lay["columns"],
                    "intensity_channel": lay["intensity_channel"],
                    "metadata": sensor.metadata}
    return out


def version_files(store: Path, name: str) -> tuple[dict[str, bytes], int]:
    s = ModelStore(store)
    version = s.active_version(name)
    if version is None:
        raise SystemExit(f"profile {name} has no active version in {store}")
    return s.verify(name, version), version


# ---------------------------------------------------------------------------- server
@dataclass
class Running:
    server: Any  # tests.e2e.server.Server
    workers: int

    def worker_pids(self) -> list[int]:
        """The processes that run the app: the server itself with 1 worker, else uvicorn's
        spawned workers."""
        main = psutil.Process(self.server.proc.pid)
        if self.workers == 1:
            return [main.pid]
        pids = []
        for child in main.children(recursive=True):
            with contextlib.suppress(psutil.Error):
                if any("spawn_main" in part for part in child.cmdline()):
                    pids.append(child.pid)
        return sorted(pids)

    def all_pids(self) -> list[int]:
        main = psutil.Process(self.server.proc.pid)
        return [main.pid, *(c.pid for c in main.children(recursive=True))]


def peak_rss_mib(pid: int) -> float:
    """Peak resident set (``VmHWM``) of a process in MiB; current RSS where not available."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024.0, 1)
    return round(psutil.Process(pid).memory_info().rss / MIB, 1)


@contextlib.contextmanager
def serve(store: Path, workers: int, work: Path) -> Iterator[Running]:
    from tests.e2e.server import start_server, stop_server

    folder = Path(tempfile.mkdtemp(prefix=f"server-{workers}w-", dir=work))
    env = {**PINNED_ENV, "LIDARSEG_RELOAD_INTERVAL_S": "1.0"}
    server = start_server((store, True), folder, workers=workers, env=env)
    try:
        yield Running(server, workers)
    finally:
        stop_server(server)


def post(client: httpx.Client, body: bytes, sensor: str) -> tuple[float, httpx.Response]:
    t0 = time.perf_counter()
    r = client.post("/segment", params={"sensor": sensor}, content=body,
                    headers={"content-type": OCTET})
    dt = (time.perf_counter() - t0) * 1e3
    if r.status_code != 200:
        raise SystemExit(f"/segment answered {r.status_code}: {r.text[:300]}")
    return dt, r


def _labels(r: httpx.Response) -> np.ndarray:
    return np.frombuffer(r.content, dtype="<u4")


def http_sequential(
    run: Running, body: bytes, sensor: str, n: int, warm: int, meter: LoadMeter
) -> dict[str, Any]:
    """``n`` requests one after the other over one keep-alive connection."""
    out: dict[str, Any] = {"workers": run.workers, "clients": 1, "requests": n}
    lat, timings = [], []
    with httpx.Client(base_url=run.server.url, timeout=60) as client:
        for _ in range(warm):
            _, r = post(client, body, sensor)
        cpu0 = LoadMeter._cpu(run.worker_pids())
        with meter.phase(out):
            t0 = time.perf_counter()
            for _ in range(n):
                dt, r = post(client, body, sensor)
                lat.append(dt)
                timings.append(parse_server_timing(r.headers.get("server-timing", "")))
            wall = time.perf_counter() - t0
        cpu1 = LoadMeter._cpu(run.worker_pids())
    # CPU the worker spent per request (all its threads): a cost that other jobs on the
    # machine inflate far less than latency.
    out["server_cpu_ms_per_request"] = round(
        sum(cpu1[p] - cpu0.get(p, cpu1[p]) for p in cpu1) * 1e3 / n, 3)
    points = len(body) // 16
    server = [s.get("decode", 0.0) + s.get("pipeline", 0.0) + s.get("encode", 0.0)
              for s in timings]
    out.update(
        latency_ms=percentiles(lat),
        scans_per_s=round(n / wall, 2),
        points_per_s=round(n * points / wall),
        server_timing_ms=median_stages(timings),
        # Client latency minus the server's own decode + pipeline + encode, per request:
        # transfer, HTTP parsing, middleware, the threadpool hop and the client.
        http_overhead_ms=percentiles([a - b for a, b in zip(lat, server, strict=True)]),
        profile_version=r.headers.get("x-profile-version"),
    )
    out["_labels"] = _labels(r)
    return out


def routed_to(run: Running, body: bytes) -> dict[str, str]:
    """Where the server routes ``body`` without ``sensor=`` (profile and X-Routing); exits
    when it is refused: a registered sensor's own frame must route to a profile."""
    with httpx.Client(base_url=run.server.url, timeout=60) as client:
        r = client.post("/segment", content=body, headers={"content-type": OCTET})
    if r.status_code != 200:
        raise SystemExit(f"/segment without sensor= answered {r.status_code}: {r.text[:300]}")
    return {"profile": r.headers["x-sensor-profile"], "routing": r.headers["x-routing"]}


def _busy_workers(run: Running, before: dict[int, float]) -> int:
    after = LoadMeter._cpu(run.worker_pids())
    return sum(1 for p, c in after.items() if c - before.get(p, c) > 0.05)


def http_concurrent(
    run: Running, body: bytes, sensor: str, clients: int, per_client: int, meter: LoadMeter
) -> dict[str, Any]:
    """``clients`` threads, each with its own keep-alive connection, ``per_client`` requests
    each, all started together. Before measuring, warm-up rounds repeat until every worker
    has served (a worker still loading does not accept, so /readyz alone does not prove it)."""
    out: dict[str, Any] = {"workers": run.workers, "clients": clients,
                           "requests": clients * per_client}
    conns = [httpx.Client(base_url=run.server.url, timeout=60) for _ in range(clients)]
    results: list[list[tuple[float, float, float]]] = [[] for _ in range(clients)]
    timings: list[dict[str, float]] = []
    lock = threading.Lock()

    def round_of(count: int, record: bool, barrier: threading.Barrier | None) -> None:
        def work(i: int) -> None:
            if barrier is not None:
                barrier.wait()
            for _ in range(count):
                t_start = time.perf_counter()
                dt, r = post(conns[i], body, sensor)
                if record:
                    results[i].append((t_start, time.perf_counter(), dt))
                    st = parse_server_timing(r.headers.get("server-timing", ""))
                    with lock:
                        timings.append(st)

        threads = [threading.Thread(target=work, args=(i,)) for i in range(clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()

    try:
        for _ in range(20):
            before = LoadMeter._cpu(run.worker_pids())
            round_of(3, False, None)
            if _busy_workers(run, before) >= run.workers:
                break
        else:
            out["warning"] = "not every worker served during the warm-up"
        cpu0 = LoadMeter._cpu(run.worker_pids())
        with meter.phase(out):
            round_of(per_client, True, threading.Barrier(clients))
        cpu1 = LoadMeter._cpu(run.worker_pids())
        out["server_cpu_ms_per_request"] = round(
            sum(cpu1[p] - cpu0.get(p, cpu1[p]) for p in cpu1) * 1e3 / (clients * per_client), 3)
    finally:
        for c in conns:
            c.close()
    flat = [x for r in results for x in r]
    wall = max(e for _, e, _ in flat) - min(s for s, _, _ in flat)
    points = len(body) // 16
    out.update(
        latency_ms=percentiles([d for _, _, d in flat]),
        scans_per_s=round(len(flat) / wall, 2),
        points_per_s=round(len(flat) * points / wall),
        server_timing_ms=median_stages(timings),
    )
    return out


# ---------------------------------------------------------------------------- reference
def reference(scan: Path, version_dir: Path, scale: float, threads: int, repeat: int,
              meter: LoadMeter) -> dict[str, Any]:
    """``bench.reference`` in its own process, pinned to ``threads`` threads."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads),
           "MKL_NUM_THREADS": str(threads)}
    cmd = [sys.executable, "-m", "bench.reference", "--scan", str(scan), "--version-dir",
           str(version_dir), "--scale", repr(scale), "--threads", str(threads),
           "--repeat", str(repeat)]
    phase: dict[str, Any] = {}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    with meter.phase(phase):
        proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"reference workload failed:\n{proc.stderr[-2000:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    res: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    # The child's CPU is ours, but it has exited by the time the meter looks: take it out.
    child = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    phase["foreign_cores"] = round(max(0.0, phase["foreign_cores"] - child / wall), 3)
    phase["disturbed"] = phase["foreign_cores"] > DISTURBED_CORES
    res.update(phase)
    return res




# ---------------------------------------------------------------------------- main
def _own_pids(run: Running) -> list[int]:
    """The processes whose CPU is ours during an HTTP phase: this one and the server's."""
    return [os.getpid(), *run.all_pids()]


def measure_inprocess(runner: PhaseRunner, stores: dict[str, Any], bodies: dict[str, bytes],
                      repeat: int) -> dict[str, np.ndarray]:
    """Phases ``inprocess.<scan>_<variant>`` (the :data:`ONBOARDED` scans: default only);
    returns their labels (the HTTP phases' truth)."""
    labels: dict[str, np.ndarray] = {}
    meter = LoadMeter(lambda: [os.getpid()])
    cases = [(variant, key, profile) for variant in ("default", "modes")
             for key, (_, profile) in SCANS.items()]
    cases += [("default", key, sensor.profile) for key, sensor in ONBOARDED.items()]
    for variant, key, profile in cases:
        files, version = version_files(stores[variant], profile)
        case = f"{key}_{variant}"
        res = runner.run(f"inprocess.{case}", partial(
            inprocess, files, version, bodies[key], repeat, meter))
        labels[case] = res.pop("labels")
        print(f"in-process {case}: {res['stages_ms']}", flush=True)
    return labels


def measure_http(runner: PhaseRunner, doc: dict[str, Any], stores: dict[str, Any],
                 bodies: dict[str, bytes], truth: dict[str, np.ndarray], work: Path,
                 args: argparse.Namespace) -> None:
    """Phases ``http.<scan>_<variant>`` (1 worker; the :data:`ONBOARDED` scans with the default
    store only) and ``http.<scan>_concurrent`` (2 workers), peak RSS per worker, and whether
    every HTTP answer had the in-process labels."""
    doc["rss_mib"] = {}
    match = True
    for variant in ("default", "modes"):
        with serve(stores[variant], 1, work) as run:
            meter = LoadMeter(partial(_own_pids, run))
            for key, (_, profile) in SCANS.items():
                if variant == "modes" and key == "vlp" and not stores["differ"]:
                    continue
                case = f"{key}_{variant}"
                res = runner.run(f"http.{case}", partial(
                    http_sequential, run, bodies[key], profile, args.requests, 10, meter))
                match &= bool(np.array_equal(res.pop("_labels"), truth[case]))
                print(f"http {case}: {res['latency_ms']}", flush=True)
            if variant == "default":
                for key, sensor in ONBOARDED.items():
                    doc["onboarded"][key]["routed_without_sensor"] = routed_to(
                        run, bodies[key])
                    res = runner.run(f"http.{key}_default", partial(
                        http_sequential, run, bodies[key], sensor.profile, args.requests, 10,
                        meter))
                    match &= bool(np.array_equal(res.pop("_labels"), truth[f"{key}_default"]))
                    print(f"http {key}_default: {res['latency_ms']}", flush=True)
            doc["rss_mib"][f"{variant}_1w"] = [peak_rss_mib(p) for p in run.worker_pids()]
    with serve(stores["default"], 2, work) as run:
        meter = LoadMeter(partial(_own_pids, run))
        for key, (_, profile) in SCANS.items():
            res = runner.run(f"http.{key}_concurrent", partial(
                http_concurrent, run, bodies[key], profile, args.clients, args.per_client,
                meter))
            print(f"http {key}_concurrent: {res['scans_per_s']} scans/s "
                  f"{res['latency_ms']}", flush=True)
        doc["rss_mib"]["default_2w"] = [peak_rss_mib(p) for p in run.worker_pids()]
    doc["labels_match_inprocess"] = match


def measure_reference(runner: PhaseRunner, doc: dict[str, Any], stores: dict[str, Any],
                      args: argparse.Namespace) -> None:
    """Phases ``reference.<scan>_<threads>t``: the reference workload with 1 and 2 threads."""
    meter = LoadMeter(lambda: [os.getpid()])
    for key, (rel, profile) in SCANS.items():
        vdir = Path(stores["default"]) / profile / str(stores["profiles"][profile]["version"])
        scale = doc["inprocess"][f"{key}_default"]["intensity_scale"]
        for threads in (1, 2):
            res = runner.run(f"reference.{key}_{threads}t", partial(
                reference, args.data / rel, vdir, scale, threads, args.reference_repeat,
                meter))
            print(f"reference {key} {threads} thread(s): {res['total_ms']}", flush=True)


def derive(doc: dict[str, Any]) -> None:
    """Speed-ups and the largest peak RSS from the phases' measurements."""
    ours = doc["http"]["os1_default"]["latency_ms"]["p50"]
    r1 = doc["reference"]["os1_1t"]["total_ms"]["p50"]
    r2 = doc["reference"]["os1_2t"]["total_ms"]["p50"]
    ours_inprocess = doc["inprocess"]["os1_default"]["stages_ms"]["total"]
    doc["speedup"] = {
        "os1_inprocess_vs_1thread": round(r1 / ours_inprocess, 2),
        "os1_inprocess_vs_2threads": round(r2 / ours_inprocess, 2),
        "os1_vs_1thread": round(r1 / ours, 2),
        "os1_vs_2threads": round(r2 / ours, 2),
        "os1_vs_best": round(min(r1, r2) / ours, 2),
        "vlp_vs_best": round(
            min(doc["reference"]["vlp_1t"]["total_ms"]["p50"],
                doc["reference"]["vlp_2t"]["total_ms"]["p50"])
            / doc["http"]["vlp_default"]["latency_ms"]["p50"], 2),
    }
    doc["rss_mib_max"] = max(x for v in doc["rss_mib"].values() for x in v)


def main(argv: list[str] | None = None) -> int:
    """Runs every phase, writes ``--out`` and returns the exit status (see the module doc)."""
    ap = argparse.ArgumentParser(description="lidarseg end-to-end benchmark")
    ap.add_argument("--data", type=Path, default=REPO.parent / "shared" / "data")
    ap.add_argument("--store", type=Path, default=REPO / "model_store")
    ap.add_argument("--out", type=Path, default=REPO / "bench" / "results.json")
    ap.add_argument("--requests", type=int, default=300, help="sequential requests per case")
    ap.add_argument("--per-client", type=int, default=100,
                    help="requests per client in the concurrent case")
    ap.add_argument("--clients", type=int, default=4)
    ap.add_argument("--repeat", type=int, default=40, help="in-process repetitions")
    ap.add_argument("--reference-repeat", type=int, default=15)
    ap.add_argument("--retries", type=int, default=DEFAULT_RETRIES,
                    help="how many times a disturbed phase is measured again")
    ap.add_argument("--retry-wait", type=float, default=DEFAULT_RETRY_WAIT_S,
                    help="seconds to wait before measuring a disturbed phase again")
    args = ap.parse_args(argv)
    if args.retries < 0 or args.retry_wait < 0:
        ap.error("--retries and --retry-wait must be non-negative")

    bodies = {}
    rels = {key: rel for key, (rel, _) in SCANS.items()}
    rels.update({key: sensor.scan for key, sensor in ONBOARDED.items()})
    for key, rel in rels.items():
        path = args.data / rel
        if not path.is_file():
            raise SystemExit(f"missing scan {path}: pass --data pointing at the shared data")
        bodies[key] = path.read_bytes()

    doc: dict[str, Any] = {"machine": machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                           "retries": args.retries, "retry_wait_s": args.retry_wait}
    runner = PhaseRunner(doc, args.retries, args.retry_wait,
                         log=lambda msg: print(msg, flush=True))
    with tempfile.TemporaryDirectory(prefix="lidarseg-bench-") as tmp:
        work = Path(tmp)
        stores = prepare_stores(args.store, work)
        source = args.store.resolve()
        shown = source.relative_to(REPO) if source.is_relative_to(REPO) else source
        doc["stores"] = {"source": str(shown), "profiles": stores["profiles"],
                         "modes_differs_from_default": stores["differ"]}
        print("store:", json.dumps(doc["stores"]["profiles"]), flush=True)
        doc["onboarded"] = onboard(stores["default"], args.data, protected=args.store)
        print("registered:", json.dumps(doc["onboarded"]), flush=True)
        truth = measure_inprocess(runner, stores, bodies, args.repeat)
        measure_http(runner, doc, stores, bodies, truth, work, args)
        measure_reference(runner, doc, stores, args)
        doc["overload"] = overload.run(args.data, args.store, work)  # issue 15, its own targets

    derive(doc)
    doc["machine"]["load_avg_end"] = [round(x, 2) for x in os.getloadavg()]
    doc["targets"] = check_targets(doc)
    status, why = verdict(doc)
    doc["result"] = {"exit_status": status, "lines": why}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=2) + "\n")
    print()
    print(table(doc))
    print(overload.table(doc["overload"]))
    print(f"\nwritten {args.out}\n")
    print("\n".join(why))
    return status


if __name__ == "__main__":
    raise SystemExit(main())
