"""Schemathesis against the real server's own OpenAPI schema (issue 6, item 2).

One real server process (``tests/e2e/server.py``) over a copy of the default store; its
``/openapi.json`` is loaded as served and every operation gets a bounded number of generated
requests (valid and invalid parameters, random binary scan bodies for every scan media type,
random multipart uploads), sent with the admin token so the admin routes are exercised beyond
their 401. Each answer must pass: no 5xx, a documented status code and content type, a body
that matches the documented schema (``{"error": ...}`` for every error) and invalid data
rejected with a 4xx.

Left out, on purpose: ``positive_data_acceptance``. A scan body is documented as binary (the
schema cannot say "a decodable PLY file"), so random bytes are schema-valid yet rightly
refused with 400; the check would flag correct behaviour. The stateful checks
(``use_after_free``, ``ensure_resource_availability``) need links the schema does not declare.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from app.config import Settings
from app.main import create_app
from tests.api.helpers import TOKEN
from tests.e2e.server import Server, start_server, stop_server

pytestmark = pytest.mark.e2e

#: Examples per operation and generation mode (~1,000 requests in all, ~20 s on 2 cores).
MAX_EXAMPLES = 50


@schemathesis.check
def not_a_server_error_but_overload(ctx: Any, response: Any, case: Any) -> bool | None:
    """No 5xx, except the documented 503 with ``Retry-After`` (SPEC "Load"): the answer to an
    ``X-Deadline-Ms`` the server cannot meet, which the fuzzer generates (e.g. 6 ms)."""
    headers = {k.lower() for k in response.headers}
    if response.status_code == 503 and "retry-after" in headers:
        return None
    return not_a_server_error(ctx, response, case)


CHECKS = [
    not_a_server_error_but_overload,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
]
ADMIN = {"Authorization": f"Bearer {TOKEN}"}
_started: list[float] = []


@pytest.fixture(scope="module")
def fuzz_server(e2e_store_template: tuple[Path, bool],
                tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    srv = start_server(e2e_store_template, tmp_path_factory.mktemp("schema-fuzz"),
                       env={"LIDARSEG_MAX_BODY_BYTES": str(4 << 20)})
    try:
        yield srv
    finally:
        stop_server(srv)


@pytest.fixture(scope="module")
def api_schema(fuzz_server: Server) -> schemathesis.BaseSchema:
    _started.append(time.monotonic())
    return schemathesis.openapi.from_url(f"{fuzz_server.url}/openapi.json")


def _operations() -> list[tuple[str, str]]:
    """(METHOD, path) of every operation, from the same app code the server runs.

    Collected at import for one pytest case per operation (schemathesis' lazy
    ``from_fixture`` loader does not work with pytest 9); the served schema is checked to list
    exactly these.
    """
    return sorted((m.upper(), path) for path, ops in _DOC["paths"].items() for m in ops)


def _negatable(method: str, path: str) -> bool:
    """Whether schemathesis can make a request of this operation invalid.

    Only query parameters and bodies can be: a string path segment is always a string.
    """
    op = _DOC["paths"][path][method.lower()]
    return "requestBody" in op or any(p["in"] == "query" for p in op.get("parameters", []))


_DOC = create_app(Settings(store=Path("unused"))).openapi()
OPERATIONS = _operations()
CASES = [(m, p, GenerationMode.POSITIVE) for m, p in OPERATIONS] + [
    (m, p, GenerationMode.NEGATIVE) for m, p in OPERATIONS if _negatable(m, p)
]


def test_the_served_schema_lists_these_operations(api_schema: schemathesis.BaseSchema) -> None:
    served = sorted((m.upper(), path) for path, ops in api_schema.raw_schema["paths"].items()
                    for m in ops)
    assert served == OPERATIONS


@pytest.mark.parametrize(("method", "path", "mode"), CASES,
                         ids=[f"{mode.value} {m} {p}" for m, p, mode in CASES])
def test_every_operation_conforms_to_its_schema(
    api_schema: schemathesis.BaseSchema, method: str, path: str, mode: GenerationMode
) -> None:
    operation = api_schema[path][method]

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    def run(case: schemathesis.Case) -> None:
        case.call_and_validate(headers=ADMIN, checks=CHECKS, timeout=30)

    run()


def test_server_survived_the_fuzzing(fuzz_server: Server) -> None:
    import httpx

    assert httpx.get(f"{fuzz_server.url}/healthz").status_code == 200
    ready = httpx.get(f"{fuzz_server.url}/readyz")
    assert ready.status_code == 200, ready.text
    assert fuzz_server.proc.poll() is None
    log = fuzz_server.log.read_text(errors="replace")
    assert "Traceback" not in log, fuzz_server.log_tail()
    statuses: dict[int, int] = {}
    for line in log.splitlines():
        if line.startswith("{") and '"event":"request"' in line:
            status = int(json.loads(line)["status"])
            statuses[status] = statuses.get(status, 0) + 1
    print(f"schemathesis: {sum(statuses.values())} requests, statuses {sorted(statuses.items())}"
          + (f", {time.monotonic() - _started[0]:.1f} s" if _started else ""))
    if _started:  # the fuzzing ran in this session: it really reached the server
        assert sum(statuses.values()) >= 10 * len(CASES)
        # 503s are the deadline refusals above (each with Retry-After, checked there).
        assert not [s for s in statuses if s >= 500 and s != 503], statuses
