"""Every error is ``{"error": one sentence}``: domain errors by the one table, validation,
unknown routes, and unexpected exceptions (500 with a request id, traceback only in the log)."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app import errors as domain
from app.api.errors import error_kind, validation_message
from app.main import create_app
from tests.api.helpers import assert_error, make_settings


@pytest.fixture
def app_with_faults(store_dir: Path) -> TestClient:
    app = create_app(make_settings(store_dir))

    def boom() -> None:
        raise RuntimeError("secret detail at /srv/internal/path.py")

    def raise_domain(kind: str) -> None:
        cls = getattr(domain, kind)
        raise cls(f"a {kind} happened; do something about it")

    app.add_api_route("/boom", boom)
    app.add_api_route("/raise/{kind}", raise_domain)
    return TestClient(app, raise_server_exceptions=False)


def test_unexpected_exception_is_500_with_request_id(
    app_with_faults: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.ERROR, logger="lidarseg.api"):
        resp = app_with_faults.get("/boom", headers={"X-Request-ID": "req-42"})
    msg = assert_error(resp, 500)
    assert msg == "internal error; see the server log (request id req-42)"
    assert "secret" not in resp.text and "RuntimeError" not in resp.text
    assert resp.headers["X-Request-ID"] == "req-42"
    logged = [r for r in caplog.records if r.name == "lidarseg.api"]
    assert logged and logged[0].exc_info is not None and "req-42" in logged[0].getMessage()


@pytest.mark.parametrize(
    "kind",
    ["BadInput", "PayloadTooLarge", "UnsupportedMediaType", "InvalidParameter", "NotFound",
     "Unauthorized", "Forbidden", "Conflict", "NotReady", "StoreWriteError"],
)
def test_domain_errors_use_the_one_table(app_with_faults: TestClient, kind: str) -> None:
    exc = getattr(domain, kind)("x")
    resp = app_with_faults.get(f"/raise/{kind}")
    msg = assert_error(resp, domain.http_status(exc))
    assert msg == f"a {kind} happened; do something about it"
    if kind == "Unauthorized":
        assert resp.headers["WWW-Authenticate"].startswith("Bearer")


def test_unknown_endpoint_and_method(client: TestClient) -> None:
    assert_error(client.get("/no/such/thing"), 404, contains="/no/such/thing")
    resp = client.get("/segment")
    assert_error(resp, 405, contains="POST")
    assert "POST" in resp.headers["Allow"]


def test_validation_message_names_each_parameter() -> None:
    errors = [
        {"loc": ("query", "intensity_scale"), "msg": "Input should be greater than 0",
         "type": "greater_than", "input": "-1"},
        {"loc": ("query", "sensor"), "msg": "Field required", "type": "missing", "input": None},
    ]
    assert validation_message(errors) == (
        "query parameter 'intensity_scale' is invalid: input should be greater than 0 "
        "(got '-1'); query parameter 'sensor' is required"
    )
    assert validation_message([]) == "the request parameters are invalid"


def test_error_kind() -> None:
    assert error_kind(domain.PayloadTooLarge("x")) == "payload_too_large"
    assert error_kind(domain.NotFound("x")) == "not_found"
    assert error_kind(RuntimeError("x")) == "runtime_error"


def test_an_overload_refusal_is_not_logged_as_an_error(
    app_with_faults: TestClient, caplog: pytest.LogCaptureFixture
) -> None:
    """Load shedding is the design working: a 503 with Retry-After, logged at info (an
    operator's error alerts must not fire on every refused scan); a corrupt model's 5xx still
    logs an error."""
    with caplog.at_level(logging.INFO, logger="lidarseg.api"):
        resp = app_with_faults.get("/raise/Overloaded")
        assert resp.status_code == 503 and resp.headers["Retry-After"] == "1"
        app_with_faults.get("/raise/ModelLoadError")
    records = [(r.levelno, r.getMessage()) for r in caplog.records if r.name == "lidarseg.api"]
    refused = [lvl for lvl, msg in records if "refused" in msg]
    failed = [lvl for lvl, msg in records if "ModelLoadError" in msg]
    assert refused == [logging.INFO], records
    assert failed == [logging.ERROR], records


def _served(client: TestClient) -> dict[str, set[str]]:
    """Path template -> methods, from the app's own OpenAPI document (independent of the
    route matching under test); every GET also serves HEAD (app.api.head)."""
    paths = client.app.openapi()["paths"]  # type: ignore[attr-defined]
    served = {path: {m.upper() for m in ops} for path, ops in paths.items()}
    return {path: methods | ({"HEAD"} if "GET" in methods else set())
            for path, methods in served.items()}


def _concrete(template: str) -> str:
    return re.sub(r"\{[^}]+\}", "x1", template)


def _expected_allow(served: dict[str, set[str]], path: str) -> set[str]:
    """Methods of every template whose pattern ({param}: one path segment) matches ``path``."""
    found: set[str] = set()
    for template, methods in served.items():
        if re.fullmatch(re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)), path):
            found |= methods
    return found


@pytest.mark.parametrize("method", ["PUT", "OPTIONS", "DELETE", "PATCH"])
def test_405_on_profiles_lists_get_and_post(client: TestClient, method: str) -> None:
    """Starlette names only the first route whose path matched: it said "allowed: GET"."""
    resp = client.request(method, "/profiles")
    msg = assert_error(resp, 405)
    assert set(resp.headers["Allow"].split(", ")) == {"GET", "HEAD", "POST"}
    assert msg == f"method {method} is not allowed here; allowed: GET, HEAD, POST"


def test_405_allow_is_every_method_served_at_the_path(client: TestClient) -> None:
    served = _served(client)
    paths = sorted({_concrete(t) for t in served})
    assert {"/profiles", "/profiles/x1", "/profiles/x1/activate", "/segment"} <= set(paths)
    assert any(p.startswith("/calibrate/") for p in paths)
    assert _expected_allow(served, "/profiles") == {"GET", "HEAD", "POST"}
    for path in paths:
        expected = _expected_allow(served, path)
        method = next(m for m in ("PUT", "DELETE", "PATCH", "POST", "GET") if m not in expected)
        resp = client.request(method, path)
        assert resp.status_code == 405, (path, method, resp.text)
        assert set(resp.headers["Allow"].split(", ")) == expected, path
        allowed = resp.json()["error"].split("; allowed: ")[1]
        assert set(allowed.split(", ")) == expected, path


def test_head_is_the_get_without_its_body(client: TestClient) -> None:
    """Every GET endpoint answers HEAD (curl -I, uptime checkers): it was a 405."""
    gets = [t for t, methods in _served(client).items() if "GET" in methods and "{" not in t]
    assert {"/healthz", "/readyz", "/metrics", "/profiles"} <= set(gets)
    for path in gets:
        got, head = client.get(path), client.head(path)
        assert head.status_code == got.status_code, path
        assert head.content == b"", path
        assert head.headers["content-type"] == got.headers["content-type"], path
        if path != "/metrics":  # its counters move between the two requests
            assert head.headers["content-length"] == got.headers["content-length"], path


def test_head_where_no_get_is_served_is_a_405(client: TestClient) -> None:
    resp = client.head("/segment")
    assert resp.status_code == 405 and resp.content == b""
    assert resp.headers["Allow"] == "POST"


@pytest.mark.parametrize("path", ["/healthz/", "/profiles//", "/readyz/"])
def test_a_trailing_slash_is_a_404_naming_the_endpoint(client: TestClient, path: str) -> None:
    """Starlette redirected to the same path on the request's Host: any client could make
    the service send a browser to a host of its choosing."""
    resp = client.get(path, headers={"Host": "evil.example"}, follow_redirects=False)
    msg = assert_error(resp, 404)
    assert "location" not in resp.headers
    assert f"did you mean {path.rstrip('/')!r}?" in msg


def test_an_unknown_path_with_a_slash_names_no_endpoint(client: TestClient) -> None:
    msg = assert_error(client.get("/no/such/"), 404)
    assert "did you mean" not in msg
