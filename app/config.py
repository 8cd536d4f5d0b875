"""Service settings (environment variables with the ``LIDARSEG_`` prefix), injected, not global."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_STORE = Path(__file__).resolve().parent.parent / "model_store"


class Settings(BaseSettings):
    """Runtime configuration. Every field can be set as ``LIDARSEG_<FIELD>``."""

    # An empty variable (compose passes ${LIDARSEG_ADMIN_TOKEN:-}) means "unset", not "".
    model_config = SettingsConfigDict(env_prefix="LIDARSEG_", extra="ignore", env_ignore_empty=True)

    store: Path = DEFAULT_STORE
    admin_token: SecretStr | None = None
    max_body_bytes: int = Field(64 * 1024 * 1024, gt=0)
    max_points: int = Field(2_000_000, gt=0)
    #: Upload limit per multipart part on /calibrate (bytes).
    max_part_bytes: int = Field(64 * 1024 * 1024, gt=0)
    #: How often workers look for a newly activated profile version (seconds).
    reload_interval_s: float = Field(1.0, gt=0)
    #: onnxruntime intra-op threads per session (1 = one core per worker).
    ort_threads: int = Field(1, ge=1)
    log_level: str = "info"

    # ---------------------------------------------------------------- load (SPEC "Load")
    #: Where /segment's decode -> labels runs: "process" (default: pipeline child processes,
    #: one per slot, so no scan can stall the event loop, hold the GIL or outlive its CPU
    #: budget) or "thread" (in this process's threadpool: no isolation, no CPU budget; for
    #: tests and embedding).
    pipeline: Literal["process", "thread"] = "process"
    #: Scans in the pipeline at once (None: the usable cores divided by the server's workers,
    #: at least 1; ``lidarseg serve`` passes the worker count in LIDARSEG_SERVER_WORKERS).
    pipeline_slots: int | None = Field(None, ge=1, le=64)
    #: Number of uvicorn workers sharing the machine (set by ``lidarseg serve``).
    server_workers: int = Field(1, ge=1)
    #: A scan whose expected wait for a slot exceeds this gets 503 with Retry-After at once,
    #: and one still waiting after it gets the same (ms; one sensor period at 10 Hz).
    max_queue_ms: float = Field(100.0, gt=0)
    #: CPU seconds one scan may use (decode, segment, encode; every thread of its slot)
    #: before it is abandoned with 422 (process pipeline only).
    scan_cpu_budget_s: float = Field(1.5, gt=0)
    #: A pipeline child whose resident memory exceeds this after a scan is replaced (MiB).
    slot_max_rss_mib: float = Field(1024.0, gt=0)
    #: Refits (/calibrate, POST /profiles with paired scans) at once per worker, each in a
    #: child process of its own; one more gets 503 with Retry-After at once.
    max_refits: int = Field(2, ge=1, le=64)

    # ---------------------------------------------------------------- connections
    #: Request head (request line + headers) limits: bytes and header lines.
    max_header_bytes: int = Field(64 * 1024, ge=1024)
    max_headers: int = Field(100, ge=8)
    #: Seconds a connection may take to send a complete request head (slowloris, idle).
    head_timeout_s: float = Field(10.0, gt=0)
    #: Seconds a /segment or /calibrate upload may take once its head has arrived.
    body_timeout_s: float = Field(60.0, gt=0)
    #: Open connections per worker (None: 1,000, and never within 64 of the file limit).
    max_connections: int | None = Field(None, ge=1)
    #: Seconds a SIGTERM waits for in-flight requests before the worker exits.
    graceful_shutdown_s: float = Field(10.0, gt=0)
