"""``GET /profiles/{name}/{version}/report``: the HTML page of any stored version, cached."""

from __future__ import annotations

import base64
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from app.api.routes.reports import CACHE
from app.main import create_app
from app.store import ModelStore
from tests.api.helpers import OUSTER, TOKEN, VELODYNE, assert_error, make_settings
from tests.reports.conftest import SmallFit
from tests.reports.helpers import decode_png


@pytest.fixture(scope="module")
def client(fixture_store: Path, small_fit: SmallFit,
           tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    """The app over a copy of the fixture store plus version 2 = the small fit with plot data."""
    root = Path(shutil.copytree(fixture_store, tmp_path_factory.mktemp("route") / "store"))
    assert ModelStore(root).publish(OUSTER, small_fit.files, activate=False) == 2
    with TestClient(create_app(make_settings(root))) as c:
        yield c


def images(page: str) -> list[bytes]:
    return [base64.b64decode(b) for b in
            re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)]


def test_report_page_of_a_fitted_version(client: TestClient, small_fit: SmallFit) -> None:
    resp = client.get(f"/profiles/{OUSTER}/2/report")
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-type"].startswith("text/html")
    page = resp.text
    assert f"Calibration report: {OUSTER} version 2" in page
    pngs = images(page)
    assert len(pngs) == 5
    for png in pngs:
        decode_png(png)
    miou = small_fit.fitted.report["validation"]["alpha_model"]["paper_protocol"]["miou"]
    assert f"<b>{miou:.2f}</b>" in page
    # links to the JSON report, the other versions and the viewer
    assert f'href="/profiles/{OUSTER}/versions/2/report"' in page
    assert f'href="/profiles/{OUSTER}/1/report"' in page and 'href="/"' in page


def test_pages_are_rendered_once_per_version(client: TestClient) -> None:
    client.get(f"/profiles/{OUSTER}/2/report")
    before = CACHE.renders
    again = client.get(f"/profiles/{OUSTER}/2/report")
    assert again.status_code == 200 and CACHE.renders == before  # from memory, no matplotlib


def _badge(page: str) -> str:
    return page.split('id="active-badge">')[1].split("</span>")[0]


def _admin_activate(client: TestClient, version: int) -> None:
    resp = client.post(f"/profiles/{OUSTER}/activate", params={"version": version},
                       headers={"Authorization": f"Bearer {TOKEN}"})
    assert resp.status_code == 200, resp.text


def test_the_active_badge_and_versions_follow_activation_and_rollback(
        client: TestClient, small_fit: SmallFit) -> None:
    """The cached part is the version's; badge and version list are read on every request."""
    url = f"/profiles/{OUSTER}/2/report"
    assert _badge(client.get(url).text) == "not active: v1 is"
    assert _badge(client.get(f"/profiles/{OUSTER}/1/report").text) == "active"
    renders = CACHE.renders  # both pages are cached now
    try:
        _admin_activate(client, 2)
        assert _badge(client.get(url).text) == "active"
        assert _badge(client.get(f"/profiles/{OUSTER}/1/report").text) == "not active: v2 is"
        _admin_activate(client, 1)  # the rollback
        page = client.get(url).text
        assert _badge(page) == "not active: v1 is"
        assert CACHE.renders == renders  # neither page was rendered again
        # a version published since shows up in the list of every cached page
        store = ModelStore(client.app.state.settings.store)
        new = store.publish(OUSTER, small_fit.files, activate=False)
        page = client.get(url).text
        assert f'href="/profiles/{OUSTER}/{new}/report">v{new}</a>' in page
        assert CACHE.renders == renders
        # only the live part changed: the rest of the page is the same bytes
        assert page.split("</header>")[1] == client.get(url).text.split("</header>")[1]
    finally:
        _admin_activate(client, 1)


def test_report_pages_are_revalidated_never_cached_for_long(client: TestClient) -> None:
    url = f"/profiles/{OUSTER}/2/report"
    resp = client.get(url)
    h = resp.headers
    assert h["cache-control"] == "no-cache"  # was "public, max-age=3600" with a stale badge
    assert h["x-content-type-options"] == "nosniff"
    csp = {d.split()[0]: d.split()[1:] for d in h["content-security-policy"].split("; ")}
    assert csp["default-src"] == ["'none'"] and "script-src" not in csp  # no script at all
    assert csp["img-src"] == ["data:"] and csp["frame-ancestors"] == ["'none'"]
    etag = h["etag"]
    again = client.get(url, headers={"If-None-Match": etag})
    assert again.status_code == 304 and again.content == b"" and again.headers["etag"] == etag
    assert again.headers["cache-control"] == "no-cache"
    assert client.get(url, headers={"If-None-Match": f'"other", W/{etag}'}).status_code == 304
    assert client.get(url, headers={"If-None-Match": '"other"'}).status_code == 200
    try:
        _admin_activate(client, 2)  # what the page shows changed: so does its validator
        changed = client.get(url, headers={"If-None-Match": etag})
        assert changed.status_code == 200 and changed.headers["etag"] != etag
        assert _badge(changed.text) == "active"
    finally:
        _admin_activate(client, 1)
    # errors stay JSON errors, with or without a validator
    assert_error(client.get(f"/profiles/{OUSTER}/9/report", headers={"If-None-Match": "*"}),
                 404)


def test_a_version_with_a_bare_report_still_renders(client: TestClient) -> None:
    resp = client.get(f"/profiles/{OUSTER}/1/report")
    assert resp.status_code == 200
    assert "tests/api fixture" in resp.text  # the kind recorded in the fixture's report.json
    assert "fitted before plot data was recorded" in resp.text or "no validation" in resp.text


def test_velodyne_version_shows_its_q(client: TestClient) -> None:
    resp = client.get(f"/profiles/{VELODYNE}/1/report")
    assert resp.status_code == 200
    assert 'id="plot-q"' in resp.text
    q_part = resp.text.split('id="plot-q"')[1].split("</figure>")[0]
    (png,) = images(q_part)
    decode_png(png)
    assert "1.00 – 100.00" in resp.text  # the fixture's Q(r) domain


@pytest.mark.parametrize(
    "path, status",
    [
        ("/profiles/no-such-sensor/1/report", 404),
        (f"/profiles/{OUSTER}/9/report", 404),
        (f"/profiles/{OUSTER}/0/report", 422),
        (f"/profiles/{OUSTER}/1.5/report", 422),
        (f"/profiles/{OUSTER}/abc/report", 422),
        ("/profiles/%2e%2e/1/report", 404),
        ("/profiles/Ouster-OS1-64/1/report", 404),
        ("/profiles/.lock/1/report", 404),
    ],
)
def test_bad_names_and_versions_are_json_errors(client: TestClient, path: str,
                                                status: int) -> None:
    assert_error(client.get(str(client.base_url) + path), status)


def test_pages_waiting_to_be_drawn_are_bounded_and_starve_nothing(
        client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    """Pages were drawn in the shared threadpool: 44 clients on uncached pages held every
    thread, and GET /profiles waited 3.6-17 s (audit). Draws now run one at a time on a limiter
    of their own, at most MAX_RENDER_WAITERS wait for one (others: 503 with Retry-After), and
    the other routes go on answering meanwhile."""
    import threading
    import time

    import app.reports.html as html
    from app.api.routes import reports

    real = html.render_version_page

    def slow(*args: object, **kwargs: object) -> object:
        time.sleep(0.4)
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(html, "render_version_page", slow)
    CACHE._pages.clear()  # every request below needs a draw
    statuses: list[int] = []
    retry: list[str | None] = []

    def ask(version: int) -> None:
        resp = client.get(f"/profiles/{OUSTER}/{version}/report")
        statuses.append(resp.status_code)
        retry.append(resp.headers.get("Retry-After"))

    threads = [threading.Thread(target=ask, args=(1 + i % 2,)) for i in range(12)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    assert client.get("/profiles").status_code == 200
    drawing = sum(t.is_alive() for t in threads)  # answered before the draws were done
    for t in threads:
        t.join()
    assert drawing > 0
    assert statuses.count(200) >= reports.MAX_RENDER_WAITERS
    refused = [r for s, r in zip(statuses, retry, strict=True) if s == 503]
    assert refused and all(r == "2" for r in refused), statuses
    assert set(statuses) <= {200, 503}
