"""The service's log lines: one JSON object per line on stderr, in every process of a worker
(the event loop's, the pipeline slots', a refit's), for its own records and Python's warnings.

Light on purpose (standard library only): a refit's child process configures it without
importing the web stack.
"""

from __future__ import annotations

import json
import logging
import sys
import time
import warnings
from pathlib import Path
from typing import Any


class JsonLogFormatter(logging.Formatter):
    """One JSON object per line; records logged with ``extra={"fields": {...}}`` merge them."""

    def format(self, record: logging.LogRecord) -> str:
        doc: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
        }
        fields = getattr(record, "fields", None)
        if isinstance(fields, dict):
            doc.update(fields)
        else:
            doc["msg"] = record.getMessage()
        if record.exc_info:
            doc["exc"] = self.formatException(record.exc_info)
        return json.dumps(doc, separators=(",", ":"), default=str)


def configure_logging(level: str) -> None:
    """JSON lines on stderr for the ``lidarseg`` loggers and for Python warnings (once per
    process)."""
    logger = logging.getLogger("lidarseg")
    if any(getattr(h, "_lidarseg", False) for h in logger.handlers):
        return
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonLogFormatter())
    handler._lidarseg = True  # type: ignore[attr-defined]
    logger.addHandler(handler)
    logger.setLevel(level.upper())
    logger.propagate = False
    warnings.showwarning = log_warning


def log_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                file: Any = None, line: str | None = None) -> None:
    """A Python warning as a ``lidarseg.warnings`` log line (the ``warnings.showwarning``
    hook): hostile input makes numpy warn (an overflowing cast, NaN into an integer), and the
    default hook would print the installation's absolute path and source line to stderr
    outside the JSON log. The line names the module instead, as ``app.formats.pcd:<line>``."""
    logging.getLogger("lidarseg.warnings").warning(
        "%s: %s (%s:%d)", category.__name__, message, module_of(filename), lineno)


def module_of(filename: str) -> str:
    """The name of the imported module whose source is ``filename`` (its file name when none
    is: warnings are rare, one per place, so the scan of ``sys.modules`` costs nothing)."""
    for name, module in list(sys.modules.items()):
        if getattr(module, "__file__", None) == filename:
            return name
    return Path(filename).name


def uvicorn_log_config(level: str) -> dict[str, Any]:
    """``uvicorn.run(log_config=...)``: uvicorn's own records (start-up, shutdown, its
    warnings on refused framing and unsupported upgrades) as the same JSON lines on stderr,
    instead of its ``INFO:     ...`` text lines between the service's JSON ones. Its access
    log stays off: the app writes its own request log."""
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "formatters": {"json": {"()": f"{__name__}.JsonLogFormatter"}},
        "handlers": {"default": {"class": "logging.StreamHandler", "formatter": "json",
                                 "stream": "ext://sys.stderr"}},
        "loggers": {
            "uvicorn": {"handlers": ["default"], "level": level.upper(), "propagate": False},
            "uvicorn.error": {"level": level.upper()},
            "uvicorn.access": {"handlers": [], "propagate": False},
        },
    }

