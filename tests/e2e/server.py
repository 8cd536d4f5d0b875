"""Running the real server as a subprocess: start on a free port over a copy of a store, stop.

The server is started through the CLI (``python -m app serve``) with ``LIDARSEG_ADMIN_TOKEN``
set, in its own process group so that stopping it also stops its uvicorn workers.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx

from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE

REPO = Path(__file__).resolve().parents[2]
#: The store the e2e servers copy: the repository's ``model_store/`` unless
#: ``LIDARSEG_E2E_STORE`` names another one (e.g. a freshly built store).
REPO_STORE = Path(os.environ.get("LIDARSEG_E2E_STORE", REPO / "model_store"))
STARTUP_TIMEOUT_S = 60.0
#: Body limit of the module server (bytes): above a 2 MiB OS1 scan, far below the default.
BODY_LIMIT = 8 << 20


@dataclass
class Server:
    url: str
    store: Path
    log: Path
    proc: subprocess.Popen[bytes]
    #: True when the store is the repository's real, data-fitted one.
    real_store: bool

    def log_tail(self, n: int = 40) -> str:
        try:
            return "\n".join(self.log.read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return "(no log)"


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def usable_store(store: Path) -> bool:
    s = ModelStore(store)
    return all(s.has_profile(p) and s.active_version(p) is not None for p in (OUSTER, VELODYNE))


def start_server(template: tuple[Path, bool], workdir: Path, *, workers: int = 1,
                 env: dict[str, str] | None = None) -> Server:
    """Copy the store and run ``python -m app serve`` on it; waits for /readyz."""
    src, real = template
    store = Path(shutil.copytree(src, workdir / "store", ignore=shutil.ignore_patterns(".lock")))
    port = free_port()
    log = workdir / "server.log"
    full_env = {
        **os.environ,
        "LIDARSEG_ADMIN_TOKEN": TOKEN,
        "LIDARSEG_RELOAD_INTERVAL_S": "0.2",
        "PYTHONUNBUFFERED": "1",
        **(env or {}),
    }
    full_env.pop("PROMETHEUS_MULTIPROC_DIR", None)
    cmd = [sys.executable, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port),
           "--store", str(store), "--workers", str(workers)]
    with open(log, "wb") as fh:
        proc = subprocess.Popen(cmd, cwd=REPO, env=full_env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)
    return wait_ready(Server(f"http://127.0.0.1:{port}", store, log, proc, real))


def wait_ready(server: Server) -> Server:
    """``server`` once its /readyz answers 200; AssertionError with its log if it exits or is
    not ready within STARTUP_TIMEOUT_S (then it is stopped)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        if server.proc.poll() is not None:
            raise AssertionError(
                f"server exited with {server.proc.returncode}:\n{server.log_tail()}")
        try:
            if httpx.get(server.url + "/readyz", timeout=2).status_code == 200:
                return server
        except httpx.HTTPError:
            pass
        if time.monotonic() > deadline:
            stop_server(server)
            raise AssertionError(f"server not ready after {STARTUP_TIMEOUT_S} s:\n"
                                 f"{server.log_tail()}")
        time.sleep(0.2)


def stop_server(server: Server) -> None:
    """SIGTERM the server's process group (uvicorn and its workers), then SIGKILL if needed."""
    if server.proc.poll() is not None:
        return
    pgid = os.getpgid(server.proc.pid)
    os.killpg(pgid, signal.SIGTERM)
    try:
        server.proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        os.killpg(pgid, signal.SIGKILL)
        server.proc.wait(timeout=5)


