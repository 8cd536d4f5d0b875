"""``GET /profiles/{name}/{version}/report``: the calibration report of one version as HTML (open).

The page is built from the version's own files (``report.json``, ``profile.json``,
``modes.json``, ``q.json``) by :mod:`app.reports`. What depends on those files only — tables and
plots, about a second of matplotlib — is cached per (store, profile, version, checksums), once
per worker process: versions are immutable. The active badge and the version list change with
every activation, rollback or refit, so they are read from the store and filled in on every
request. The response is never cached for long: ``Cache-Control: no-cache`` with an ``ETag`` of
everything the page shows (a browser revalidates and gets a 304 while nothing changed). Name and
version go through the store's validation (``[a-z0-9][a-z0-9-]*``, positive integers): nothing
outside the model store is read.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from typing import Annotated

import anyio
import anyio.to_thread
from fastapi import APIRouter, Header, Path
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse, Response

from app.api.deps import ServiceDep
from app.api.headers import REPORT_CSP, html_headers
from app.api.schemas import error_responses
from app.errors import Overloaded
from app.pipeline.segmenter import MODES_FILE, PROFILE_FILE, Q_FILE, REPORT_FILE
from app.reports.html import VersionPage
from app.service import LidarSegService
from app.store import parse_version

router = APIRouter(tags=["reports"])

#: The files a report page is drawn from (the α network is not needed).
REPORT_INPUTS = (REPORT_FILE, PROFILE_FILE, MODES_FILE, Q_FILE)

#: Revalidate on every use: the live part changes without the URL changing.
REPORT_CACHE_CONTROL = "no-cache"
#: Requests that may wait for a page to be rendered, per worker; more get 503 at once. A page
#: costs ~1 s of matplotlib, one at a time: rendered in the shared threadpool, 44 clients
#: cycling through a store's 98 uncached pages held every thread, and GET /profiles and the
#: admin activation waited 3.6-17 s behind them (audit). They now wait in the event loop,
#: on a limiter of their own.
MAX_RENDER_WAITERS = 4


class ReportCache:
    """Rendered version pages (without their live part), least recently used first out;
    thread-safe; one render per key at a time.

    Keys hold the version's checksums file digest, so a store rebuilt under the same version
    numbers (``make model-store``) can never serve a stale page.
    """

    def __init__(self, max_pages: int = 32) -> None:
        self.max_pages = max_pages
        self._pages: OrderedDict[tuple[str, str, int, str], VersionPage] = OrderedDict()
        self._lock = threading.Lock()
        self._render_lock = threading.Lock()
        self.renders = 0

    @staticmethod
    def digest(service: LidarSegService, name: str, version: int) -> str:
        """SHA-256 of the version's checksums (NotFound / ModelLoadError from the store)."""
        sums = service.store.checksums(name, version)  # NotFound for unknown profiles / versions
        return hashlib.sha256(repr(sorted(sums.items())).encode()).hexdigest()

    @staticmethod
    def _key(service: LidarSegService, name: str, version: int,
             digest: str) -> tuple[str, str, int, str]:
        return (str(service.store.root.resolve()), name, version, digest)

    def cached(self, service: LidarSegService, name: str, version: int,
               digest: str) -> VersionPage | None:
        """The cached part of the page when it is rendered already, else None."""
        return self._lookup(self._key(service, name, version, digest))

    def _lookup(self, key: tuple[str, str, int, str]) -> VersionPage | None:
        with self._lock:
            if key in self._pages:
                self._pages.move_to_end(key)
                return self._pages[key]
        return None

    def page(self, service: LidarSegService, name: str, version: int,
             digest: str | None = None) -> VersionPage:
        """The cached part of the page of ``name`` version ``version`` (rendered if needed)."""
        store = service.store
        digest = digest or self.digest(service, name, version)
        key = self._key(service, name, version, digest)
        found = self._lookup(key)
        if found is not None:
            return found
        with self._render_lock:  # concurrent first requests render once
            found = self._lookup(key)
            if found is not None:
                return found
            sums = store.checksums(name, version)
            files = {f: store.read_file(name, version, f) for f in REPORT_INPUTS if f in sums}
            # matplotlib is imported on the first report, not at start-up (~0.6 s per worker)
            from app.reports.html import render_version_page

            page = render_version_page(name, version, files)
            self.renders += 1
            with self._lock:
                self._pages[key] = page
                while len(self._pages) > self.max_pages:
                    self._pages.popitem(last=False)
        return page


#: One cache per worker process.
CACHE = ReportCache()
#: Renders running or waiting in this worker (the event loop's thread only changes it).
_waiting = 0
_limiter: anyio.CapacityLimiter | None = None


async def _rendered(service: LidarSegService, name: str, version: int,
                    digest: str) -> VersionPage:
    """The page rendered on a one-thread limiter of its own (see MAX_RENDER_WAITERS)."""
    global _waiting, _limiter
    if _waiting >= MAX_RENDER_WAITERS:
        raise Overloaded(f"{_waiting} report pages are being drawn in this worker; retry in "
                         "a few seconds (pages already drawn are answered at once)", 2)
    if _limiter is None:
        _limiter = anyio.CapacityLimiter(1)
    _waiting += 1
    try:
        return await anyio.to_thread.run_sync(CACHE.page, service, name, version, digest,
                                              limiter=_limiter)
    finally:
        _waiting -= 1


def _live(service: LidarSegService, name: str,
          version: int) -> tuple[str, int | None, list[int]]:
    """(the version's digest, the ACTIVE version, every version): store reads."""
    return (CACHE.digest(service, name, version), service.store.active_version(name),
            service.store.versions(name))


def _etag(digest: str, active: int | None, versions: list[int]) -> str:
    """A strong validator of everything the page shows: the version's files and the live part."""
    shown = f"{digest}|{active}|{','.join(map(str, versions))}"
    return '"' + hashlib.sha256(shown.encode()).hexdigest()[:32] + '"'


def _matches(if_none_match: str | None, etag: str) -> bool:
    """RFC 9110 If-None-Match: ``*`` or a list of (weak or strong) tags, weak comparison."""
    if not if_none_match:
        return False
    tags = [t.strip().removeprefix("W/") for t in if_none_match.split(",")]
    return "*" in tags or etag in tags


@router.get(
    "/profiles/{name}/{version}/report",
    response_class=HTMLResponse,
    summary="Calibration report of one version: plots and tables (HTML)",
    responses={
        200: {"description": "a self-contained HTML page (images inline)",
              "content": {"text/html": {"schema": {"type": "string"}}}},
        304: {"description": "not modified (If-None-Match matched the page's ETag)"},
        **error_responses(404, 422, 503),
    },
)
async def report_page(
    name: Annotated[str, Path(description="profile name, e.g. ouster-os1-64")],
    version: Annotated[str, Path(description="positive integer")],
    service: ServiceDep,
    if_none_match: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> Response:
    v = parse_version(version)
    # Live: read on every request (ACTIVE and the version folders), after the version exists.
    digest, active, versions = await run_in_threadpool(_live, service, name, v)
    etag = _etag(digest, active, versions)
    headers = {**html_headers(REPORT_CSP, REPORT_CACHE_CONTROL), "ETag": etag}
    if _matches(if_none_match, etag):
        return Response(status_code=304, headers=headers)
    page = CACHE.cached(service, name, v, digest) or await _rendered(service, name, v, digest)
    html = page.with_live(active=active == v, active_version=active, versions=versions)
    return HTMLResponse(html, headers=headers)
