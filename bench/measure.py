"""How the benchmark measures: latency percentiles, per-stage medians, the CPU that other
processes use during a phase (:class:`LoadMeter`) and the retries of disturbed phases
(:class:`PhaseRunner`). ``Server-Timing`` headers are read with the client's own parser,
:func:`app.client.parse_server_timing`.
"""

from __future__ import annotations

import contextlib
import os
import statistics
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import psutil

#: Foreign CPU (cores, averaged over a phase) above which a phase is flagged as disturbed.
DISTURBED_CORES = 0.25


#: How many times a disturbed phase is measured again before the run gives up on it.
DEFAULT_RETRIES = 2


#: Seconds to wait before measuring a disturbed phase again: foreign load on the shared
#: machine comes in bursts (another engineer's test run), and waiting lets a burst pass.
DEFAULT_RETRY_WAIT_S = 10.0


def percentiles(values_ms: list[float]) -> dict[str, float]:
    """p50/p90/p99/mean/min/max of latencies in ms (linear interpolation, numpy's default)."""
    a = np.asarray(values_ms, dtype=np.float64)
    if a.size == 0:
        return {}
    p50, p90, p99 = np.percentile(a, [50, 90, 99])
    return {
        "p50": round(float(p50), 3),
        "p90": round(float(p90), 3),
        "p99": round(float(p99), 3),
        "mean": round(float(a.mean()), 3),
        "min": round(float(a.min()), 3),
        "max": round(float(a.max()), 3),
    }


def median_stages(samples: list[dict[str, float]]) -> dict[str, float]:
    """Per-key median (ms) over dicts of stage timings, keys in first-seen order."""
    keys: list[str] = []
    for s in samples:
        keys.extend(k for k in s if k not in keys)
    return {
        k: round(statistics.median([s[k] for s in samples if k in s]), 3) for k in keys
    }


class LoadMeter:
    """CPU seconds used during a phase by processes that are not ours (other jobs).

    ``own`` returns the pids whose CPU counts as ours (this process, the server, its workers).
    """

    def __init__(self, own: Callable[[], list[int]]) -> None:
        self.own = own

    @staticmethod
    def _busy() -> float:
        t = psutil.cpu_times()
        return float(sum(t) - t.idle - getattr(t, "iowait", 0.0))

    @staticmethod
    def _cpu(pids: list[int]) -> dict[int, float]:
        out = {}
        for pid in pids:
            with contextlib.suppress(psutil.Error):
                c = psutil.Process(pid).cpu_times()
                out[pid] = c.user + c.system
        return out

    @contextlib.contextmanager
    def phase(self, into: dict[str, Any]) -> Iterator[None]:
        pids = self.own()
        own0, busy0, t0 = self._cpu(pids), self._busy(), time.perf_counter()
        yield
        own1, busy1, wall = self._cpu(pids), self._busy(), time.perf_counter() - t0
        own = sum(own1[p] - own0[p] for p in own1 if p in own0)
        foreign = max(0.0, (busy1 - busy0) - own) / max(wall, 1e-9)
        into["foreign_cores"] = round(foreign, 3)
        into["load_avg_1m"] = round(os.getloadavg()[0], 2)
        into["disturbed"] = foreign > DISTURBED_CORES


class PhaseRunner:
    """Runs the benchmark's phases, again while they are disturbed, and records them.

    ``run(name, measure)`` calls ``measure()`` (a dict with the :meth:`LoadMeter.phase`
    fields) up to ``1 + retries`` times, waiting ``wait_s`` before each retry, and stops at
    the first undisturbed attempt. When every attempt was disturbed it keeps the least
    disturbed one, still flagged. The kept result goes to ``doc[section][case]`` for a name
    ``"<section>.<case>"``, with ``attempts`` (the foreign cores of every attempt), and a
    summary to ``doc["phases"][name]``, which :func:`check_targets` and :func:`verdict` read.
    """

    def __init__(self, doc: dict[str, Any], retries: int = DEFAULT_RETRIES,
                 wait_s: float = DEFAULT_RETRY_WAIT_S,
                 sleep: Callable[[float], None] = time.sleep,
                 log: Callable[[str], None] = print) -> None:
        if retries < 0 or wait_s < 0:
            raise ValueError("retries and wait_s must be non-negative")
        self.doc, self.retries, self.wait_s = doc, retries, wait_s
        self.sleep, self.log = sleep, log

    def run(self, name: str, measure: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        section, dot, case = name.partition(".")
        if not (section and dot and case):
            raise ValueError(f"phase names are '<section>.<case>', got {name!r}")
        attempts: list[float] = []
        kept: dict[str, Any] | None = None
        for attempt in range(1, self.retries + 2):
            res = measure()
            foreign = float(res["foreign_cores"])
            attempts.append(foreign)
            if kept is None or not res["disturbed"] or foreign < kept["foreign_cores"]:
                kept = res
            if not res["disturbed"]:
                break
            if attempt <= self.retries:
                self.log(f"{name}: disturbed (other processes used {foreign:.2f} cores > "
                         f"{DISTURBED_CORES}); measuring it again in {self.wait_s:g} s "
                         f"(attempt {attempt + 1} of {self.retries + 1})")
                self.sleep(self.wait_s)
            else:
                self.log(f"{name}: still disturbed after {attempt} attempts (foreign cores "
                         f"{', '.join(f'{a:.2f}' for a in attempts)})")
        assert kept is not None  # the loop runs at least once
        kept["attempts"] = attempts
        self.doc.setdefault(section, {})[case] = kept
        self.doc.setdefault("phases", {})[name] = {
            "disturbed": bool(kept["disturbed"]),
            "foreign_cores": kept["foreign_cores"],
            "attempts": len(attempts),
        }
        return kept
