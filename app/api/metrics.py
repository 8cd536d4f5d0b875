"""Prometheus metrics (each defined once, here) and the per-request observability middleware.

Labels are low-cardinality on purpose: ``endpoint`` is the route template (``/profiles/{name}``),
never the raw path; ``profile`` is a profile name from the store; ``kind`` an error class.

Several uvicorn workers: when ``PROMETHEUS_MULTIPROC_DIR`` is set before the worker processes
start (``lidarseg serve --workers N`` does it), prometheus-client writes every value to per-process
mmap files in that folder and :func:`render` aggregates them with a ``MultiProcessCollector``, so
whichever worker answers ``GET /metrics`` reports the whole server.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import re
import threading
import time
import uuid
from collections.abc import Mapping

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client import multiprocess as prom_multiprocess
from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

access_log = logging.getLogger("lidarseg.access")

#: Request latency buckets (seconds): dense around the 25-70 ms budgets, up to a 2 s refit-era tail.
LATENCY_BUCKETS = (
    0.005, 0.01, 0.015, 0.02, 0.025, 0.03, 0.035, 0.05, 0.07, 0.1, 0.15, 0.25, 0.5, 1.0, 2.0, 5.0,
)
#: Pipeline stage buckets (seconds): stages take from ~0.1 ms (classify) to tens of ms (normals).
STAGE_BUCKETS = (0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.015, 0.025, 0.05, 0.1, 0.25, 1.0)

REQUESTS = Counter(
    "lidarseg_requests_total",
    "HTTP requests answered, by route template, method and status.",
    ["endpoint", "method", "status"],
)
REQUEST_DURATION = Histogram(
    "lidarseg_request_duration_seconds",
    "Wall time from request start to the end of the response, by route template and profile.",
    ["endpoint", "profile"],
    buckets=LATENCY_BUCKETS,
)
POINTS = Counter("lidarseg_points_total", "Points segmented, by profile.", ["profile"])
ERRORS = Counter("lidarseg_errors_total", "Error responses, by kind of error.", ["kind"])
# "max" across the live workers: during a roll-out a version is reported as long as one worker
# serves it. Live, and the files of dead workers dropped at scrape time (render): with "max", a
# SIGKILLed worker's last values stayed for good, and a rolled-back version showed as served.
PROFILE_INFO = Gauge(
    "lidarseg_profile_info",
    "1 for the profile version this server serves, 0 for one it served before.",
    ["profile", "version"],
    multiprocess_mode="livemax",
)
STAGE_SECONDS = Histogram(
    "lidarseg_stage_seconds",
    "Wall time of one processing stage of /segment (decode, pipeline stages, encode).",
    ["stage"],
    buckets=STAGE_BUCKETS,
)

#: Queue buckets (seconds): the default bound is 100 ms (LIDARSEG_MAX_QUEUE_MS).
QUEUE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0)
QUEUE_SECONDS = Histogram(
    "lidarseg_queue_seconds",
    "Time an admitted /segment scan waited for a pipeline slot (also when it waited in vain).",
    buckets=QUEUE_BUCKETS,
)
REJECTED = Counter(
    "lidarseg_rejected_total",
    "Scans refused with 503 because the pipeline was busy: 'expected_wait' at arrival, "
    "'waited' after waiting out the bound.",
    ["reason"],
)

#: The ``profile`` label of requests that did not go through a profile.
NO_PROFILE = "none"
#: The ``endpoint`` label of requests that matched no route.
UNMATCHED = "unmatched"
#: ``request.state`` key: the route template of a request answered before the router ran.
ROUTE_PATH = "route_path"

_profile_lock = threading.Lock()
_profile_shown: dict[str, str] = {}  # profile -> version label currently set to 1


def multiprocess_dir() -> str | None:
    """The multiprocess folder when prometheus-client runs in multiprocess mode, else None."""
    path = os.environ.get("PROMETHEUS_MULTIPROC_DIR")
    return path if path and os.path.isdir(path) else None


def render() -> tuple[bytes, str]:
    """(Prometheus text exposition, its content type) for every worker of this server."""
    path = multiprocess_dir()
    if path is None:
        return generate_latest(REGISTRY), CONTENT_TYPE_LATEST
    forget_dead_workers(path)
    registry = CollectorRegistry()
    prom_multiprocess.MultiProcessCollector(registry, path=path)
    return generate_latest(registry), CONTENT_TYPE_LATEST


_LIVE_FILE = re.compile(r"gauge_live[a-z]+_(\d+)\.db")


def forget_dead_workers(path: str) -> None:
    """Drop the live-gauge files of worker processes that are gone (killed, restarted by
    uvicorn): nothing else calls prometheus-client's ``mark_process_dead`` for them."""
    for name in os.listdir(path):
        found = _LIVE_FILE.fullmatch(name)
        if found is not None and not _alive(int(found.group(1))):
            prom_multiprocess.mark_process_dead(int(found.group(1)), path)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: alive
    return True


def show_profiles(serving: Mapping[str, int | None]) -> None:
    """Set ``lidarseg_profile_info`` to 1 for each serving (profile, version), 0 for replaced ones.

    ``serving`` maps profile name -> serving version (None: nothing loaded).
    """
    with _profile_lock:
        for name in set(_profile_shown) | set(serving):
            old = _profile_shown.get(name)
            version = serving.get(name)
            new = str(version) if version is not None else None
            if old == new:
                continue
            if old is not None:
                # Series cannot be removed in multiprocess mode: zero marks "no longer served".
                PROFILE_INFO.labels(name, old).set(0)
                del _profile_shown[name]
            if new is not None:
                PROFILE_INFO.labels(name, new).set(1)
                _profile_shown[name] = new


# The labelled children of the per-request metrics, each looked up once: ``labels()`` checks
# and str()-converts its values and takes a lock on every call, a dozen times per /segment
# (measured: 45 -> 22 us per request). The label values are low-cardinality (above); the
# caches are bounded all the same.
_request_count = functools.lru_cache(maxsize=1024)(REQUESTS.labels)
_request_duration = functools.lru_cache(maxsize=1024)(REQUEST_DURATION.labels)
_stage_seconds = functools.lru_cache(maxsize=256)(STAGE_SECONDS.labels)
points_of = functools.lru_cache(maxsize=256)(POINTS.labels)


def observe_stages(timing_ms: Mapping[str, float]) -> None:
    """Record per-stage wall times given in milliseconds."""
    for stage, ms in timing_ms.items():
        _stage_seconds(stage).observe(ms / 1e3)


def count_error(kind: str) -> None:
    ERRORS.labels(kind).inc()


_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,128}$")


def request_id_from(headers: Headers) -> str:
    """The client's X-Request-ID when it is a sane token, else a fresh one (32 hex digits)."""
    given = headers.get("x-request-id", "")
    return given if _REQUEST_ID.fullmatch(given) else uuid.uuid4().hex


def request_state(scope: Scope) -> dict[str, object]:
    """The per-request state dict (``request.state``) shared by middleware, routes and handlers."""
    state: dict[str, object] = scope.setdefault("state", {})
    return state


class ObservabilityMiddleware:
    """Request id, request metrics and one JSON access-log line per request (never the body).

    Routes add ``profile`` and ``points`` to ``request.state``; the route template comes from
    the matched route that the router leaves in the scope.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        rid = request_id_from(Headers(scope=scope))
        state = request_state(scope)
        state["request_id"] = rid
        status = 500  # what the client gets when the app raises (the 500 handler answers)

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = MutableHeaders(scope=message)
                headers["X-Request-ID"] = rid
                # Every answer's type is the declared one, JSON errors included (audit).
                headers["X-Content-Type-Options"] = "nosniff"
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            duration = time.perf_counter() - start
            route = scope.get("route")
            # A request answered before routing (the admission gate) names its route itself.
            endpoint = str(getattr(route, "path", "") or state.get(ROUTE_PATH) or UNMATCHED)
            profile = str(state.get("profile") or NO_PROFILE)
            method = str(scope.get("method", ""))
            _request_count(endpoint, method, str(status)).inc()
            _request_duration(endpoint, profile).observe(duration)
            record = {
                "event": "request",
                "request_id": rid,
                "method": method,
                "route": endpoint,
                "status": status,
                "duration_ms": round(duration * 1e3, 3),
                "points": state.get("points"),
                "profile": state.get("profile"),
            }
            # The message is the JSON line itself; a JSON formatter merges ``fields`` instead.
            access_log.info(json.dumps(record, separators=(",", ":")), extra={"fields": record})
