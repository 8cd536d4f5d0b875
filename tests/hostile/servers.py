"""Real server processes for the overload and connection tests, on loopback only.

Like :func:`tests.e2e.server.start_server` (same command, same store copy, same stop), plus an
optional file-descriptor limit for the server process (``ulimit -n``), and helpers that watch
``/healthz`` while an attack runs.
"""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from tests.api.helpers import TOKEN
from tests.e2e.server import REPO, Server, free_port, stop_server, wait_ready

__all__ = ["HealthProbe", "Server", "start_limited", "stop_server"]


def start_limited(template: tuple[Path, bool], workdir: Path, env: dict[str, str],
                  nofile: int | None = None) -> Server:
    """``python -m app serve`` (1 worker) over a copy of the store, with ``env`` and, when
    given, RLIMIT_NOFILE = ``nofile``; waits for /readyz."""
    src, real = template
    store = Path(shutil.copytree(src, workdir / "store", ignore=shutil.ignore_patterns(".lock")))
    port = free_port()
    log = workdir / "server.log"
    full_env = {**os.environ, "LIDARSEG_ADMIN_TOKEN": TOKEN, "LIDARSEG_RELOAD_INTERVAL_S": "0.2",
                "PYTHONUNBUFFERED": "1", **env}
    full_env.pop("PROMETHEUS_MULTIPROC_DIR", None)

    def limit() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    cmd = [sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--store", str(store)]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, cwd=REPO, env=full_env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=limit)
    return wait_ready(Server(f"http://127.0.0.1:{port}", store, log, proc, real))


class HealthProbe:
    """GET /healthz every 10 ms on its own connection while the ``with`` block runs; keeps
    every latency (ms) and every failure."""

    def __init__(self, url: str) -> None:
        self.url = url
        self.latencies_ms: list[float] = []
        self.failures: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        with httpx.Client(base_url=self.url, timeout=10) as http:
            while not self._stop.is_set():
                t0 = time.perf_counter()
                try:
                    r = http.get("/healthz")
                    if r.status_code != 200:
                        self.failures.append(f"status {r.status_code}")
                except httpx.HTTPError as exc:
                    self.failures.append(repr(exc))
                self.latencies_ms.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.01)

    def __enter__(self) -> HealthProbe:
        self._thread.start()
        time.sleep(0.1)
        return self

    def __exit__(self, *exc: object) -> None:
        time.sleep(0.1)
        self._stop.set()
        self._thread.join(timeout=30)

    @property
    def worst_ms(self) -> float:
        return max(self.latencies_ms, default=0.0)


@contextmanager
def health_probe(url: str) -> Iterator[HealthProbe]:
    with HealthProbe(url) as probe:
        yield probe
