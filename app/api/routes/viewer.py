"""The scan viewer: ``GET /`` (the page), ``/static/*`` (its assets), ``/viewer/ontology``.

The page (``app/static``: plain HTML, CSS and ES modules, no CDN, no build step) posts a scan
file to ``/segment?xyz=true`` with ``Accept: application/x-npy`` and draws the returned
per-point x, y, z and labels itself (bird's-eye view and a rotatable 3D view). The class names
and colours come from ``/viewer/ontology`` (:mod:`app.reports.ontology`), the one source the
report plots use too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query
from fastapi.staticfiles import StaticFiles
from starlette.responses import Response
from starlette.types import Receive, Scope, Send

from app.api.headers import NOSNIFF, VIEWER_CSP, html_headers
from app.reports.ontology import ontology_json

#: The viewer's assets (shipped as package data, see pyproject's package-data).
STATIC_DIR = Path(__file__).resolve().parents[2] / "static"

router = APIRouter(tags=["viewer"])


@router.get("/", include_in_schema=False)
def index(
    renderer: Annotated[str | None, Query(
        include_in_schema=False,
        description="read by the page's script (app/static/viewer.js), not here")] = None,
) -> Response:
    """The viewer page (``?renderer=`` is the page script's: declared so that the query check,
    app/api/query.py, knows it). Sent whole, whatever ``Range`` asks (see _WholeFiles)."""
    # no-cache: the page is tiny and must follow the assets of the running version.
    return Response((STATIC_DIR / "index.html").read_bytes(), media_type="text/html",
                    headers=html_headers(VIEWER_CSP, "no-cache"))


@router.get("/viewer/ontology", summary="RELLIS-3D class ids, names and colours (RGB 0-255)")
def ontology() -> dict[str, Any]:
    return ontology_json()


class _NoSniffStaticFiles(StaticFiles):
    """Static files with ``X-Content-Type-Options: nosniff``: a module script or stylesheet is
    used only when served with its own type; always sent whole.

    Starlette answers a ``Range`` it cannot parse (``bytes=abc``, ``items=0-1``) with a
    plain-text 400 and one past the end with an empty 416, outside the JSON error contract;
    RFC 9110 lets a server ignore ``Range``, and these files are a few KiB, so it is dropped.
    """

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            scope = {**scope, "headers": [(k, v) for k, v in scope["headers"]
                                          if k not in (b"range", b"if-range")]}
        await super().__call__(scope, receive, send)

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers.update(NOSNIFF)
        return response


def static_files() -> StaticFiles:
    """The ``/static`` mount of the viewer's assets."""
    return _NoSniffStaticFiles(directory=STATIC_DIR)
