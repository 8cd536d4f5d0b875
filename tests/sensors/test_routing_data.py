"""Routing on the real scans: a profile only when the scan's structure matches, never silently."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.config import Settings
from app.errors import InvalidParameter, NoMatchingProfile
from app.scan import Scan
from app.service import LidarSegService
from tests.conftest import DATA_DIR, RELLIS_OS1_SCAN, RELLIS_VLP_SCAN, REPO, require

OUSTER_SDK = DATA_DIR / "ouster-sdk"
OS1_64_1024 = OUSTER_SDK / "OS-1-64_1024x10_fw20_frame189_xyz_sig65535.bin"
OS1_32 = OUSTER_SDK / "OS-1-32-G_v2.1.1_1024x10_frame638_xyz_sig65535.bin"
OS2_128 = OUSTER_SDK / "OS-2-128-U1_v2.3.0_1024x10_frame1259_xyz_sig65535.bin"
NUSCENES = DATA_DIR / "nuscenes" / "nuscenes_demo_LIDAR_TOP_1532402927647951.pcd.bin"
KITTI = DATA_DIR / "semantickitti" / "seq00" / "000000.bin"


def _scan(path: Path, cols: int = 4, ring: bool = False) -> Scan:
    require(path)
    a = np.fromfile(path, dtype="<f4").reshape(-1, cols)
    return Scan(a[:, :3], a[:, 3], None, {"ring": a[:, 4]} if ring else {})


@pytest.fixture(scope="module")
def svc() -> LidarSegService:
    s = LidarSegService(Settings(store=REPO / "model_store"))
    s.start()
    return s


def test_rellis_scans_route_to_their_profiles(svc: LidarSegService) -> None:
    result, decision = svc.segment(_scan(RELLIS_OS1_SCAN), sensor=None, intensity_scale=None)
    assert decision.profile == "ouster-os1-64" and result.features.organised
    assert "organised 64x2048" in decision.reason
    _, decision = svc.segment(_scan(RELLIS_VLP_SCAN), sensor=None, intensity_scale=None)
    assert decision.profile == "velodyne-vlp32c"


def test_columns_out_of_order_are_no_range_image(svc: LidarSegService) -> None:
    """The RELLIS scan with its 2,048 columns permuted has the same beams in its rows: it was
    taken as a 64x2048 range image and labelled from wrong neighbours (20.5 % of its labels
    differed from the scan in order). Its columns do not sweep one turn, so it is an
    unorganised OS1-64 scan now: 2.4 % differ, as for its points shuffled one by one. Two
    copies side by side are no 64x4096 image either."""
    scan = _scan(RELLIS_OS1_SCAN)
    ordered, _ = svc.segment(scan, sensor=None, intensity_scale=None)
    perm = np.random.default_rng(0).permutation(2048)
    rows = np.arange(len(scan.xyz)).reshape(2048, 64)[perm].ravel()  # column-major: [column, beam]
    permuted = Scan(scan.xyz[rows], scan.intensity[rows])
    for sensor in (None, "ouster-os1-64"):
        result, decision = svc.segment(permuted, sensor=sensor, intensity_scale=None)
        assert decision.profile == "ouster-os1-64"
        assert decision.grid is None and not result.features.organised
        assert "unorganised" in decision.reason or sensor is not None
        differ = float(np.mean(result.labels != ordered.labels[rows]))
        assert differ < 0.04, differ
    twice = Scan(np.concatenate([scan.xyz, scan.xyz]),
                 np.concatenate([scan.intensity, scan.intensity]))
    result, decision = svc.segment(twice, sensor="ouster-os1-64", intensity_scale=None)
    assert decision.grid is None and not result.features.organised


def test_os1_64_1024_frame_is_an_os1_64_range_image(svc: LidarSegService) -> None:
    """Beam-major 64 x 1024 (ouster-sdk) although the profile was fitted on column-major."""
    result, decision = svc.segment(_scan(OS1_64_1024), sensor=None, intensity_scale=None)
    assert decision.profile == "ouster-os1-64"
    assert decision.grid is not None and decision.grid.order == "beam-major"
    assert result.features.organised and result.features.intensity_scale == 65535.0
    # Named explicitly: the same range-image path.
    result, _ = svc.segment(_scan(OS1_64_1024), sensor="ouster-os1-64", intensity_scale=None)
    assert result.features.organised


@pytest.mark.parametrize(("path", "beams"), [(OS2_128, 128), (OS1_32, 32)])
def test_other_ouster_frames_get_422_with_candidates(
    svc: LidarSegService, path: Path, beams: int
) -> None:
    with pytest.raises(NoMatchingProfile) as err:
        svc.segment(_scan(path), sensor=None, intensity_scale=None)
    assert f"organised {beams} x 1024 beam-major" in str(err.value)
    assert "POST /profiles" in str(err.value)
    names = {c["sensor"] for c in err.value.candidates}
    assert {"ouster-os1-64", "velodyne-vlp32c"} <= names
    with pytest.raises(InvalidParameter, match=f"{beams} beams seen, 64 expected"):
        svc.segment(_scan(path), sensor="ouster-os1-64", intensity_scale=None)


@pytest.mark.parametrize("ring", [True, False])
def test_hdl32e_is_not_a_vlp32c(svc: LidarSegService, ring: bool) -> None:
    scan = _scan(NUSCENES, cols=5, ring=ring)
    try:
        _, decision = svc.segment(scan, sensor=None, intensity_scale=None)
    except NoMatchingProfile as exc:
        vlp = next(c for c in exc.candidates if c["sensor"] == "velodyne-vlp32c")
        assert vlp["mismatch"]
    else:  # only a profile registered with the HDL-32E's own layout may take it
        assert decision.profile not in ("velodyne-vlp32c", "ouster-os1-64", "velodyne-hdl64e")
    with pytest.raises(InvalidParameter, match="expects Velodyne VLP-32C"):
        svc.segment(scan, sensor="velodyne-vlp32c", intensity_scale=None)


def test_semantickitti_routes_to_hdl64e(svc: LidarSegService) -> None:
    scan = _scan(KITTI)
    if "velodyne-hdl64e" not in svc.registry.serving():
        with pytest.raises(NoMatchingProfile):
            svc.segment(scan, sensor=None, intensity_scale=None)
        pytest.skip("velodyne-hdl64e is not in model_store yet: KITTI correctly refused")
    _, decision = svc.segment(scan, sensor=None, intensity_scale=None)
    assert decision.profile == "velodyne-hdl64e"


def test_scans_without_returns_are_never_refused(svc: LidarSegService) -> None:
    zero = Scan(np.zeros((4096, 3), np.float32), np.zeros(4096, np.float32))
    result, _ = svc.segment(zero, sensor=None, intensity_scale=None)
    assert not result.labels.any()


@pytest.mark.parametrize("path", [RELLIS_OS1_SCAN, OS1_64_1024, RELLIS_VLP_SCAN, KITTI])
@pytest.mark.parametrize("sensor", [None, "auto-named"])
def test_the_routings_findings_label_as_a_fresh_segmenter_does(
    svc: LidarSegService, path: Path, sensor: str | None
) -> None:
    """The service hands the segmenter the grid the routing checked and the intensity scale it
    detected (neither is computed twice); the labels and scale equal a segmenter's that found
    both again itself."""
    scan = _scan(path)
    result, decision = svc.segment(scan, sensor=None, intensity_scale=None)
    if sensor is not None:
        result, decision = svc.segment(scan, sensor=decision.profile, intensity_scale=None)
    assert decision.intensity_scale is not None
    seg = svc.registry.get(decision.profile)
    fresh = seg.segment(scan.with_grid(decision.grid), intensity_scale=None)
    np.testing.assert_array_equal(result.labels, fresh.labels)
    assert result.features.intensity_scale == fresh.features.intensity_scale
    assert decision.grid_checked == (decision.grid is not None)
    # A scan with an impossible intensity is detected again on the masked values.
    bad = Scan(scan.xyz, scan.intensity.copy(), None, {})
    bad.intensity[5] = -1.0
    masked, _ = svc.segment(bad, sensor=decision.profile, intensity_scale=None)
    assert masked.features.intensity_scale == fresh.features.intensity_scale


@pytest.mark.parametrize("path", [RELLIS_OS1_SCAN, RELLIS_VLP_SCAN, KITTI])
@pytest.mark.parametrize(("unit", "factor"), [("centimetres", 100.0), ("millimetres", 1000.0)])
def test_coordinates_not_in_metres_are_refused_with_the_fix(
    svc: LidarSegService, path: Path, unit: str, factor: float
) -> None:
    """Every real scan in cm or mm (Ouster's RANGE channel is in mm) was answered 200 with label
    0 on every point (the OS1-64 scan in cm: 7 grass points of 18,621). Its beams are angles, so
    only the distances tell: routed or named, a 422 that says to send metres."""
    scan = _scan(path)
    assert np.count_nonzero(svc.segment(scan, sensor=None, intensity_scale=None)[0].labels)
    wrong = Scan(scan.xyz * np.float32(factor), scan.intensity)
    with pytest.raises(NoMatchingProfile) as err:
        svc.segment(wrong, sensor=None, intensity_scale=None)
    assert "beyond every profile's range" in str(err.value)
    assert "in metres in the sensor's frame" in str(err.value)
    named = svc.segment(scan, sensor=None, intensity_scale=None)[1].profile
    with pytest.raises(NoMatchingProfile) as err:
        svc.segment(wrong, sensor=named, intensity_scale=None)
    assert f"m range of profile {named!r}" in str(err.value)
    assert err.value.candidates[0]["mismatch"].startswith("the median return is")
