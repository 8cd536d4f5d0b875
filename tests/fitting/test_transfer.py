"""Rigid-transform loading and nearest-neighbour label transfer between sensors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter
from app.fitting.transfer import (
    LabelTransfer,
    load_rigid_transform,
    quaternion_to_rotation,
    transfer_labels,
    transfer_labels_detailed,
)

YAML_90Z = """vel2os1:
  q:
    w: 0.7071067811865476
    x: 0.0
    y: 0.0
    z: 0.7071067811865476
  t:
    x: 1.5
    y: -0.25
    z: 0.1
"""


def test_load_rigid_transform_known_quaternion(tmp_path: Path) -> None:
    p = tmp_path / "t.yaml"
    p.write_text(YAML_90Z)
    rot, t = load_rigid_transform(p)
    np.testing.assert_allclose(rot, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_array_equal(t, [1.5, -0.25, 0.1])
    # an unnormalised quaternion describes the same rotation
    np.testing.assert_allclose(quaternion_to_rotation(2.0, 0, 0, 2.0), rot, atol=1e-12)


@pytest.mark.parametrize(
    "text",
    [
        "",
        "vel2os1: [1, 2]",
        "vel2os1:\n  q: {w: 1, x: 0, y: 0}\n  t: {x: 0, y: 0, z: 0}",
        "vel2os1:\n  q: {w: a, x: 0, y: 0, z: 0}\n  t: {x: 0, y: 0, z: 0}",
        "vel2os1:\n  q: {w: 0, x: 0, y: 0, z: 0}\n  t: {x: 0, y: 0, z: 0}",
        "vel2os1:\n  q: {w: 1, x: 0, y: 0, z: 0}\n  t: {x: .nan, y: 0, z: 0}",
        "a: 1\nb: 2",
        "vel2os1: {q: [unclosed",
    ],
)
def test_load_rigid_transform_rejects_bad_files(tmp_path: Path, text: str) -> None:
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(BadInput):
        load_rigid_transform(p)


def test_load_rigid_transform_missing_and_binary(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="cannot read"):
        load_rigid_transform(tmp_path / "absent.yaml")
    p = tmp_path / "bin.yaml"
    p.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(BadInput):
        load_rigid_transform(p)


def test_transfer_recovers_labels_under_a_known_transform() -> None:
    rng = np.random.default_rng(0)
    # source: a 1 m lattice (nearest neighbours unambiguous within 0.5 m) away from the origin,
    # plus no-return rows (0, 0, 0) carrying a label that must never be transferred
    g = np.arange(-10.0, 10.0, 1.0) + 0.25
    src = np.stack(np.meshgrid(g, g, np.arange(1.0, 4.0)), axis=-1).reshape(-1, 3)
    src_labels = rng.choice(np.array([3, 4, 17, 19, 31], dtype=np.uint32), src.shape[0])
    n_real = src.shape[0]
    src = np.vstack([src, np.zeros((50, 3))])
    src_labels = np.r_[src_labels, np.full(50, 99, dtype=np.uint32)]
    rot = quaternion_to_rotation(*rng.normal(size=4))
    t = np.array([0.4, -2.0, 0.7])

    def to_dst(p_src: np.ndarray) -> np.ndarray:
        return (p_src - t) @ rot  # inverse of p_src = R p_dst + t (R orthonormal)

    # destination: lattice points seen by the other sensor, within 0.2 m of where they are
    pick = rng.choice(n_real, 2_000)
    noise = rng.normal(size=(2_000, 3))
    noise *= rng.uniform(0, 0.2, (2_000, 1)) / np.linalg.norm(noise, axis=1, keepdims=True)
    extra = np.array(
        [
            [0.75, 0.75, 1.5],  # a lattice-cell centre: 0.87 m from every source point
            [0.0, 0.0, 0.05],  # 0.05 m from the no-return rows, ~1 m from real points
        ]
    )
    dst = np.vstack([to_dst(src[pick] + noise), to_dst(extra), np.zeros((1, 3))])
    res = transfer_labels_detailed(src, src_labels, dst, rot, t, max_distance_m=0.5)
    np.testing.assert_array_equal(res.labels[:2_000], src_labels[pick])
    assert res.matched[:2_000].all()
    assert res.distances[:2_000].max() <= 0.2 + 1e-9
    assert res.labels[2_000:].tolist() == [0, 0, 0]
    assert not res.matched[2_000:].any()
    assert res.distances[2_001] > 0.9  # the no-return rows were not candidates
    assert np.isnan(res.distances[2_002])  # destination no-return: not searched at all
    assert res.labels.dtype == np.uint32
    np.testing.assert_array_equal(
        transfer_labels(src, src_labels, dst, rot, t, max_distance_m=0.5), res.labels
    )


def test_source_no_returns_never_give_labels() -> None:
    src = np.vstack([np.zeros((10, 3)), [[5.0, 0.0, 0.0]]])
    labels = np.r_[np.full(10, 7, np.uint32), [3]]
    dst = np.array([[0.05, 0.0, 0.0], [5.1, 0.0, 0.0]])
    out = transfer_labels(src, labels, dst, np.eye(3), np.zeros(3), max_distance_m=0.5)
    assert out.tolist() == [0, 3]
    none = transfer_labels(np.zeros((4, 3)), np.ones(4, np.uint32), dst, np.eye(3), np.zeros(3))
    assert none.tolist() == [0, 0]


def test_transfer_bad_arguments() -> None:
    src = np.ones((3, 3))
    with pytest.raises(BadInput):
        transfer_labels(src, np.ones(2), src, np.eye(3), np.zeros(3))
    with pytest.raises(BadInput):
        transfer_labels(src[:, :2], np.ones(3), src, np.eye(3), np.zeros(3))
    with pytest.raises(BadInput):
        transfer_labels(src, np.ones(3), src, np.eye(2), np.zeros(3))
    with pytest.raises(InvalidParameter):
        transfer_labels(src, np.ones(3), src, np.eye(3), np.zeros(3), max_distance_m=0.0)


def _median_distance(res: LabelTransfer) -> float:
    """Median distance (m) to the nearest source return over the destination's returns."""
    return float(np.median(res.distances[np.isfinite(res.distances)]))


@pytest.mark.data
def test_real_rellis_pair(rellis_os1: tuple[Path, Path], rellis_vlp: tuple[Path, Path]) -> None:
    """Ouster labels onto the Velodyne scan of the same place (data README: ~0.2 m median)."""
    os_scan, os_labels = rellis_os1
    vlp_scan, yaml_path = rellis_vlp
    os_pts = np.fromfile(os_scan, dtype="<f4").reshape(-1, 4)[:, :3]
    labels = np.fromfile(os_labels, dtype="<u4") & 0xFFFF
    vlp = np.fromfile(vlp_scan, dtype="<f4").reshape(-1, 4)[:, :3]
    rot, t = load_rigid_transform(yaml_path)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    res = transfer_labels_detailed(os_pts, labels, vlp, rot, t, max_distance_m=0.5)
    # measured: median 0.200 m; with the identity instead of the transform it is 1.38 m
    assert 0.15 < _median_distance(res) < 0.25
    ident = transfer_labels_detailed(os_pts, labels, vlp, np.eye(3), np.zeros(3))
    assert _median_distance(ident) > 3 * _median_distance(res)
    assert 0.7 < res.matched.mean() < 0.85  # measured 0.77
    got = {c: int((res.labels == c).sum()) for c in (3, 4, 19)}
    assert all(n > 2_000 for n in got.values()), got  # grass, tree, bush all reach the VLP
