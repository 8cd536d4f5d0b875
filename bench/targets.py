"""What a benchmark run is checked against (:data:`TARGETS`), its verdict and exit status, and
the table it prints (:func:`table`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from bench.measure import DISTURBED_CORES
from bench.results_doc import lookup

#: Exit statuses of :func:`main` (2 is argparse's usage error).
EXIT_PASS, EXIT_FAIL, EXIT_DISTURBED = 0, 1, 3


@dataclass(frozen=True)
class Target:
    """One of the issue's targets: ``value(key) op bound``.

    ``phases`` are the phases (``"<section>.<case>"``) the value is computed from: the check
    counts only when each of them ran undisturbed. A latency measured under foreign load says
    nothing about our code, and a ratio to the reference is even wrong-way round (other jobs
    slow the reference's threads more than our path, so the speed-up *improves* under load).
    """

    name: str
    key: str
    op: str  # "<=" or ">="
    bound: float
    phases: tuple[str, ...] = ()


#: The issue's targets.
TARGETS: tuple[Target, ...] = (
    Target("OS1-64 default profile, 1 worker, p50 (ms)", "http.os1_default.latency_ms.p50",
           "<=", 35, ("http.os1_default",)),
    Target("OS1-64 default profile, 1 worker, p99 (ms)", "http.os1_default.latency_ms.p99",
           "<=", 70, ("http.os1_default",)),
    Target("OS1-64 mode-table path, 1 worker, p50 (ms)", "http.os1_modes.latency_ms.p50",
           "<=", 25, ("http.os1_modes",)),
    Target("VLP-32C default profile, 1 worker, p50 (ms)", "http.vlp_default.latency_ms.p50",
           "<=", 40, ("http.vlp_default",)),
    # Issue 12: a sensor registered with lidarseg profiles create, its own 128 x 1024 frame.
    Target("OS2-128 registered profile, 1 worker, p50 (ms)", "http.os2_default.latency_ms.p50",
           "<=", 35, ("http.os2_default",)),
    # One core each: the worker runs on one core, so does the 1-thread reference; the 2-thread
    # reference (both cores) is reported beside it.
    # Like for like: the reference workload is a computation on the decoded scan in one
    # process, so it is compared with our in-process decode -> labels on the same core (the
    # ratio to our HTTP p50, which adds the transport the reference never pays, is reported too).
    Target("speed-up over the 1-core reference, OS1-64, in-process",
           "speedup.os1_inprocess_vs_1thread", ">=", 8,
           ("inprocess.os1_default", "reference.os1_1t")),
    Target("2 workers x 4 clients, OS1-64 scans/s", "http.os1_concurrent.scans_per_s",
           ">=", 50, ("http.os1_concurrent",)),
    # Peak memory, not time: other jobs on the machine do not change it.
    Target("peak RSS per worker (MiB)", "rss_mib_max", "<=", 400),
)


def check_targets(doc: dict[str, Any],
                  targets: tuple[Target, ...] = TARGETS) -> list[dict[str, Any]]:
    """Each target's value and status: ``PASS``; ``FAIL`` (missed on undisturbed measurements,
    or not measured at all); ``DISTURBED`` (a phase it reads was disturbed or never recorded
    in ``doc["phases"]``: the value proves nothing, whichever side of the bound it is on).
    ``pass`` is true for ``PASS`` only."""
    phases = doc.get("phases", {})
    out = []
    for t in targets:
        value = lookup(doc, t.key)
        met = value is not None and (value <= t.bound if t.op == "<=" else value >= t.bound)
        unsure = [p for p in t.phases if phases.get(p, {}).get("disturbed", True)]
        if value is None:
            status = "FAIL"
        elif unsure:
            status = "DISTURBED"
        else:
            status = "PASS" if met else "FAIL"
        out.append({"target": t.name, "key": t.key, "op": t.op, "bound": t.bound,
                    "value": value, "met": bool(met), "status": status,
                    "disturbed_phases": unsure, "pass": status == "PASS"})
    return out


def verdict(doc: dict[str, Any]) -> tuple[int, list[str]]:
    """The run's exit status and the lines that say why (``doc["targets"]`` is checked)."""
    failed = [t for t in doc["targets"] if t["status"] == "FAIL"]
    unsure = [t for t in doc["targets"] if t["status"] == "DISTURBED"]
    phases = doc.get("phases", {})
    disturbed = [n for n, p in phases.items() if p["disturbed"]]
    lines = []
    for t in failed:
        lines.append(f"FAIL: {t['target']}: {_fmt(t['value'])} {t['op']} {t['bound']} missed")
    if not doc.get("labels_match_inprocess", True):
        lines.append("FAIL: the labels over HTTP differ from the in-process labels")
    for n in disturbed:
        p = phases[n]
        lines.append(f"DISTURBED: phase {n}: other processes used {p['foreign_cores']:.2f} "
                     f"cores (> {DISTURBED_CORES}) in each of {p['attempts']} attempt(s)")
    for t in unsure:
        side = "meets" if t["met"] else "misses"
        lines.append(f"NOT CHECKED: {t['target']} (reads disturbed "
                     f"{', '.join(t['disturbed_phases'])}; measured {_fmt(t['value'])}, "
                     f"which {side} {t['op']} {t['bound']})")
    if failed or not doc.get("labels_match_inprocess", True):
        return EXIT_FAIL, ["RESULT: FAIL", *lines]
    if disturbed:
        return EXIT_DISTURBED, [
            "RESULT: DISTURBED (no target failed, but other processes loaded the machine during "
            "the phases below even after retries: run it again on a quieter machine)", *lines]
    retried = sum(p["attempts"] - 1 for p in phases.values())
    return EXIT_PASS, [f"RESULT: PASS (every target met, no phase disturbed; {retried} "
                       "disturbed attempt(s) measured again)"]


def _fmt(v: Any, nd: int = 1) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def _flag(res: dict[str, Any]) -> str:
    """`` *`` for a disturbed phase, ``(n)`` when it took n attempts."""
    n = len(res.get("attempts", ()))
    return (" *" if res.get("disturbed") else "") + (f" ({n})" if n > 1 else "")


def table(doc: dict[str, Any]) -> str:
    m = doc["machine"]
    lines = [
        f"machine: {m['cpu_model']}, {m['cores']} cores ({m['usable_cores']} usable), "
        f"{m['memory_gib']} GiB; load at start {m['load_avg_start']}",
        f"pinned: {', '.join(f'{k}={v}' for k, v in m['pinned_env'].items())} (one core per "
        "worker)",
        "classifier of the default profile: "
        + ", ".join(f"{k} {v['classifier']} (v{v['version']})"
                    for k, v in doc["stores"]["profiles"].items()),
        "registered for the bench (lidarseg profiles create, default store copy): "
        + (", ".join(f"{k} {v['profile']} (v{v['version']}, {v['model']} from {v['from']}; "
                     f"routed without sensor= to "
                     f"{v.get('routed_without_sensor', {}).get('profile', '-')})"
                     for k, v in doc.get("onboarded", {}).items()) or "none"),
        "",
        "HTTP (client-side latency, keep-alive)",
        f"{'case':<16}{'workers':>8}{'clients':>8}{'requests':>9}{'p50 ms':>9}{'p99 ms':>9}"
        f"{'scans/s':>9}{'Mpts/s':>8}{'cpu ms':>8}{'foreign':>9}",
    ]
    for key, res in doc["http"].items():
        lat = res["latency_ms"]
        flag = _flag(res)
        lines.append(
            f"{key:<16}{res['workers']:>8}{res['clients']:>8}{res['requests']:>9}"
            f"{_fmt(lat['p50']):>9}{_fmt(lat['p99']):>9}{_fmt(res['scans_per_s']):>9}"
            f"{res['points_per_s'] / 1e6:>8.2f}{_fmt(res.get('server_cpu_ms_per_request')):>8}"
            f"{_fmt(res.get('foreign_cores'), 2):>9}{flag}"
        )
    lines.append("cpu ms: worker CPU per request (all its threads); foreign: cores used by other "
                 "processes during the phase; (n): measured n times, disturbed before")
    over = {k: v["http_overhead_ms"]["p50"] for k, v in doc["http"].items()
            if "http_overhead_ms" in v}
    lines.append("HTTP overhead p50 (latency - server decode+pipeline+encode, ms): " + ", ".join(
        f"{k} {v:.1f}" for k, v in over.items()))
    lines.append("peak RSS per worker (MiB): " + ", ".join(
        f"{k}: {'/'.join(_fmt(x) for x in v)}" for k, v in doc["rss_mib"].items()))
    lines += ["", "in-process stages (median ms, one core)"]
    cases = list(doc["inprocess"])
    stages: list[str] = []
    for c in cases:
        stages.extend(s for s in doc["inprocess"][c]["stages_ms"] if s not in stages)
    lines.append(f"{'stage':<14}" + "".join(f"{c:>16}" for c in cases))
    for s in stages:
        lines.append(f"{s:<14}" + "".join(
            f"{_fmt(doc['inprocess'][c]['stages_ms'].get(s), 2):>16}" for c in cases))
    lines.append(f"{'foreign':<14}" + "".join(
        f"{_fmt(doc['inprocess'][c].get('foreign_cores'), 2) + _flag(doc['inprocess'][c]):>16}"
        for c in cases))
    lines += ["", "reference workload (open3d KD-tree normals r=0.3 m/10 nn + α net on every "
              "return + nearest mode), median ms"]
    for key, res in doc["reference"].items():
        st = res["stages_ms"]
        lines.append(
            f"{key:<10} {res['points_with_return']:>7} pts  total {res['total_ms']['p50']:7.1f}"
            f"  normals {st['normals']:7.1f}  alpha {st['alpha']:6.1f}"
            f"  foreign {res.get('foreign_cores', 0):.2f}{_flag(res)}"
        )
    sp = doc["speedup"]
    lines.append(f"speed-up OS1-64 (reference p50 / our in-process total, like for like): vs 1 "
                 f"thread {sp['os1_inprocess_vs_1thread']:.1f}x, vs 2 threads "
                 f"{sp['os1_inprocess_vs_2threads']:.1f}x")
    lines.append(f"speed-up OS1-64 (reference p50 / HTTP default p50): vs 1 thread "
                 f"{sp['os1_vs_1thread']:.1f}x, vs 2 threads {sp['os1_vs_2threads']:.1f}x, "
                 f"vs the faster {sp['os1_vs_best']:.1f}x")
    lines += ["", "targets"]
    for t in doc["targets"]:
        lines.append(f"  [{t['status']}] {t['target']}: {_fmt(t['value'])} {t['op']} {t['bound']}")
    if any(p["disturbed"] for p in doc.get("phases", {}).values()):
        lines.append(f"  * other processes used > {DISTURBED_CORES} core during that phase, "
                     "in every attempt: its numbers do not count")
    lines.append(f"labels over HTTP == in-process labels: {doc['labels_match_inprocess']}")
    return "\n".join(lines)
