"""The short soak (issue 6, item 4): ``bench/soak.py`` with 4 clients for 8 s in the suite.

The full run (8 clients x 60 s) is ``make soak``. Same script, same real server process
(``tests/e2e/server.py``) over a copy of the default store, real RELLIS-3D scans when
``../shared/data`` holds them. Zero failed requests, the refit published and served under load,
and no memory growth beyond the script's limits.
"""

from __future__ import annotations

import asyncio
from collections.abc import Iterator
from pathlib import Path

import httpx
import psutil
import pytest

from bench.soak import load_workload, rss_mib, soak
from tests.api.helpers import TOKEN
from tests.conftest import DATA_DIR
from tests.e2e.server import Server, start_server, stop_server

pytestmark = pytest.mark.e2e


def _pss_mib(pid: int) -> float:
    """Proportional set size of ``pid`` and its descendants (MiB)."""
    main = psutil.Process(pid)
    total = 0
    for p in [main, *main.children(recursive=True)]:
        for line in Path(f"/proc/{p.pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                total += int(line.split()[1])
    return total / 1024


@pytest.fixture(scope="module")
def soak_server(e2e_store_template: tuple[Path, bool],
                tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    # The soak is about failures and memory, not overload: a queue bound far above what a
    # refit on the same two cores can cause (with the default 100 ms such scans get 503s).
    srv = start_server(e2e_store_template, tmp_path_factory.mktemp("soak"),
                       env={"LIDARSEG_MAX_QUEUE_MS": "5000"})
    try:
        yield srv
    finally:
        stop_server(srv)


def test_short_soak_has_no_failures_and_no_memory_growth(soak_server: Server) -> None:
    workload = load_workload(DATA_DIR if DATA_DIR.is_dir() else None)
    report = asyncio.run(soak(soak_server.url, soak_server.proc.pid, clients=4, duration_s=8.0,
                              workload=workload, token=TOKEN, warmup_s=3.0,
                              max_rss_growth_mib=128.0, max_steady_growth_mib=48.0))
    print({k: report[k] for k in ("requests", "throughput_rps", "failed", "rss_mib")})
    assert report["failed"] == 0, report["failures"]
    endpoints = report["endpoints"]
    assert set(endpoints) == {"segment", "profiles", "metrics", "refit"}
    assert all(e["requests"] > 0 and e["failed"] == 0 for e in endpoints.values())
    assert report["refit"]["status"] == 201 and report["refit"]["served_after"] is True
    assert report["ok"], report["rss_mib"]
    # The server is still whole afterwards.
    assert httpx.get(f"{soak_server.url}/readyz").status_code == 200
    # The 400 MiB per-worker budget is the benchmark's to measure (`make bench`); here one
    # worker also ran a refit and 4 concurrent scans, so only a sanity bound holds. The worker
    # and its pipeline processes share their libraries' pages: their RSS summed counts those
    # several times, their proportional set sizes (PSS) once.
    assert _pss_mib(soak_server.proc.pid) < 900, rss_mib(soak_server.proc.pid)


def test_the_soak_refuses_non_loopback_targets() -> None:
    workload = load_workload(None)
    with pytest.raises(SystemExit, match="loopback"):
        asyncio.run(soak("http://192.0.2.1:8000", 1, clients=1, duration_s=0.1,
                         workload=workload, token=None))
