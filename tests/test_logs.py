"""The JSON log lines, and Python's warnings as log lines without paths."""

from __future__ import annotations

import json
import logging
import warnings

import numpy as np

import app.formats.pcd
from app.logs import JsonLogFormatter, log_warning, module_of


def test_json_log_formatter() -> None:
    fmt = JsonLogFormatter()
    rec = logging.LogRecord("lidarseg.access", logging.INFO, __file__, 1, "ignored", None, None)
    rec.fields = {"route": "/segment", "status": 200}
    line = json.loads(fmt.format(rec))
    assert line["route"] == "/segment" and line["status"] == 200 and line["level"] == "info"
    assert "msg" not in line
    rec = logging.LogRecord("lidarseg.main", logging.ERROR, __file__, 1, "failed %s", ("x",), None)
    line = json.loads(fmt.format(rec))
    assert line["msg"] == "failed x" and line["logger"] == "lidarseg.main"


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_numpy_warning_is_logged_with_its_module_not_its_path() -> None:
    handler = _Records()
    logger = logging.getLogger("lidarseg.warnings")
    logger.addHandler(handler)
    try:
        with warnings.catch_warnings():  # restores showwarning and the filters
            warnings.simplefilter("always")
            warnings.showwarning = log_warning
            np.array([1e300]).astype(np.float32)
    finally:
        logger.removeHandler(handler)
    (record,) = handler.records
    assert record.levelno == logging.WARNING
    msg = record.getMessage()
    assert msg.startswith("RuntimeWarning: overflow encountered in cast ("), msg
    assert "/" not in msg and ".py" not in msg, msg
    line = json.loads(JsonLogFormatter().format(record))
    assert line["logger"] == "lidarseg.warnings" and line["level"] == "warning"


def test_module_of_names_imported_modules_and_only_the_file_name_otherwise() -> None:
    assert module_of(app.formats.pcd.__file__) == "app.formats.pcd"
    assert module_of(np.__file__) == "numpy"
    assert module_of("/srv/secret/layout/thing.py") == "thing.py"
