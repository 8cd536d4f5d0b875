"""Domain exceptions and the one table that maps them to HTTP statuses.

Numeric code raises these; it never imports FastAPI. The HTTP layer (``app.api``) and the
CLI (``app.cli``) both look the status up with :func:`http_status`, so bad input is a 4xx on
the wire and exit status 2 on the command line, never a traceback.
"""

from __future__ import annotations


class LidarSegError(Exception):
    """Base of every error this package raises on purpose. ``str(e)`` is user-facing."""


class BadInput(LidarSegError):
    """The request body or file is malformed (cannot be decoded as a scan or labels)."""


class PayloadTooLarge(LidarSegError):
    """The body or the scan exceeds a configured limit."""


class UnsupportedMediaType(LidarSegError):
    """The content type or file extension is not one we can decode."""


class InvalidParameter(LidarSegError):
    """A parameter or an uploaded part is well-formed but not acceptable."""


class NoMatchingProfile(InvalidParameter):
    """No sensor profile matches a scan's structure (422); ``candidates`` say what each expects.

    The HTTP body is ``{"error": str(e), "candidates": [...]}`` (see :attr:`details`).
    """

    def __init__(self, message: str, candidates: list[dict[str, object]]) -> None:
        super().__init__(message)
        self.candidates = candidates

    @property
    def details(self) -> dict[str, object]:
        return {"candidates": self.candidates}

    def __reduce__(self) -> tuple[type[NoMatchingProfile], tuple[str, list[dict[str, object]]]]:
        # Rebuilt with its candidates (a pipeline slot pickles it to its worker).
        return type(self), (str(self), self.candidates)


class NotFound(LidarSegError):
    """Unknown sensor profile or version."""


class Unauthorized(LidarSegError):
    """Admin endpoint called without a valid bearer token."""


class Forbidden(LidarSegError):
    """Admin endpoints are disabled (no token configured)."""


class Conflict(LidarSegError):
    """Another writer holds the model store lock."""


class NotReady(LidarSegError):
    """The service has not loaded its active profiles (yet)."""


class Overloaded(NotReady):
    """The scan would wait too long for the pipeline (503 with ``Retry-After``)."""

    def __init__(self, message: str, retry_after_s: int = 1) -> None:
        super().__init__(message)
        #: Whole seconds for the ``Retry-After`` header (HTTP allows no fraction).
        self.retry_after_s = max(1, int(retry_after_s))


class ScanTooExpensive(InvalidParameter):
    """The scan used more than its CPU budget and was abandoned (422)."""


class RequestTimeout(LidarSegError):
    """The client did not send its request (head or body) in time (408)."""


class ModelLoadError(LidarSegError):
    """A stored profile version is corrupt or inconsistent; it is refused, never activated."""


class StoreWriteError(LidarSegError):
    """The model store could not be written (disk full, read-only, ...). Nothing was published."""


class NotFitted(LidarSegError):
    """An estimator was used before ``fit``."""


#: The one mapping from domain errors to HTTP statuses (most specific class wins).
HTTP_STATUS: dict[type[LidarSegError], int] = {
    BadInput: 400,
    Unauthorized: 401,
    Forbidden: 403,
    NotFound: 404,
    Conflict: 409,
    PayloadTooLarge: 413,
    UnsupportedMediaType: 415,
    InvalidParameter: 422,
    NotReady: 503,
    RequestTimeout: 408,
    ModelLoadError: 500,
    StoreWriteError: 507,
    NotFitted: 500,
    LidarSegError: 500,
}


def http_status(exc: BaseException) -> int:
    """HTTP status for ``exc``: the entry of its most specific class in :data:`HTTP_STATUS`."""
    for cls in type(exc).__mro__:
        if cls in HTTP_STATUS:
            return HTTP_STATUS[cls]
    return 500


def is_client_error(exc: BaseException) -> bool:
    """True when ``exc`` is the caller's fault (a 4xx): the CLI exits 2 for these."""
    return 400 <= http_status(exc) < 500


def first_error(exc: Exception, *, field: bool = True) -> str:
    """The first error of a pydantic ``ValidationError`` (a ValueError) as one clause,
    ``"model: String should have at most 80 characters"`` (without the field with
    ``field=False``); any other ValueError's first line. pydantic's own text lists every error
    over several lines with the input echoed and a URL: no sentence for a client."""
    errors = getattr(exc, "errors", None)
    if callable(errors):
        found = errors()
        if found:
            first = found[0]
            msg = str(first.get("msg", "")).removeprefix("Value error, ")
            loc = ".".join(str(p) for p in first.get("loc", ()))
            return f"{loc}: {msg}" if field and loc else msg
    lines = str(exc).splitlines()
    return lines[0] if lines else type(exc).__name__

