"""Security and caching headers of the HTML pages (the viewer and the calibration reports).

Set per route, not by a middleware: ``/docs`` (FastAPI's Swagger UI) loads its scripts from a
CDN and would break under these policies.
"""

from __future__ import annotations

#: Every HTML page and static asset: the browser takes the declared type, never a guessed one
#: (a report rendering attacker-chosen text, or a ``.js`` asset, is never sniffed into another).
NOSNIFF = {"X-Content-Type-Options": "nosniff"}

#: Directives every page shares: nothing else may frame, re-base or post the page anywhere.
_COMMON = "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"

#: The viewer: its own module scripts only, its own API, its own and ``data:`` images (the
#: ``data:,`` favicon; the .label download is a navigation to a blob URL, not an image). Inline
#: *styles* are allowed because the legend's colour swatches are ``style``
#: attributes that viewer.js writes through ``innerHTML``; scripts stay ``'self'`` only.
VIEWER_CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
    f"img-src 'self' data:; connect-src 'self'; {_COMMON}"
)

#: A calibration report: no script at all; its one ``<style>`` block and swatch ``style``
#: attributes, and its plots as inline ``data:`` PNGs.
REPORT_CSP = f"default-src 'none'; style-src 'unsafe-inline'; img-src data:; {_COMMON}"


def html_headers(csp: str, cache_control: str) -> dict[str, str]:
    """The headers of an HTML response under ``csp`` with ``cache_control``."""
    return {**NOSNIFF, "Content-Security-Policy": csp, "Cache-Control": cache_control}
