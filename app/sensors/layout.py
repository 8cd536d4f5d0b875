"""The beam layout a sensor profile expects, and how well a scan's structure matches it.

A :class:`BeamLayout` is what a sensor's own calibration says: the number of beams, each
beam's elevation (and azimuth offset), the columns per frame and per-row pixel shift of an
Ouster, and which channel its intensity comes from. Routing (:mod:`app.pipeline.routing`)
chooses a profile only when the scan's structure matches its layout:

* rows of a range image, or beams of a ``ring`` field: row by row, the scan's median
  elevation against the layout's (:func:`compare_rows`);
* an unorganised cloud without rings: the elevations of its returns against the layout's
  beams (:func:`compare_cloud`): the share of returns within a quarter beam gap (at most
  0.2°) of some beam, and the share of beams that have returns.

Thresholds, measured on the shared real scans (``tests/sensors/test_routing_data.py``): rows
match when the median |Δ| is at most 0.6° and 90 % are within 1.5° (the ouster-sdk OS1-64
frame against the RELLIS OS1-64, two units of one model: median 0.42°, p90 0.55°; the nuScenes
HDL-32E rings against the VLP-32C: median 7.5°); clouds match when both shares are at least
0.6 (the RELLIS VLP-32C against its layout: 1.00 / 0.94, the nuScenes HDL-32E against the
driver's 32db.yaml: 0.78 / 0.81; the best wrong pair, the VLP-32C against an HDL-64E: 0.60 /
0.27). A dense layout
(HDL-64E, beams 0.35-0.5° apart) is near every elevation, so the first share says little
(SemanticKITTI against its own measured layout: 0.47): it also matches when at least 90 % of
its beams are seen and at most 1 % of the returns lie more than 1° beyond its span
(SemanticKITTI: 97 % / 0 %; the VLP-32C scan against it: 22 %, the HDL-32E: 48 %).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.errors import InvalidParameter

SensorFamily = Literal["ouster", "velodyne"]
#: Longest sensor model name (an Ouster ``prod_line`` such as "OS-1-64", a Velodyne model).
MAX_MODEL_CHARS = 80
#: Where a profile's intensity comes from: an Ouster's SIGNAL (photon counts) or REFLECTIVITY
#: (the sensor's own calibrated 8-bit value) channel, or a Velodyne's intensity byte.
IntensityChannel = Literal["SIGNAL", "REFLECTIVITY", "INTENSITY", "REMISSION"]

#: Row comparison: median and 90th percentile of |Δ elevation| (degrees).
ROW_MEDIAN_TOL_DEG = 0.6
ROW_P90_TOL_DEG = 1.5
#: Cloud comparison: least share of returns near a beam, and of beams with returns.
CLOUD_MIN_HIT = 0.6
CLOUD_MIN_COVERAGE = 0.6
#: A beam "has returns" with at least this many within its tolerance.
CLOUD_MIN_BEAM_RETURNS = 20
#: Dense layouts (HDL-64E: beams 0.35-0.5° apart, so any elevation is near some beam): match
#: when nearly every beam is seen and nearly no return lies beyond the layout's span.
DENSE_MIN_COVERAGE = 0.9
DENSE_MAX_OUTSIDE = 0.01
SPAN_SLACK_DEG = 1.0

#: Beam elevations lie strictly inside ±90° (degrees): a beam at ±90° points along the spin
#: axis, where spinning sweeps no ring at all, and beyond it an "elevation" is no angle above
#: the horizon (the same ray is a smaller elevation half a turn round).
MAX_ABS_ELEVATION_DEG = 90.0
#: Least elevation gap (degrees) between two beams of a sensor's own calibration document.
#: The closest beams of the real tables in ``../shared/data``: Velodyne VLS-128 0.11°, Ouster
#: OS2-128 0.14°, OS1-128 0.28°, HDL-64E (64e_utexas) 0.34°, OS0-128 0.43° (and 0.21° in the
#: ROS driver's HDL-64E S3 table, 64e_s3-xiesc.yaml, which is not there). A tenth of the
#: smallest: closer than this no real sensor puts two beams, and routing could not tell such
#: rows apart (a row matches within 0.6°, a cloud's return is "at" a beam within a quarter of
#: the gap).
MIN_BEAM_SEPARATION_DEG = 0.01


class BeamLayout(BaseModel):
    """A spinning multi-beam sensor's beam structure (validated, immutable).

    Angles in degrees. ``elevations_deg`` is in row order, row 0 = the top beam (the order of
    an Ouster range image and of :class:`app.scan.Grid` rows); ``azimuth_offsets_deg`` in the
    same order (empty when unknown).
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    family: SensorFamily
    model: str = Field(min_length=1, max_length=MAX_MODEL_CHARS)
    beams: int = Field(ge=2, le=512)
    elevations_deg: tuple[float, ...]
    azimuth_offsets_deg: tuple[float, ...] = ()
    #: Ouster: columns per frame (512, 1024, 2048, 4096); Velodyne: None (firings vary).
    columns: int | None = Field(None, ge=16, le=16384)
    #: Ouster: per-row pixel shift of the staggered image (ouster-sdk ``pixel_shift_by_row``).
    pixel_shift_by_row: tuple[int, ...] = ()
    lidar_mode: str | None = None
    udp_profile: str | None = None
    intensity_channel: IntensityChannel = "SIGNAL"
    serial: str | None = None
    #: Where these numbers come from (metadata JSON, calibration YAML, measured on a scan).
    source: str = ""

    @model_validator(mode="after")
    def _check(self) -> BeamLayout:
        el = np.asarray(self.elevations_deg, dtype=np.float64)
        if el.shape != (self.beams,):
            raise ValueError(f"{self.beams} beams need {self.beams} elevations, got {el.size}")
        # No minimum gap here: a stored profile's layout is loaded as it was registered; the
        # sensors' documents are held to MIN_BEAM_SEPARATION_DEG when they come in.
        why = elevations_problem(el, min_separation_deg=0.0)
        if why is not None:
            raise ValueError(why)
        if self.azimuth_offsets_deg and len(self.azimuth_offsets_deg) != self.beams:
            raise ValueError(f"{self.beams} beams need {self.beams} azimuth offsets")
        if self.azimuth_offsets_deg and not np.all(
            np.abs(np.asarray(self.azimuth_offsets_deg)) < 180
        ):
            raise ValueError("beam azimuth offsets must be finite angles below 180 degrees")
        if self.pixel_shift_by_row and len(self.pixel_shift_by_row) != self.beams:
            raise ValueError(f"{self.beams} beams need {self.beams} pixel shifts")
        return self

    def row_elevations(self) -> npt.NDArray[np.float64]:
        """(beams,) float64 degrees, top row first, strictly decreasing (rows sorted)."""
        return np.sort(np.asarray(self.elevations_deg, dtype=np.float64))[::-1]

    def describe(self) -> str:
        """One phrase: "OS-1-128, 128 beams (+21.2..-21.6°), 1024 columns"."""
        el = self.row_elevations()
        cols = f", {self.columns} columns" if self.columns else ""
        return f"{self.model}, {self.beams} beams ({el[0]:+.1f}..{el[-1]:+.1f} deg){cols}"


def elevations_problem(
    elevations_deg: npt.ArrayLike, min_separation_deg: float = MIN_BEAM_SEPARATION_DEG
) -> str | None:
    """Why ``elevations_deg`` (degrees, any order) are no real sensor's beams, or None.

    Finite and strictly inside ±:data:`MAX_ABS_ELEVATION_DEG`; distinct (to 1e-4°, one beam
    per elevation); neighbours at least ``min_separation_deg`` apart. The reason is a phrase
    for the caller's sentence ("beam elevations must be ...").
    """
    el = np.asarray(elevations_deg, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(el)) or np.any(np.abs(el) >= MAX_ABS_ELEVATION_DEG):
        return "beam elevations must be finite angles between -90 and 90 degrees"
    if np.unique(np.round(el, 4)).size < el.size:
        return "beam elevations must be distinct (one per beam)"
    if el.size > 1:
        s = np.sort(el)
        gaps = np.diff(s)
        k = int(np.argmin(gaps))
        if gaps[k] < min_separation_deg:
            return (f"beams at {s[k]:+.4f} and {s[k + 1]:+.4f} degrees are {gaps[k]:.4f} "
                    f"degrees apart, and a real sensor's beams are at least "
                    f"{min_separation_deg:g} degrees apart")
    return None


def check_elevations(elevations_deg: npt.ArrayLike, what: str) -> None:
    """InvalidParameter ``"{what}: {reason}"`` when :func:`elevations_problem` finds one
    (``what``: e.g. "the Ouster metadata is not a real calibration"), at the minimum gap
    :data:`MIN_BEAM_SEPARATION_DEG`. For a sensor's own calibration document, read from a
    user: the one check of beam elevations both families share."""
    why = elevations_problem(elevations_deg)
    if why is not None:
        raise InvalidParameter(f"{what}: {why}")


@dataclass(frozen=True)
class Match:
    """How a scan's structure compares with one layout."""

    #: True: matches; False: contradicts; None: too little data to tell (routing never
    #: chooses on it, an explicit sensor= is not refused on it).
    ok: bool | None
    #: What was compared and the numbers ("rows: median |Δ| 0.17°, p90 0.41°").
    detail: str
    #: How far the scan is from the layout, to rank the layouts it matches (lower is
    #: closer): rows and rings the median |Δ elevation| in degrees, a cloud the share of
    #: returns away from every beam. Comparable between layouts for one scan only.
    error: float = math.inf
    #: A range image of another lidar mode (column count) than the layout's.
    other_mode: bool = False


def compare_rows(measured_deg: npt.ArrayLike, layout: BeamLayout) -> Match:
    """Row-by-row elevations (a range image's rows, or a ring field's beams) against ``layout``.

    Args:
        measured_deg: (R,) float degrees, top row first; NaN for rows without returns.
    """
    m = np.asarray(measured_deg, dtype=np.float64)
    if m.size != layout.beams:
        return Match(False, f"{m.size} beams seen, {layout.beams} expected")
    have = np.isfinite(m)
    if have.sum() < max(3, layout.beams // 4):
        return Match(None, f"{layout.beams} beams, too few rows with distant returns to "
                           "compare elevations")
    d = np.abs(m[have] - layout.row_elevations()[have])
    med, p90 = float(np.median(d)), float(np.percentile(d, 90))
    ok = med <= ROW_MEDIAN_TOL_DEG and p90 <= ROW_P90_TOL_DEG
    return Match(ok, f"{layout.beams} beams, row elevations within median {med:.2f} deg / "
                     f"p90 {p90:.2f} deg of the expected", med)


def beam_tolerances(elevations_deg: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(B,) degrees: a quarter of the gap to the nearest other beam, at most 0.2°."""
    el = np.sort(elevations_deg)
    gaps = np.diff(el)
    nearest = np.minimum(np.r_[np.inf, gaps], np.r_[gaps, np.inf])
    tol = np.minimum(0.25 * nearest, 0.2)
    order = np.argsort(elevations_deg)
    out = np.empty_like(tol)
    out[order] = tol
    return out


def compare_cloud(elevations_deg: npt.NDArray[np.float64], layout: BeamLayout) -> Match:
    """The elevations of an unorganised cloud's returns against ``layout``'s beams.

    Args:
        elevations_deg: (M,) float64 degrees of returns far enough from the sensor that the
            lasers' offsets from the origin do not matter (the caller takes R > 5 m).
    """
    if elevations_deg.size < CLOUD_MIN_BEAM_RETURNS * 4:
        return Match(None, "too few distant returns to compare elevations")
    beams = np.sort(layout.row_elevations())
    tol = beam_tolerances(beams)
    e = np.sort(elevations_deg)
    lo = np.searchsorted(e, beams - tol, side="left")
    hi = np.searchsorted(e, beams + tol, side="right")
    per_beam = hi - lo
    coverage = float(np.mean(per_beam >= CLOUD_MIN_BEAM_RETURNS))
    # Each return near at most one beam (tolerances are below half the gaps).
    hit = float(per_beam.sum() / e.size)
    outside = float(np.mean((e < beams[0] - SPAN_SLACK_DEG) | (e > beams[-1] + SPAN_SLACK_DEG)))
    ok = (hit >= CLOUD_MIN_HIT and coverage >= CLOUD_MIN_COVERAGE) or (
        coverage >= DENSE_MIN_COVERAGE and outside <= DENSE_MAX_OUTSIDE
    )
    return Match(ok, f"{hit:.0%} of the returns at the {layout.beams} expected beam "
                     f"elevations, {coverage:.0%} of those beams seen, {outside:.1%} outside "
                     "their span", 1.0 - hit)
