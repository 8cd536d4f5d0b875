"""Transferring labels between two sensors' scans of the same scene (e.g. Ouster -> Velodyne).

RELLIS-3D labels only the Ouster scans; the Q(r) fit needs labelled Velodyne points. With the
rigid transform between the sensors (``vel2os1.yaml``: ``p_os1 = R(q) p_vel + t``) each
Velodyne point is mapped into the Ouster frame and takes the label of its nearest Ouster point,
if that point is close enough.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from app.errors import BadInput, InvalidParameter
from app.pipeline.geometry import quaternion_to_rotation

F64 = npt.NDArray[np.float64]


def load_rigid_transform(path: str | Path) -> tuple[F64, F64]:
    """Read a RELLIS-3D style transform file.

    Layout (YAML)::

        vel2os1:
          q: {w: ..., x: ..., y: ..., z: ...}
          t: {x: ..., y: ..., z: ...}

    meaning ``p_os1 = R(q) p_vel + t`` (metres). A file with exactly one top-level key of that
    shape is accepted whatever the key's name.

    Returns:
        ``(R, t)``: (3, 3) f64 rotation and (3,) f64 translation in metres.
    Raises:
        BadInput when the file is missing, not YAML or not of that layout.
    """
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise BadInput(f"cannot read the transform file {p}: {exc.strerror or exc}") from exc
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise BadInput(f"the transform file {p} is not valid YAML") from exc
    if not isinstance(doc, dict) or not doc:
        raise BadInput(f"the transform file {p} must map 'vel2os1' to {{q: ..., t: ...}}")
    body: Any = doc.get("vel2os1")
    if body is None and len(doc) == 1:
        body = next(iter(doc.values()))
    try:
        q, t = body["q"], body["t"]
        rotation = quaternion_to_rotation(
            float(q["w"]), float(q["x"]), float(q["y"]), float(q["z"])
        )
        translation = np.array([float(t["x"]), float(t["y"]), float(t["z"])], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as exc:
        raise BadInput(
            f"the transform file {p} needs q: {{w, x, y, z}} and t: {{x, y, z}} numbers "
            f"(problem: {exc!r})"
        ) from exc
    if not np.all(np.isfinite(translation)):
        raise BadInput(f"the transform file {p} has a non-finite translation")
    return rotation, translation


@dataclass(frozen=True)
class LabelTransfer:
    """Result of :func:`transfer_labels_detailed`.

    labels: (M,) uint32, the nearest source point's label or 0.
    distances: (M,) f64 metres to the nearest source return (NaN for destination no-returns
        or when the source has no return at all).
    matched: (M,) bool, a label was transferred (distance <= max_distance_m).
    """

    labels: npt.NDArray[np.uint32]
    distances: F64
    matched: npt.NDArray[np.bool_]


def _returns(xyz: F64) -> npt.NDArray[np.bool_]:
    """Points that are real returns: finite and not the (0, 0, 0) no-return marker."""
    return np.all(np.isfinite(xyz), axis=1) & np.any(xyz != 0.0, axis=1)


def _check_cloud(name: str, xyz: npt.ArrayLike) -> F64:
    arr = np.asarray(xyz, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise BadInput(f"{name} must have shape (N, 3), got {arr.shape}")
    return arr


def transfer_labels_detailed(
    src_xyz: npt.ArrayLike,
    src_labels: npt.ArrayLike,
    dst_xyz: npt.ArrayLike,
    rotation: npt.ArrayLike,
    translation: npt.ArrayLike,
    max_distance_m: float = 0.5,
) -> LabelTransfer:
    """Nearest-neighbour label transfer from ``src`` to ``dst`` (see :func:`transfer_labels`)."""
    src = _check_cloud("source points", src_xyz)
    dst = _check_cloud("destination points", dst_xyz)
    lab = np.asarray(src_labels)
    if lab.shape != (src.shape[0],):
        raise BadInput(
            f"source labels must have one value per source point ({src.shape[0]}), "
            f"got {lab.shape}"
        )
    rot = np.asarray(rotation, dtype=np.float64)
    tr = np.asarray(translation, dtype=np.float64).reshape(-1)
    if rot.shape != (3, 3) or tr.shape != (3,):
        raise BadInput(
            f"rotation must be 3x3 and translation 3 values, got {rot.shape}, {tr.shape}"
        )
    if not (np.isfinite(max_distance_m) and max_distance_m > 0):
        raise InvalidParameter(
            f"max_distance_m must be a positive distance, got {max_distance_m}"
        )

    m = dst.shape[0]
    labels = np.zeros(m, dtype=np.uint32)
    distances = np.full(m, np.nan, dtype=np.float64)
    src_ok = _returns(src)
    dst_ok = _returns(dst)
    if not src_ok.any() or not dst_ok.any():
        return LabelTransfer(labels, distances, np.zeros(m, dtype=bool))

    import open3d as o3d  # heavy import kept out of module import time

    dataset = np.ascontiguousarray(src[src_ok])
    query = np.ascontiguousarray(dst[dst_ok] @ rot.T + tr)  # p_src = R p_dst + t
    nns = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor.from_numpy(dataset))
    if not nns.knn_index():
        raise InvalidParameter("open3d could not build a nearest-neighbour index")
    idx_t, d2_t = nns.knn_search(o3d.core.Tensor.from_numpy(query), 1)
    idx = idx_t.numpy().reshape(-1).astype(np.int64)
    dist = np.sqrt(d2_t.numpy().reshape(-1).astype(np.float64))
    src_labels_ok = lab[src_ok].astype(np.uint32)
    near = dist <= max_distance_m
    dst_idx = np.flatnonzero(dst_ok)
    distances[dst_idx] = dist
    labels[dst_idx[near]] = src_labels_ok[idx[near]]
    matched = np.zeros(m, dtype=bool)
    matched[dst_idx[near]] = True
    return LabelTransfer(labels, distances, matched)


def transfer_labels(
    src_xyz: npt.ArrayLike,
    src_labels: npt.ArrayLike,
    dst_xyz: npt.ArrayLike,
    rotation: npt.ArrayLike,
    translation: npt.ArrayLike,
    max_distance_m: float = 0.5,
) -> npt.NDArray[np.uint32]:
    """Label each destination point with its nearest source point's label.

    Args:
        src_xyz: (N, 3) source points (e.g. Ouster, metres, its own frame); no-return points
            stored as (0, 0, 0) are ignored.
        src_labels: (N,) integer labels of the source points.
        dst_xyz: (M, 3) destination points (e.g. Velodyne) in their own frame.
        rotation, translation: (3, 3) and (3,) mapping destination into source coordinates,
            ``p_src = R p_dst + t`` (``vel2os1.yaml`` read by :func:`load_rigid_transform`).
        max_distance_m: destination points farther than this from every source return get 0.
    Returns:
        (M,) uint32 labels (0 for no match and for destination no-returns).
    """
    return transfer_labels_detailed(
        src_xyz, src_labels, dst_xyz, rotation, translation, max_distance_m
    ).labels
