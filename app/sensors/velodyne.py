"""Velodyne sensors: layouts from the ROS driver's calibration YAML or from a ``ring`` field.

The calibration file is the one ``velodyne_pointcloud`` reads (``params/*.yaml``): ``lasers``,
a list of per-laser mappings with ``laser_id``, ``vert_correction`` (elevation, radians) and
``rot_correction`` (azimuth offset, radians), and ``num_lasers``. It is YAML, read with
PyYAML's safe loader (no tags, no objects), then checked as the driver would need it: one
entry per laser id 0..n-1, n one of the beam counts Velodyne builds, ``num_lasers`` an integer,
and every angle the layout reads a real number (YAML int or float: not a bool, which Python
would take as 0 or 1 rad, nor a string), finite, the elevation inside ±90° and the beams as far
apart as a real sensor's (:func:`app.sensors.layout.check_elevations`).
"""

from __future__ import annotations

from typing import Any, TypeGuard

import numpy as np
import numpy.typing as npt
import yaml

from app.errors import InvalidParameter, first_error
from app.sensors.documents import check_nesting, parse_guard
from app.sensors.layout import BeamLayout, check_elevations

#: Laser counts of Velodyne sensors (VLP-16 / Puck, HDL-32E / VLP-32C, HDL-64E, VLS-128).
VELODYNE_LASERS = (16, 32, 64, 128)
#: Largest calibration text accepted (the VLS-128 file is 30 kB).
MAX_YAML_BYTES = 1 << 20


def _is_number(value: object) -> TypeGuard[int | float]:
    """True for a YAML int or float. A bool is an int to Python (``true`` would be a 1 rad
    correction) and a string one ``float`` reads ("0.1") is no number the driver reads: both
    are refused."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _correction(entry: dict[str, Any], key: str, lid: int, default: float | None) -> float:
    """Laser ``lid``'s ``key`` (radians) as a float; InvalidParameter when missing (and no
    ``default``) or not a number."""
    if key not in entry and default is not None:
        return default
    value = entry.get(key)
    if _is_number(value):
        return float(value)
    shown = "missing" if key not in entry else repr(value)
    raise InvalidParameter(f"laser {lid} of the Velodyne calibration has {key} {shown}; it "
                           "must be a number (radians)")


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
    Velodyne has, ``num_lasers`` not an integer or disagreeing with the list, corrections that
    are not numbers (bools and strings included) or not finite, elevations outside ±90°,
    azimuth offsets beyond half a turn, beams closer than any real sensor's.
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
    check_nesting(text, "Velodyne calibration")
    try:
        with parse_guard("Velodyne calibration"):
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
    # A string '32' is not the count (and 32 != '32' would read "says num_lasers 32 but lists
    # 32 lasers"); a bool or a float is no count either.
    if not isinstance(declared, int) or isinstance(declared, bool):
        raise InvalidParameter(f"the Velodyne calibration's num_lasers must be an integer, got "
                               f"{declared!r}")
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
        vert[lid] = _correction(entry, "vert_correction", lid, None)
        # The driver takes a missing rot_correction as 0 (no azimuth offset).
        rot[lid] = _correction(entry, "rot_correction", lid, 0.0)
    if not (np.all(np.isfinite(vert)) and np.all(np.isfinite(rot))):
        raise InvalidParameter("the Velodyne calibration's corrections must be finite numbers")
    # Said in radians first: a table in degrees (a VeloView db.xml copied over) is the likely
    # cause; check_elevations below says the same limit (±90°) in degrees.
    if np.any(np.abs(vert) >= np.pi / 2):
        raise InvalidParameter("the Velodyne calibration's vert_correction values must be "
                               "elevations in radians (|value| < pi/2)")
    # An azimuth offset is at most half a turn either way (real tables: at most 10°); beyond
    # it the same offset is the other way round.
    if np.any(np.abs(rot) >= np.pi):
        raise InvalidParameter("the Velodyne calibration's rot_correction values must be "
                               "azimuth offsets in radians (|value| < pi)")
    el = np.degrees(vert)
    check_elevations(el, "the Velodyne calibration is not a real one")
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
    except ValueError as exc:  # pydantic's ValidationError: its first error is the sentence
        raise InvalidParameter(
            f"the Velodyne calibration is not a real one: {first_error(exc, field=False)}"
        ) from exc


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


# ---------------------------------------------------------------------------- rings from order
#: Fewest returns a recovered ring must hold (a ring with fewer is no evidence of a laser).
ORDER_MIN_RING_POINTS = 16
#: Points either side of a provisional ring boundary searched for the laser change.
_ORDER_WINDOW = 64
#: Largest share of consecutive returns of one ring whose elevations differ by more than half
#: the smallest gap between adjacent rings (measured on SemanticKITTI seq00 frames 0-2: 1.2 %).
_ORDER_MAX_ROUGH_SHARE = 0.05


def rings_from_order(
    xyz: npt.NDArray[np.float32], beams: int
) -> npt.NDArray[np.int16] | None:
    """Ring (laser) id of every point of an unorganised scan stored laser by laser, else None.

    Some datasets store a spinning sensor's sweep *laser-major*: all the returns of one laser
    in azimuth order, then the next laser's. SemanticKITTI / KITTI do (measured on seq00
    frames 0-2): every laser's returns start in the forward direction (azimuth ≈ 0°), run once
    around, and the next laser, 0.2-0.6° lower, starts where the previous one stopped. The
    azimuth therefore wraps (+180° -> -180°) once *inside* every laser, behind the sensor,
    and the laser changes at the *cut* (≈ 0°), where the azimuth runs on smoothly but the
    elevation drops by a ring gap between two consecutive returns. So:

    1. Azimuth in turns, unwrapped along the point order (a step of more than half a turn
       is a wrap; a backward one, a single out-of-order return near ±180°, undoes one);
       a sensor turning the other way is mirrored first.
    2. Ring of a return = whole turns since the cut, ``floor(θ - cut)``. Provisional cut:
       the first return's azimuth. Refined cut: around each provisional boundary (±64
       returns) the laser change is the largest elevation drop between consecutive
       returns; the cut is the median azimuth halfway across those drops (never after the
       first return). The refined cut is used when it is earlier and its rings pass the
       checks below, else the provisional one (the first laser may have no return right at
       the cut, e.g. sky).
    3. Accepted only if the order really is laser by laser: exactly ``beams`` rings, each
       with at least 16 returns, every laser once (the ring never goes back or skips one);
       the rings' mean elevations strictly monotone in storage order (top-down or
       bottom-up); and within every ring consecutive returns nearly share an elevation (at
       most 5 % of them differ by more than half the smallest gap between adjacent rings).
       A firing-order scan (VLP-32C, HDL-32E as the ROS driver sends it: each firing's
       lasers together) has about one wrap in all, a shuffled one a wrap every few points.

    The rings are numbered by elevation, 0 = lowest beam, as the ROS velodyne driver numbers
    its ``ring`` field, so they can stand in for it (``Scan.extra["ring"]``). Pure numpy,
    O(N): elementwise passes, one cumulative sum, bincounts, no sort (5-10 ms of CPU per
    124k-point KITTI scan, measured on a busy 2-core machine).

    Args:
        xyz: (N, 3) float32 metres, sensor frame, in the scan's stored order. Points without
            a return (non-finite, or at the origin) are skipped: they are no part of any
            laser's sequence.
        beams: the sensor's laser count (the profile's layout), e.g. 64 for an HDL-64E.
    Returns:
        (N,) int16 ring ids in [0, beams), -1 for skipped points; None when the point order
        is not laser by laser (or ``beams`` is not in 1..1024).
    """
    x = np.asarray(xyz, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != 3 or not 1 <= beams <= 1024:
        return None
    n = x.shape[0]
    r2 = np.einsum("ij,ij->i", x, x)
    with np.errstate(invalid="ignore"):
        use = np.isfinite(r2) & (r2 > 0)
    every = bool(use.all())
    idx = None if every else np.flatnonzero(use)
    m = n if idx is None else idx.size
    if m < max(2, beams * ORDER_MIN_RING_POINTS):
        return None
    p = x if idx is None else x[idx]
    # float32 atan2 (vectorised): 1e-7 rad is far below the 0.08-0.18° between returns.
    az = np.arctan2(p[:, 1], p[:, 0]).astype(np.float64)
    az *= 1.0 / (2.0 * np.pi)  # turns in [-0.5, 0.5]
    step = np.diff(az)
    fwd, back = step < -0.5, step > 0.5
    net = int(np.count_nonzero(fwd)) - int(np.count_nonzero(back))
    if net < 0:  # the azimuth falls along the order (the sensor turns the other way): mirror
        az, step, net = -az, -step, -net
        fwd, back = back, fwd
    if not beams - 1 <= net <= beams:  # one wrap per laser (one fewer when cut at ±180°)
        return None
    theta = az
    theta[1:] += np.cumsum(fwd.astype(np.int64) - back)
    # sin(elevation): monotone in elevation, all the checks need (no arcsin).
    s = p[:, 2] / np.sqrt(r2 if idx is None else r2[idx])

    first_cut = float(theta[0])
    provisional = np.floor(theta - first_cut).astype(np.int64)
    refined = _refined_cut(theta, s, provisional)
    rings = None
    # The first return belongs to the first laser: the cut is never after it.
    if refined is not None and refined < first_cut:
        rings = _order_rings(theta, s, refined, beams)
    if rings is None:
        rings = _order_rings(theta, s, first_cut, beams, provisional)
    if rings is None:
        return None
    if idx is None:
        return rings
    out = np.full(n, -1, dtype=np.int16)
    out[idx] = rings
    return out


def _order_rings(
    theta: npt.NDArray[np.float64], s: npt.NDArray[np.float32], cut: float, beams: int,
    ring: npt.NDArray[np.int64] | None = None,
) -> npt.NDArray[np.int16] | None:
    """(M,) int16 rings (0 = lowest beam) of returns at unwrapped azimuths ``theta`` (M,)
    float64 turns with sin(elevation) ``s`` (M,) float32 for a cut at ``cut`` turns
    (``ring``: ``floor(theta - cut)`` when already computed), or None when they fail the
    checks of :func:`rings_from_order` (step 3)."""
    if ring is None:
        ring = np.floor(theta - cut).astype(np.int64)
    ring = ring - ring[0]
    jumps = np.diff(ring)
    if int(ring[-1]) + 1 != beams or jumps.min() < 0 or jumps.max() > 1:
        return None  # a laser seen twice, one without a return, or too many / too few
    count = np.bincount(ring, minlength=beams)
    if count.min() < ORDER_MIN_RING_POINTS:
        return None
    mean = np.bincount(ring, weights=s, minlength=beams) / count
    gaps = np.diff(mean)
    if not (np.all(gaps < 0) or np.all(gaps > 0)):
        return None
    if beams > 1:
        half_gap = np.float32(0.5 * float(np.abs(gaps).min()))
        inside = jumps == 0
        rough = np.count_nonzero(inside & (np.abs(np.diff(s)) > half_gap))
        if rough > _ORDER_MAX_ROUGH_SHARE * max(1, int(np.count_nonzero(inside))):
            return None
    top_first = beams > 1 and bool(gaps[0] < 0)
    # Elevation rank, 0 = lowest (the ROS driver's numbering).
    return ((beams - 1) - ring if top_first else ring).astype(np.int16)


def _refined_cut(
    theta: npt.NDArray[np.float64], s: npt.NDArray[np.float32], ring: npt.NDArray[np.int64]
) -> float | None:
    """The cut (turns) at the laser changes: around each boundary of the provisional rings
    ``ring`` (M,) (±``_ORDER_WINDOW`` returns) the consecutive pair whose sin(elevation)
    ``s`` (M,) changes most in the direction the rings run (the mean of the first and last
    ring tells which); the median over boundaries of the azimuth halfway across, each taken
    back to the first turn. None without a boundary."""
    b = np.flatnonzero(np.diff(ring) != 0) + 1  # first return of each later ring
    m = theta.size
    if b.size == 0 or m < 2:
        return None
    down = float(np.sign(s[b[-1]:].mean() - s[: b[0]].mean())) or 1.0
    win = np.clip(b[:, None] + np.arange(-_ORDER_WINDOW, _ORDER_WINDOW + 1)[None, :], 1, m - 1)
    change = (s[win] - s[win - 1]) * np.float32(down)
    j = win[np.arange(b.size), np.argmax(change, axis=1)]
    mid = 0.5 * (theta[j] + theta[j - 1])
    # The change found near boundary b starts ring[b]: it sits that many turns after the cut.
    return float(np.median(mid - (ring[b] - ring[0])))
