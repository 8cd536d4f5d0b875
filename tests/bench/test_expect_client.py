"""The overload bench's Expect: 100-continue client against a real server: a scan is uploaded
only after 100 Continue and answered on a kept-alive connection; a request refused from its
head is answered without the body ever being sent, and the next one opens a new connection."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from bench.expect_client import ExpectClient
from tests.api.helpers import OUSTER, kitti_bytes
from tests.e2e.conftest import e2e_store_template, server  # noqa: F401  (fixtures)
from tests.e2e.server import Server
from tests.simulator import default_scene, simulate

pytestmark = pytest.mark.e2e
OCTET = {"Content-Type": "application/octet-stream"}


def test_expect_client_uploads_after_continue_and_not_when_refused(
        server: Server) -> None:  # noqa: F811
    scan = simulate(default_scene(), rows=64, cols=1024, quantize=True).scan
    body = kitti_bytes(scan)

    async def run() -> list[tuple[int, bool, int]]:
        client = ExpectClient(server.url)
        out = []
        try:
            for target in (f"/segment?sensor={OUSTER}", f"/segment?sensor={OUSTER}",
                           "/calibrate/modes?sensor=x", f"/segment?sensor={OUSTER}"):
                a = await client.post(target, body, OCTET)
                # The default answer: one little-endian uint32 label per point.
                labels = np.frombuffer(a.body, "<u4") if a.status == 200 else np.zeros(0)
                out.append((a.status, a.uploaded, labels.size))
        finally:
            await client.close()
        return out

    answers = asyncio.run(run())
    n = len(scan)
    # 401 from the admin guard before the body was asked for: never uploaded; the connection
    # it closed is replaced for the next scan.
    assert answers == [(200, True, n), (200, True, n), (401, False, 0), (200, True, n)]
