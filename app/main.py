"""The ASGI application: ``create_app(settings)`` (tests, embedding) and ``app_factory`` (uvicorn).

Nothing heavy happens at import or in ``create_app``: the lifespan builds the service, loads the
active profiles (``service.start``), starts the pipeline slots (:mod:`app.api.pipeline`: child
processes by default) behind their admission (:mod:`app.api.admission`), and then polls the
store every ``reload_interval_s`` so that every worker process picks up a newly activated
version on its own.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
from collections.abc import AsyncIterator

from fastapi import Depends, FastAPI
from starlette.concurrency import run_in_threadpool

from app import __version__
from app.api.admission import Admission
from app.api.errors import install_error_handlers
from app.api.gate import AdmissionGate
from app.api.head import HeadAsGetMiddleware
from app.api.limits import BodyLimitMiddleware
from app.api.metrics import ObservabilityMiddleware, show_profiles
from app.api.pipeline import Pipeline, ProcessPipeline, ThreadPipeline, default_slots
from app.api.query import refuse_unexpected_query
from app.api.routes import reports, router, viewer
from app.config import Settings
from app.logs import configure_logging
from app.service import LidarSegService

log = logging.getLogger("lidarseg.main")


def _serving_versions(service: LidarSegService) -> dict[str, int | None]:
    return {name: seg.version for name, seg in service.registry.serving().items()}


def _show_serving(service: LidarSegService) -> None:
    show_profiles(_serving_versions(service))


def _start(service: LidarSegService) -> None:
    try:
        service.start()
    except Exception:
        # Stay alive (liveness 200, readiness 503 with the reason); the reload loop retries.
        log.exception("loading the model store failed; the service is not ready")
    _show_serving(service)


def freeze_heap() -> None:
    """Collect, then move every surviving object out of the garbage collector's reach.

    The startup heap (FastAPI, pydantic, numpy, the loaded profiles: ~160,000 objects) only
    ever grows, yet each full collection traverses all of it. Requests leave a little cyclic
    garbage behind, so without this a full collection ran on the event loop every ~300
    OS1-64 requests and took ~130 ms (measured: 0.45 ms of worker CPU per request, and a
    130 ms stall for whichever requests were in flight). Frozen objects are still freed by
    reference counting; only cycles among them would never be collected, hence the
    ``collect`` first; :func:`refreeze_heap` after a reload.
    """
    gc.collect()
    gc.freeze()


def refreeze_heap() -> None:
    """Freeze the heap again after the serving versions changed, so that the new version's
    objects are out of the collector's reach too.

    Only the young generations are collected first (microseconds), not the whole heap: an
    unfreeze and full collection per version change held the event loop 118-290 ms
    (session 7's audit: /healthz waited that long at each activation or new profile). A
    replaced version's frozen objects are freed by reference counting (measured: they hold no
    cycles), so nothing that a full collection would find is kept."""
    gc.collect(1)
    gc.freeze()


async def _reload_loop(service: LidarSegService, interval_s: float, freeze: bool) -> None:
    """Follow the store's ACTIVE files forever (cancelled at shutdown); with ``freeze``,
    refreeze the heap once the serving versions changed (here, or through an admin route of
    this worker)."""
    frozen = _serving_versions(service)
    while True:
        await asyncio.sleep(interval_s)
        try:
            changed = await run_in_threadpool(service.refresh)
        except Exception:
            log.exception("refreshing the profiles failed; the serving versions stay")
            continue
        if changed:
            _show_serving(service)
        if freeze and (serving := _serving_versions(service)) != frozen:
            refreeze_heap()
            frozen = serving


def create_app(
    settings: Settings | None = None, service: LidarSegService | None = None,
    *, freeze: bool = False,
) -> FastAPI:
    """The FastAPI application over ``settings`` (or a ready-made ``service``, e.g. in tests).

    ``freeze``: once started (and after each reload that changes the serving profiles),
    exempt the heap from garbage collection (:func:`freeze_heap`); for a server process, not
    for a test process that starts many applications.
    """
    if settings is None:
        settings = service.settings if service is not None else Settings()
    cfg = settings

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc = service if service is not None else LidarSegService(cfg)
        slots = default_slots(cfg)
        # Waiting scans hold their bodies: at most 8 per slot besides the running ones.
        admission = Admission(slots, cfg.max_queue_ms / 1e3, max_waiting=8 * slots)
        pipeline: Pipeline
        if service is not None or cfg.pipeline == "thread":
            # A service object handed in (tests, embedding) lives in this process only.
            pipeline = ThreadPipeline(svc, slots, admission.release)
        else:
            pipeline = ProcessPipeline(cfg, slots, admission.release)
        # The slots (a forkserver importing the pipeline, then one child per slot) start
        # while this process loads its own copy of the store.
        await asyncio.gather(run_in_threadpool(_start, svc), pipeline.start())
        app.state.admission, app.state.pipeline = admission, pipeline
        app.state.service = svc
        if freeze:
            freeze_heap()
        task = asyncio.create_task(_reload_loop(svc, cfg.reload_interval_s, freeze))
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
            app.state.service = None
            app.state.admission = app.state.pipeline = None
            await pipeline.close()

    app = FastAPI(
        title="lidarseg",
        version=__version__,
        summary="Off-road LiDAR intensity-based semantic segmentation",
        lifespan=lifespan,
        # Every route refuses a query name it does not take (422), before its own dependencies
        # and before its body is read (app.api.query).
        dependencies=[Depends(refuse_unexpected_query)],
        # A 404 that names the endpoint instead of a redirect built from the Host header
        # (app.api.errors.not_found_message).
        redirect_slashes=False,
    )
    app.state.settings = settings
    app.state.service = None
    app.state.admission = None
    app.state.pipeline = None
    install_error_handlers(app)
    app.include_router(router)
    app.include_router(reports.router)
    app.include_router(viewer.router)
    app.mount("/static", viewer.static_files(), name="static")
    # Added last = outermost: the request log and metrics also see the body-limit 413s and
    # the admission gate's 503s (a refused scan never reaches the router).
    app.add_middleware(HeadAsGetMiddleware)
    app.add_middleware(AdmissionGate, state=app.state)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(ObservabilityMiddleware)
    return app


def tune_allocator() -> None:
    """Keep freed scan-sized buffers in the process instead of returning them to the kernel.

    Every scan allocates a few dozen arrays of 0.5-2 MiB; with glibc's defaults each one is a
    fresh mmap, i.e. ~1,100 page faults per scan (measured: -2.4 ms per OS1-64 request, +10 MiB
    RSS with these settings). No-op where glibc's ``mallopt`` is unavailable.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return
    try:
        libc = ctypes.CDLL(name)
        m_trim_threshold, m_mmap_threshold = -1, -3
        libc.mallopt(m_mmap_threshold, 64 * 1024 * 1024)
        libc.mallopt(m_trim_threshold, 64 * 1024 * 1024)
    except (OSError, AttributeError):
        return


def app_factory() -> FastAPI:
    """Entry point for ``uvicorn.run("app.main:app_factory", factory=True, workers=N)``."""
    tune_allocator()
    settings = Settings()
    configure_logging(settings.log_level)
    return create_app(settings, freeze=True)
