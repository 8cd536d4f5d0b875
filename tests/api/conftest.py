"""API test fixtures: a small model store (see ``helpers``) copied per test, and a TestClient.

The store is built once per session (a second or two); every test gets its own copy, so tests
that publish or activate versions never see each other.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.config import Settings
from app.main import create_app
from app.scan import Scan
from app.sensors.known import KNOWN_LAYOUTS
from tests.api.helpers import TOKEN, build_store, make_settings
from tests.simulator import OUSTER_LIKE_GAIN, SimulatedScan, default_scene, simulate, unorganised


@pytest.fixture(scope="session")
def store_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_store(tmp_path_factory.mktemp("api-store") / "store")


@pytest.fixture
def store_dir(store_template: Path, tmp_path: Path) -> Path:
    """A private copy of the fixture store."""
    return Path(shutil.copytree(store_template, tmp_path / "store"))


@pytest.fixture
def settings(store_dir: Path) -> Settings:
    return make_settings(store_dir)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    """A TestClient whose lifespan has run (profiles loaded)."""
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def admin() -> dict[str, str]:
    return {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="session")
def sim() -> SimulatedScan:
    """An organised 64 x 512 scan of the default scene, raw counts as integers."""
    return simulate(default_scene(), rows=64, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True)


@pytest.fixture(scope="session")
def sim_fit() -> SimulatedScan:
    """A 64 x 2048 scan of the default scene: enough points of every class to fit modes."""
    return simulate(default_scene(), rows=64, cols=2048, gain=OUSTER_LIKE_GAIN, quantize=True)


@pytest.fixture(scope="session")
def sim_rellis() -> SimulatedScan:
    """The same scene stored the RELLIS-3D way: raw counts / 65535."""
    return simulate(
        default_scene(), rows=64, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True, scale=65535.0
    )


@pytest.fixture(scope="session")
def sim_velodyne() -> SimulatedScan:
    """An unorganised (shuffled, no-return points dropped) scan with 8-bit integer intensity."""
    # The VLP-32C's own beam elevations: routing matches a scan to a profile by its beams.
    base = unorganised(
        simulate(default_scene(), rows=32, cols=512, gain=OUSTER_LIKE_GAIN, quantize=True,
                 elevation_deg=KNOWN_LAYOUTS["velodyne-vlp32c"].elevations_deg)
    )
    inten = np.clip(np.round(base.scan.intensity / 4.0), 0, 255).astype(np.float32)
    base.scan = Scan(base.scan.xyz, inten)
    return base


@pytest.fixture(scope="session")
def sim_unknown() -> SimulatedScan:
    """A scan of a sensor no profile describes: 16 beams evenly spread over ±20° (no Ouster
    or Velodyne of the store has such beams), 1,000 azimuths, no-return points dropped and
    shuffled (no grid shape of its point count), raw counts."""
    return unorganised(simulate(default_scene(), rows=16, cols=1000, gain=OUSTER_LIKE_GAIN,
                                quantize=True, elevation_deg=(-20.0, 20.0)))
