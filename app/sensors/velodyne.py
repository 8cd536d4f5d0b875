"""Velodyne sensors: layouts from the ROS driver's calibration YAML or from a ``ring`` field.

The calibration file is the one ``velodyne_pointcloud`` reads (``params/*.yaml``): ``lasers``,
a list of per-laser mappings with ``laser_id``, ``vert_correction`` (elevation, radians) and
``rot_correction`` (azimuth offset, radians), and ``num_lasers``. It is YAML, read with
PyYAML's safe loader (no tags, no objects), then checked as the driver would need it: one
entry per laser id 0..n-1, n one of the beam counts Velodyne builds, finite angles.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from app.errors import InvalidParameter
from app.sensors.layout import BeamLayout

#: Laser counts of Velodyne sensors (VLP-16 / Puck, HDL-32E / VLP-32C, HDL-64E, VLS-128).
VELODYNE_LASERS = (16, 32, 64, 128)
#: Largest calibration text accepted (the VLS-128 file is 30 kB).
MAX_YAML_BYTES = 1 << 20


def _model_name(n: int, elevations_deg: npt.NDArray[np.float64]) -> str:
    """A model name from the laser count and spacing (the YAML does not name the model)."""
    gaps = np.diff(np.sort(elevations_deg))
    if n == 16:
        return "Velodyne VLP-16"
    if n == 32:
        # HDL-32E: evenly spaced 1.33°; VLP-32C: dense (0.33°) around the horizon.
        return "Velodyne HDL-32E" if float(gaps.max() - gaps.min()) < 0.2 else "Velodyne VLP-32C"
    if n == 64:
        return "Velodyne HDL-64E"
    return "Velodyne VLS-128"


def layout_from_calibration(text: str | bytes, *, source: str = "") -> BeamLayout:
    """The :class:`BeamLayout` of a ROS velodyne driver calibration YAML.

    Returns the layout with elevations in row order (top beam first) and the matching azimuth
    offsets, both degrees. Raises InvalidParameter (one sentence) for anything the driver could
    not use: not YAML, no ``lasers`` list, missing or duplicate laser ids, a laser count no
    Velodyne has, ``num_lasers`` disagreeing with the list, non-finite angles.
    """
    if isinstance(text, bytes):
        if len(text) > MAX_YAML_BYTES:
            raise InvalidParameter("the Velodyne calibration is larger than 1 MiB")
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidParameter("the Velodyne calibration is not UTF-8 text") from exc
    if len(text) > MAX_YAML_BYTES:
        raise InvalidParameter("the Velodyne calibration is larger than 1 MiB")
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise InvalidParameter(f"the Velodyne calibration is not valid YAML{where}") from exc
    if not isinstance(doc, dict) or not isinstance(doc.get("lasers"), list):
        raise InvalidParameter("the Velodyne calibration has no 'lasers' list (expected the ROS "
                               "velodyne driver's calibration YAML)")
    lasers: list[Any] = doc["lasers"]
    n = len(lasers)
    if n not in VELODYNE_LASERS:
        raise InvalidParameter(f"the Velodyne calibration lists {n} lasers; Velodyne sensors "
                               f"have {', '.join(map(str, VELODYNE_LASERS))}")
    declared = doc.get("num_lasers", n)
    if declared != n:
        raise InvalidParameter(f"the Velodyne calibration says num_lasers {declared} but lists "
                               f"{n} lasers")
    vert = np.full(n, np.nan)
    rot = np.full(n, np.nan)
    for entry in lasers:
        if not isinstance(entry, dict):
            raise InvalidParameter("every entry of the Velodyne calibration's 'lasers' must be a "
                                   "mapping with laser_id, vert_correction and rot_correction")
        lid = entry.get("laser_id")
        if not isinstance(lid, int) or isinstance(lid, bool) or not 0 <= lid < n:
            raise InvalidParameter(f"the Velodyne calibration has a laser_id {lid!r} outside "
                                   f"0..{n - 1}")
        if np.isfinite(vert[lid]):
            raise InvalidParameter(f"the Velodyne calibration lists laser_id {lid} twice")
        try:
            vert[lid] = float(entry["vert_correction"])
            rot[lid] = float(entry.get("rot_correction", 0.0))
        except (KeyError, TypeError, ValueError) as exc:
            raise InvalidParameter(f"laser {lid} of the Velodyne calibration has no numeric "
                                   "vert_correction / rot_correction") from exc
    if not (np.all(np.isfinite(vert)) and np.all(np.isfinite(rot))):
        raise InvalidParameter("the Velodyne calibration's corrections must be finite numbers")
    if np.any(np.abs(vert) >= np.pi / 2):
        raise InvalidParameter("the Velodyne calibration's vert_correction values must be "
                               "elevations in radians (|value| < pi/2)")
    el = np.degrees(vert)
    order = np.argsort(-el, kind="stable")  # row 0 = top beam
    try:
        return BeamLayout(
            family="velodyne",
            model=_model_name(n, el),
            beams=n,
            elevations_deg=tuple(float(v) for v in el[order]),
            azimuth_offsets_deg=tuple(float(v) for v in np.degrees(rot)[order]),
            intensity_channel="INTENSITY",
            source=source or "ROS velodyne driver calibration YAML",
        )
    except ValueError as exc:
        raise InvalidParameter(f"the Velodyne calibration is not a real one: {exc}") from exc


def ring_elevations(
    ring: npt.ArrayLike, xyz: npt.NDArray[np.float32], min_range_m: float = 2.0
) -> npt.NDArray[np.float64] | None:
    """(B,) float64 median elevation (degrees) of each ring id of a scan, top beam first.

    Rings are ranked by their elevation (drivers number them differently). None when the
    field is not small non-negative integer ids or has fewer than 4 rings with returns beyond
    ``min_range_m``.
    """
    r = np.asarray(ring)
    if r.shape != (xyz.shape[0],) or r.size == 0:
        return None
    with np.errstate(invalid="ignore"):
        if not np.all(np.isfinite(r)) or r.min() < 0 or r.max() > 1023 or np.any(r != np.round(r)):
            return None
    ids = r.astype(np.intp)
    rng = np.sqrt(np.einsum("ij,ij->i", xyz.astype(np.float64), xyz.astype(np.float64)))
    ok = np.isfinite(rng) & (rng > min_range_m)
    if not ok.any():
        return None
    el = np.degrees(np.arcsin(np.clip(xyz[ok, 2] / rng[ok], -1.0, 1.0)))
    rid = ids[ok]
    present = np.unique(rid)
    if present.size < 4:
        return None
    order = np.argsort(rid, kind="stable")
    rs, es = rid[order], el[order]
    starts = np.searchsorted(rs, present)
    ends = np.r_[starts[1:], rs.size]
    med = np.array([np.median(es[a:b]) for a, b in zip(starts, ends, strict=True)])
    return np.sort(med)[::-1]
