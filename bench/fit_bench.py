"""``make bench-fit``: streamed fused fits on 16 and 128 labelled scans (issue 13's targets).

Scans: distinct copies of the real labelled RELLIS-3D OS1-64 scan rotated about z
(:mod:`bench.fit_data`); the HDL-64E phase uses the three SemanticKITTI scans and their
copies. Each fit is the real command, ``lidarseg fit fused --scans-dir DIR --no-cache``, run
as a child process on a private copy of ``model_store/`` (nothing is published into the repo's
store). Measured per run:

* peak RSS of the fit's process tree (the command and any Dask worker processes, sampled every
  100 ms; the largest sum seen),
* the report's stage times (``streaming.stage_seconds``): ``featurise`` (pass 1: read,
  featurise, sample rows), ``fit`` (the fold models and the shipped one), ``score`` (pass 2),
* foreign CPU: cores used by processes outside the fit's tree during it (other jobs on the
  shared machine); a run above :data:`DISTURBED_CORES` is flagged and its targets do not count.

Targets: peak RSS from 16 to 128 scans grows <= 20 % (in-process, one core); one core
featurises >= 4 scans per second (pass 1, in-process, pinned to one core, single-threaded
libraries); 2 Dask workers give >= 1.7x the per-scan throughput (pass 1 + pass 2) of 1.
Exit 0 when every target passes undisturbed, 1 when one fails undisturbed, 3 when a run was
disturbed and no target failed.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import psutil

from bench.fit_data import write_copies

ROOT = Path(__file__).resolve().parents[1]
MIB = 1 << 20
DISTURBED_CORES = 0.25
SINGLE = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
EXIT_PASS, EXIT_FAIL, EXIT_DISTURBED = 0, 1, 3


def _tree(proc: psutil.Process) -> list[psutil.Process]:
    try:
        return [proc, *proc.children(recursive=True)]
    except psutil.Error:
        return []


def run_fit(store: Path, scans: Path, sensor: str, *, workers: int | None = None,
            one_core: bool = False, ontology: str = "rellis") -> dict[str, Any]:
    """One ``lidarseg fit fused`` on a copy of ``store``; its measurements."""
    with tempfile.TemporaryDirectory(prefix="bench-fit-") as tmp:
        work = Path(shutil.copytree(store, Path(tmp) / "store"))
        cmd = [sys.executable, "-m", "app", "fit", "fused", "--sensor", sensor, "--scans-dir",
               str(scans), "--store", str(work), "--no-cache", "--ontology", ontology]
        if workers is not None:
            cmd += ["--workers", str(workers)]
        env = {**os.environ, **SINGLE} if one_core or workers is not None else dict(os.environ)
        busy0 = _busy()
        t0 = time.perf_counter()
        # Output to files, not pipes: the progress bars of a long fit would fill a pipe that
        # is read only at the end, and the fit would block writing to it.
        out_f = open(Path(tmp) / "stdout", "w+")  # noqa: SIM115 - closed below
        err_f = open(Path(tmp) / "stderr", "w+")  # noqa: SIM115
        proc = subprocess.Popen(
            cmd, cwd=ROOT, env=env, stdout=out_f, stderr=err_f, text=True,
            preexec_fn=(lambda: os.sched_setaffinity(0, {0})) if one_core else None,
        )
        ps = psutil.Process(proc.pid)
        peak = 0
        cpu: dict[int, float] = {}
        while proc.poll() is None:
            rss = 0
            for p in _tree(ps):
                try:
                    rss += p.memory_info().rss
                    c = p.cpu_times()
                    cpu[p.pid] = c.user + c.system
                except psutil.Error:
                    continue
            peak = max(peak, rss)
            time.sleep(0.1)
        proc.wait()
        wall = time.perf_counter() - t0
        busy = _busy() - busy0
        for f in (out_f, err_f):
            f.seek(0)
        out, err = out_f.read(), err_f.read()
        out_f.close()
        err_f.close()
    if proc.returncode != 0:
        raise RuntimeError(f"fit failed ({proc.returncode}): {err[-2000:]}")
    result = json.loads(out)
    streaming = result["report"]["streaming"]
    stages = streaming["stage_seconds"]
    n = int(streaming["scans"])
    own = sum(cpu.values())
    foreign = max(0.0, busy - own) / wall
    return {
        "scans": n, "where": streaming["where"], "one_core": one_core,
        "wall_s": round(wall, 1), "stage_seconds": stages,
        "featurise_scans_per_s": round(n / stages["featurise"], 2),
        "per_scan_scans_per_s": round(n / (stages["featurise"] + stages["score"]), 2),
        "peak_rss_mib": round(peak / MIB, 1),
        "foreign_cores": round(foreign, 3), "disturbed": foreign > DISTURBED_CORES,
    }


def _busy() -> float:
    t = psutil.cpu_times()
    return float(sum(t) - t.idle - getattr(t, "iowait", 0.0))


def bench(data: Path, store: Path, small: int = 16, large: int = 128,
          log: Any = print) -> dict[str, Any]:
    doc: dict[str, Any] = {"machine": {"cpus": os.cpu_count(),
                                       "memory_gib": round(psutil.virtual_memory().total
                                                           / (1 << 30), 1)},
                           "runs": {}}
    with tempfile.TemporaryDirectory(prefix="bench-fit-data-") as tmp:
        folders = {}
        for n in (small, large):
            folders[n] = Path(tmp) / f"os1-{n}"
            write_copies(data, folders[n], "ouster-os1-64", n)
        kitti = Path(tmp) / f"hdl-{small}"
        write_copies(data, kitti, "velodyne-hdl64e", small)
        plan = [
            (f"os1_{small}_in_process_one_core", folders[small], "ouster-os1-64", None, True,
             "rellis"),
            (f"os1_{large}_in_process_one_core", folders[large], "ouster-os1-64", None, True,
             "rellis"),
            (f"os1_{large}_dask_1_worker", folders[large], "ouster-os1-64", 1, False, "rellis"),
            (f"os1_{large}_dask_2_workers", folders[large], "ouster-os1-64", 2, False, "rellis"),
            (f"hdl64e_{small}_in_process_one_core", kitti, "velodyne-hdl64e", None, True,
             "semantickitti"),
        ]
        for name, folder, sensor, workers, one_core, ontology in plan:
            log(f"{name} ...")
            r = run_fit(store, folder, sensor, workers=workers, one_core=one_core,
                        ontology=ontology)
            doc["runs"][name] = r
            log(f"{name}: {json.dumps(r)}")
    runs = doc["runs"]
    a, b = runs[f"os1_{small}_in_process_one_core"], runs[f"os1_{large}_in_process_one_core"]
    w1, w2 = runs[f"os1_{large}_dask_1_worker"], runs[f"os1_{large}_dask_2_workers"]
    doc["targets"] = {
        "rss_growth_16_to_128": _target(b["peak_rss_mib"] / a["peak_rss_mib"] - 1.0, "<=",
                                        0.20, a, b),
        "one_core_featurise_scans_per_s": _target(b["featurise_scans_per_s"], ">=", 4.0, b),
        "two_workers_speed_up": _target(w2["per_scan_scans_per_s"] / w1["per_scan_scans_per_s"],
                                        ">=", 1.7, w1, w2),
    }
    return doc


def _target(value: float, op: str, bound: float, *runs: dict[str, Any]) -> dict[str, Any]:
    ok = value <= bound if op == "<=" else value >= bound
    # Foreign load moves every number, ratios either way: a disturbed run decides nothing.
    disturbed = any(r["disturbed"] for r in runs)
    return {"value": round(value, 3), "target": f"{op} {bound}",
            "status": "DISTURBED" if disturbed else ("PASS" if ok else "FAIL")}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--store", default="model_store")
    p.add_argument("--small", type=int, default=16)
    p.add_argument("--large", type=int, default=128)
    p.add_argument("--out", default="bench/fit_results.json")
    args = p.parse_args(argv)
    doc = bench(Path(args.data), Path(args.store), args.small, args.large,
                log=lambda m: print(m, file=sys.stderr, flush=True))
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n")
    for name, t in doc["targets"].items():
        print(f"{name}: {t['value']} (target {t['target']}): {t['status']}", file=sys.stderr)
    statuses = {t["status"] for t in doc["targets"].values()}
    if "FAIL" in statuses:
        return EXIT_FAIL
    return EXIT_DISTURBED if "DISTURBED" in statuses else EXIT_PASS


if __name__ == "__main__":
    raise SystemExit(main())
