"""Unknown and repeated query parameters are refused (422, one sentence), on every route.

The allowed names are FastAPI's own (:mod:`app.api.query`): these tests check that the names
the SPEC and the README document (and the clients send) are among them, that anything else
is refused before the body is read, and that a new ``Query`` parameter, of a route or of a
dependency, is taken without a list to update.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated

import pytest
from fastapi import Depends, FastAPI, Query
from fastapi.routing import APIRoute, iter_route_contexts
from fastapi.testclient import TestClient
from pydantic import BaseModel
from starlette.types import Message

from app.api.errors import install_error_handlers
from app.api.query import refuse_unexpected_query, spec_of, unexpected_query
from app.main import create_app
from tests.api.helpers import OUSTER, TOKEN, assert_error, kitti_bytes
from tests.hostile.helpers import assert_sentence
from tests.simulator import SimulatedScan

OCTET = "application/octet-stream"

#: What the SPEC, the README, app/client.py, bench/ and the viewer send, route by route.
DOCUMENTED: dict[tuple[str, str], set[str]] = {
    ("POST", "/segment"): {"sensor", "fields", "intensity_scale", "xyz", "ego_box",
                           "min_confidence"},
    ("POST", "/calibrate/modes"): {"sensor", "activate", "ontology"},
    ("POST", "/calibrate/fused"): {"sensor", "activate", "ontology"},
    ("POST", "/calibrate/q"): {"sensor", "activate"},
    ("POST", "/profiles/{name}/activate"): {"version"},
    ("GET", "/"): {"renderer"},  # read by app/static/viewer.js, not by the route
}

#: Routes that take no query parameter at all.
NO_QUERY = [
    ("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/metrics"), ("GET", "/profiles"),
    ("POST", "/profiles"), ("GET", f"/profiles/{OUSTER}"),
    ("GET", f"/profiles/{OUSTER}/versions/1/report"), ("GET", f"/profiles/{OUSTER}/1/report"),
    ("GET", "/viewer/ontology"),
]


def _specs() -> dict[tuple[str, str], set[str]]:
    specs = {}
    for ctx in iter_route_contexts(create_app().routes):
        route = ctx.original_route
        if isinstance(route, APIRoute):
            for method in route.methods:
                specs[method, route.path] = set(spec_of(route).names)
    return specs


def test_every_documented_parameter_is_taken_and_nothing_else() -> None:
    specs = _specs()
    for key, names in DOCUMENTED.items():
        assert specs[key] == names, key
    for key, names in specs.items():
        if key not in DOCUMENTED and key[0] != "HEAD":
            assert names == set(), key


def test_an_unknown_name_on_segment_is_422_naming_what_it_takes(
    client: TestClient, sim: SimulatedScan
) -> None:
    resp = client.post("/segment", params={"sensor": OUSTER, "min_confidance": "0.5"},
                       content=kitti_bytes(sim.scan), headers={"Content-Type": OCTET})
    msg = assert_sentence(resp, 422, contains="'min_confidance'")
    assert "POST /segment" in msg
    for name in DOCUMENTED["POST", "/segment"]:
        assert name in msg


def test_a_repeated_name_is_422(client: TestClient, sim: SimulatedScan) -> None:
    resp = client.post(f"/segment?sensor={OUSTER}&sensor=velodyne-vlp32c",
                       content=kitti_bytes(sim.scan), headers={"Content-Type": OCTET})
    assert_sentence(resp, 422, contains="query parameter 'sensor' is given 2 times; give it once")
    # also when one of them is empty, and on any route
    resp = client.post(f"/profiles/{OUSTER}/activate?version=1&version=",
                       headers={"Authorization": f"Bearer {TOKEN}"})
    assert_sentence(resp, 422, contains="'version' is given 2 times")


@pytest.mark.parametrize(("method", "path"), NO_QUERY)
def test_a_route_without_query_parameters_refuses_any(
    client: TestClient, admin: dict[str, str], method: str, path: str
) -> None:
    # Kubernetes' probes and Prometheus send none; refusing here is consistent, not a risk.
    resp = client.request(method, path, params={"x": "1"}, headers=admin)
    assert_sentence(resp, 422, contains="it takes no query parameters")
    # ...and a bare "?" or "?&" is no parameter at all
    assert "query parameter" not in client.request(method, path + "?&", headers=admin).text


def test_names_are_quoted_and_cut_and_the_list_is_bounded(client: TestClient) -> None:
    long = "z" * 5000
    msg = assert_sentence(client.get("/healthz", params={long: "1"}), 422)
    assert "z" * 40 not in msg and "..." in msg
    query = "&".join(f"n{i}=1" for i in range(500))
    msg = assert_sentence(client.get(f"/healthz?{query}"), 422, contains="(and 497 more)")
    assert "'n0', 'n1', 'n2'" in msg


def test_documented_parameters_still_work(
    client: TestClient, admin: dict[str, str], sim: SimulatedScan
) -> None:
    body = kitti_bytes(sim.scan)
    all_params = {"sensor": OUSTER, "fields": "x,y,z,intensity", "intensity_scale": "1",
                  "xyz": "false", "ego_box": "none", "min_confidence": "0"}
    resp = client.post("/segment", params=all_params, content=body,
                       headers={"Content-Type": OCTET})
    assert resp.status_code == 200, resp.text
    assert len(resp.content) == 4 * len(sim.scan)
    resp = client.post("/segment", params={"sensor": OUSTER, "xyz": "true"}, content=body,
                       headers={"Content-Type": OCTET, "Accept": "application/x-npy"})
    assert resp.status_code == 200, resp.text
    for renderer in ("webgl", "canvas2d", "auto"):
        assert client.get("/", params={"renderer": renderer}).status_code == 200
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": "1"}, headers=admin)
    assert resp.status_code == 200, resp.text
    # The refits' names pass this check and reach the route (which wants its form parts).
    for path, params in (
        ("/calibrate/modes", {"sensor": OUSTER, "activate": "false", "ontology": "rellis"}),
        ("/calibrate/fused", {"sensor": OUSTER, "activate": "true", "ontology": "semantickitti"}),
        ("/calibrate/q", {"sensor": "velodyne-vlp32c", "activate": "false"}),
    ):
        resp = client.post(path, params=params, data={"nothing": "here"}, headers=admin)
        msg = assert_error(resp, resp.status_code)
        assert 400 <= resp.status_code < 500 and "query parameter" not in msg, msg
    # A known name with an invalid value is still FastAPI's validation error.
    resp = client.post("/segment", params={"sensor": OUSTER, "intensity_scale": "-1"},
                       content=body, headers={"Content-Type": OCTET})
    assert_error(resp, 422, contains="intensity_scale")


def _drive(app: object, method: str, path: str, query: str,
           headers: list[tuple[bytes, bytes]]) -> tuple[int, dict[str, object], int]:
    """One request through the whole ASGI app with a 2 MiB body, counting the body bytes the
    app pulls through ``receive`` (a TestClient would send the whole body first)."""
    chunks = iter([b"\0" * (64 << 10)] * 32)
    consumed = 0
    sent: list[Message] = []

    async def receive() -> Message:
        nonlocal consumed
        chunk = next(chunks, b"")
        consumed += len(chunk)
        return {"type": "http.request", "body": chunk, "more_body": bool(chunk)}

    async def send(message: Message) -> None:
        sent.append(message)

    scope = {
        "type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": method,
        "scheme": "http", "path": path, "raw_path": path.encode(),
        "query_string": query.encode(), "root_path": "",
        "headers": [(b"host", b"test"), *headers], "client": ("127.0.0.1", 1),
        "server": ("test", 80),
    }
    asyncio.run(app(scope, receive, send))  # type: ignore[operator]
    start = next(m for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    status = int(start["status"])
    return status, (json.loads(body) if status != 200 else {}), consumed


def test_refused_before_the_body_is_read(client: TestClient) -> None:
    auth = (b"authorization", f"Bearer {TOKEN}".encode())
    multipart = (b"content-type", b"multipart/form-data; boundary=x")
    for method, path, query, headers in (
        ("POST", "/segment", f"sensor={OUSTER}&min_confidance=0.5",
         [(b"content-type", OCTET.encode())]),
        ("POST", "/segment", f"sensor={OUSTER}&sensor={OUSTER}",
         [(b"content-type", OCTET.encode())]),
        ("POST", "/calibrate/modes", f"sensor={OUSTER}&activte=true", [auth, multipart]),
        ("POST", "/calibrate/fused", f"sensor={OUSTER}&ontology=rellis&x=1", [auth, multipart]),
        ("POST", "/calibrate/q", "sensor=velodyne-vlp32c&ontology=rellis", [auth, multipart]),
        ("POST", "/profiles", "activate=true", [auth, (b"content-type", b"application/json")]),
    ):
        status, body, consumed = _drive(client.app, method, path, query, headers)
        assert status == 422 and "query parameter" in str(body["error"]), (path, body)
        assert consumed == 0, (path, consumed)
    # the control: with its own names only, the scan is read (2 MiB of zeros: no-returns)
    status, _, consumed = _drive(client.app, "POST", "/segment", f"sensor={OUSTER}",
                                 [(b"content-type", OCTET.encode())])
    assert consumed == 2 << 20, (status, consumed)


def test_the_check_precedes_readiness_and_admin(settings: object, admin: dict[str, str]) -> None:
    c = TestClient(create_app(settings))  # type: ignore[arg-type]  # lifespan not run
    assert_error(c.post("/segment", params={"snsor": OUSTER}), 422, contains="'snsor'")
    assert_error(c.post("/calibrate/modes", params={"sensor": OUSTER, "x": "1"}), 422,
                 contains="'x'")


class Window(BaseModel):
    start: int = 0
    stop: int = 10


async def paging(page: Annotated[int, Query()] = 1) -> int:
    return page


async def nested(p: Annotated[int, Depends(paging)], deep: bool = False) -> int:
    return p


def test_new_query_parameters_are_taken_without_a_list_to_update() -> None:
    """A route's own ``Query`` parameters, its dependencies' (at any depth), a pydantic model's
    fields, and repeats of a list-typed one."""
    app = FastAPI(dependencies=[Depends(refuse_unexpected_query)])
    install_error_handlers(app)

    # (module-level dependencies: the annotations are strings, resolved in the module)
    @app.get("/things")
    async def things(n: Annotated[int, Depends(nested)],
                     tag: Annotated[list[str], Query()] = [],  # noqa: B006
                     window: Annotated[Window | None, Query()] = None,
                     q: Annotated[str, Query(alias="search")] = "") -> dict[str, object]:
        return {"n": n, "tag": tag, "window": window, "q": q}

    with TestClient(app) as c:
        ok = c.get("/things?page=2&deep=true&tag=a&tag=b&start=1&stop=3&search=x")
        assert ok.status_code == 200, ok.text
        assert ok.json()["tag"] == ["a", "b"]
        msg = assert_error(c.get("/things", params={"q": "x"}), 422, contains="'q'")
        taken = set(msg.split("it takes: ")[1].split(", "))
        assert taken == {"tag", "start", "stop", "search", "deep", "page"}, msg
        assert_error(c.get("/things?page=1&page=2"), 422, contains="'page' is given 2 times")


def test_unexpected_query_sentences() -> None:
    route = next(ctx.original_route for ctx in iter_route_contexts(create_app().routes)
                 if isinstance(ctx.original_route, APIRoute)
                 and ctx.original_route.path == "/segment")
    spec = spec_of(route)
    assert spec is spec_of(route)  # cached
    assert unexpected_query(spec, [("sensor", "a"), ("xyz", "true")], "POST /segment") is None
    assert unexpected_query(spec, [], "POST /segment") is None
    msg = unexpected_query(spec, [("a", ""), ("a", ""), ("b", "")], "POST /segment")
    assert msg is not None and msg.startswith("unknown query parameters 'a', 'b' for POST")
