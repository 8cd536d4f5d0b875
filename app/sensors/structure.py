"""What a scan shows of its sensor: range-image grid, beams and their elevations, intensity units.

Routing (:mod:`app.pipeline.routing`) compares this with each profile's
:class:`~app.sensors.layout.BeamLayout`; it never trusts the point count alone.

* **Grid.** A scan whose point count is ``rows x cols`` for a shape some profile declares, or an
  Ouster shape (16/32/64/128 beams x 512/1024/2048/4096 columns), in either order (beam-major
  as ouster-sdk writes, column-major as RELLIS-3D stores), is organised when that order really
  forms a range image (:func:`app.pipeline.geometry.estimate.grid_is_plausible`: one beam per
  row, the columns in azimuth order through one turn). Its rows' median
  elevations are then measured on every 8th column or so (about 16k points).
* **Rings.** An unorganised scan with a ``ring`` field (a Velodyne driver's): per-ring median
  elevation of the returns beyond 2 m.
* **Cloud.** Otherwise the elevations of the returns beyond 5 m (at most 50k, evenly
  subsampled), compared with a layout's beams (:func:`app.sensors.layout.compare_cloud`).
* **Intensity units** (:func:`units_compatible`): judged from the values against each profile's
  own limits and normalisations.
* **Distance units** (:func:`distance_compatible`): the median range of the returns (on at most
  4,096 evenly spaced points) within the profile's maximum range. A scan in millimetres or
  centimetres (Ouster's RANGE channel is in mm), or in a map frame far from the sensor, got
  label 0 on every point with a 200 before; no real scan in metres has half its returns beyond
  its sensor's range.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.pipeline.geometry.estimate import grid_is_plausible, grid_sample
from app.pipeline.kernels import checks as _checks
from app.profiles import SensorProfile
from app.scan import Grid, GridOrder, IntensityEvidence, Scan, intensity_evidence
from app.sensors.velodyne import ring_elevations

OUSTER_SHAPES: tuple[tuple[int, int], ...] = tuple(
    (rows, cols) for rows in (16, 32, 64, 128) for cols in (512, 1024, 2048, 4096)
)
#: Returns closer than this are left out of the cloud elevations (laser offsets, the vehicle).
CLOUD_MIN_RANGE_M = 5.0
CLOUD_MAX_SAMPLES = 50_000
#: Points sampled (evenly) for the median range of the distance-units check.
RANGE_SAMPLES = 4096
#: Fewer sampled returns than this say nothing about a scan's units (a degenerate upload).
MIN_RANGE_RETURNS = 100
ROW_MIN_RANGE_M = 2.0
ORDERS: tuple[GridOrder, ...] = ("beam-major", "column-major")


@dataclass(frozen=True)
class ScanStructure:
    """The measured structure of one scan.

    Attributes:
        points: N. returns: points with a finite, non-zero range.
        grid: the range-image layout the point order forms, or None.
        row_elevations: (rows,) float64 degrees, top row first, NaN for rows without
            returns (organised scans only).
        ring_elevations: (rings,) float64 degrees, top beam first (a ``ring`` field).
        cloud_elevations: (M,) float64 degrees of returns beyond 5 m (unorganised, no ring).
        median_range_m: median range (m, if the scan is in metres) of the returns among
            :data:`RANGE_SAMPLES` evenly spaced points; None with too few returns there.
    """

    points: int
    returns: int
    grid: Grid | None = None
    #: The grid was found by :func:`~app.pipeline.geometry.estimate.grid_is_plausible` (not
    #: given with the scan), so a segmenter need not check it again.
    grid_checked: bool = False
    row_elevations: npt.NDArray[np.float64] | None = None
    ring_elevations: npt.NDArray[np.float64] | None = None
    cloud_elevations: npt.NDArray[np.float64] | None = None
    median_range_m: float | None = None

    @property
    def beams(self) -> int | None:
        """The beam count seen (grid rows or rings), None for a plain cloud."""
        if self.grid is not None:
            return self.grid.rows
        if self.ring_elevations is not None:
            return int(self.ring_elevations.size)
        return None

    def describe(self) -> str:
        """One phrase for error messages: "an organised 128 x 1024 beam-major range image
        (elevations +10.8..-11.1°)"."""
        if self.returns == 0:
            return f"{self.points} points without a return"
        if self.grid is not None:
            el = self.row_elevations
            span = ""
            if el is not None and np.isfinite(el).any():
                span = f" (elevations {np.nanmax(el):+.1f}..{np.nanmin(el):+.1f} deg)"
            return (f"an organised {self.grid.rows} x {self.grid.cols} {self.grid.order} range "
                    f"image{span}")
        if self.ring_elevations is not None:
            el = self.ring_elevations
            return (f"an unorganised scan with {el.size} rings (elevations {el[0]:+.1f}.."
                    f"{el[-1]:+.1f} deg)")
        ce = self.cloud_elevations
        if ce is not None and ce.size:
            lo, hi = np.percentile(ce, [0.5, 99.5])
            return (f"an unorganised scan of {self.points} points without rings (elevations "
                    f"{hi:+.1f}..{lo:+.1f} deg)")
        return f"an unorganised scan of {self.points} points"


def _ranges(xyz: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
    x = xyz.astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        r: npt.NDArray[np.float64] = np.sqrt(np.einsum("ij,ij->i", x, x))
    return r


def row_elevations(xyz: npt.NDArray[np.float32], grid: Grid) -> npt.NDArray[np.float64]:
    """(rows,) float64 median elevation (degrees) of each row's returns beyond 2 m, NaN for a
    row with fewer than 2.

    Measured on every ``cols // 128``-th column (staggered columns are fine: a row is one beam),
    in the grid check's compiled pass (0.44 ms per OS1-64 scan against 1.2-1.4 ms of numpy: a
    median per row).
    """
    med = np.empty(grid.rows, dtype=np.float64)
    spread = np.empty(grid.rows, dtype=np.float64)
    counts = np.empty(grid.rows, dtype=np.int64)
    # Beyond 2 m only: the beams' origins sit 1-3 cm off the sensor's (Ouster
    # lidar_origin_to_beam_origin), which tilts the elevation of near returns by up to ~1.5°.
    _checks.row_elevation_medians(np.asarray(xyz), grid_sample(grid), med, spread, counts,
                                  ROW_MIN_RANGE_M)
    out: npt.NDArray[np.float64] = np.where(counts >= 2, np.degrees(med), np.nan)
    return out


def candidate_grids(n: int, profiles: Iterable[SensorProfile] = ()) -> list[Grid]:
    """Grids with ``n`` cells to try: the profiles' declared shapes and the Ouster shapes, most
    rows first, each in both orders (beam-major first; distinct)."""
    shapes: list[tuple[int, int]] = []
    for p in profiles:
        for spec in p.grids:
            shapes.append((spec.rows, spec.cols))
        lay = getattr(p, "layout", None)
        if lay is not None and lay.columns:
            shapes.append((lay.beams, lay.columns))
    shapes.extend(OUSTER_SHAPES)
    # Most rows first: a real image read with half its rows (two beams per row) can still look
    # plausible (measured: the OS1-32 frame as 16 x 2048), the other way round it cannot (two
    # rows of one beam are not strictly ordered in elevation).
    shapes.sort(key=lambda s: -s[0])
    out: list[Grid] = []
    for rows, cols in shapes:
        if rows * cols != n:
            continue
        for order in ORDERS:
            g = Grid(rows, cols, order)
            if g not in out:
                out.append(g)
    return out


def median_range(xyz: npt.NDArray[np.float32]) -> float | None:
    """Median range of the finite, non-zero returns among at most :data:`RANGE_SAMPLES`
    evenly spaced points of (N, 3) ``xyz`` (about 0.1 ms; None when the sample has fewer than
    :data:`MIN_RANGE_RETURNS`)."""
    step = max(1, len(xyz) // RANGE_SAMPLES)
    r = _ranges(xyz[::step])
    r = r[np.isfinite(r) & (r > 0)]
    return float(np.median(r)) if r.size >= MIN_RANGE_RETURNS else None


def measure(scan: Scan, profiles: Iterable[SensorProfile] = ()) -> ScanStructure:
    """The structure of ``scan`` (see the module docstring); ``profiles`` add grid shapes."""
    xyz = scan.xyz
    n = len(scan)
    returns = _checks.count_returns(xyz)
    if returns == 0:
        return ScanStructure(n, 0)
    med = median_range(xyz)
    if scan.grid is not None:
        # Given by the reader (an Ouster recording's metadata) or the client: trusted as the
        # layout; its rows are still compared with the profile's beams.
        return ScanStructure(n, returns, median_range_m=med, grid=scan.grid,
                             row_elevations=row_elevations(xyz, scan.grid))
    for grid in candidate_grids(n, profiles):
        if grid_is_plausible(xyz, grid):
            return ScanStructure(n, returns, median_range_m=med, grid=grid, grid_checked=True,
                                 row_elevations=row_elevations(xyz, grid))
    ring = scan.extra.get("ring")
    if ring is not None:
        rings = ring_elevations(ring, xyz)
        if rings is not None:
            return ScanStructure(n, returns, median_range_m=med, ring_elevations=rings)
    rng = _ranges(xyz)  # only a plain cloud needs every range (~4 ms per 131k points)
    far = np.flatnonzero(np.isfinite(rng) & (rng > CLOUD_MIN_RANGE_M) & np.isfinite(xyz[:, 2]))
    if far.size > CLOUD_MAX_SAMPLES:
        far = far[:: far.size // CLOUD_MAX_SAMPLES + 1]
    el = np.degrees(np.arcsin(np.clip(xyz[far, 2].astype(np.float64) / rng[far], -1.0, 1.0)))
    return ScanStructure(n, returns, median_range_m=med, cloud_elevations=el)


def distance_compatible(profile: SensorProfile, structure: ScanStructure) -> tuple[bool, str]:
    """Can the scan's coordinates be metres in the sensor's frame, for ``profile``?
    (compatible, what was seen): its median range within the profile's ``max_range_m``."""
    m = structure.median_range_m
    if m is None:
        return True, "no range measured"
    seen = f"the median return is {m:,.0f} m from the sensor" if m >= 10 else \
        f"the median return is {m:.2g} m from the sensor"
    return m <= profile.max_range_m, seen


def units_compatible(profile: SensorProfile, intensity: npt.NDArray[np.float32],
                     evidence: IntensityEvidence | None = None,
                     scale: float | None = None) -> tuple[bool, str]:
    """Can ``intensity`` be in ``profile``'s units? (compatible, what was seen).

    After the profile's own scale detection (raw/65535, 8-bit/255, ...):
    * count-like units (``max_raw_intensity > 1``): values at most ``max_raw_intensity``, and
      either integers or above 1 (values all within 0..1 that are no recognised normalisation
      are not counts, e.g. KITTI remission);
    * 8-bit units (``max_raw_intensity <= 255``) also need integers;
    * fraction units (``max_raw_intensity <= 1``): values within 0..max.
    No finite value at all is compatible with anything (nothing to label). ``scale``: the
    profile's detected scale for these values, when the caller has it.
    """
    ev = evidence or intensity_evidence(intensity)
    if ev.count == 0:
        return True, "no finite intensity"
    if scale is None:
        scale = profile.detect_intensity_scale(intensity, ev)
    peak = ev.peak * scale
    integral = ev.integral or scale != 1.0
    limit = profile.max_raw_intensity
    kind = " (8-bit integers)" if ev.integral and ev.peak <= 255 else " (integers)"
    seen = (f"intensity up to {ev.peak:g}" + (kind if ev.integral else "")
            + (f", read as raw / {scale:g}" if scale != 1.0 else ""))
    if peak > limit * (1 + 1e-6):
        return False, seen
    if limit > 1:
        if limit <= 255 and not integral:
            return False, seen
        if not integral and peak <= 1:
            return False, seen
    return True, seen
