"""Sensor profiles: validated data describing one sensor and how to calibrate it.

A profile version on disk (``model_store/<name>/<version>/profile.json``) is parsed once into
:class:`SensorProfile`; everything per-scan (intensity scale detection, Q(r) evaluation,
range gating) is a method here so that the pipeline never re-derives it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

from app.errors import InvalidParameter
from app.pipeline.kernels.points import box_members
from app.scan import Grid, GridOrder, IntensityEvidence, intensity_evidence
from app.sensors.layout import BeamLayout

#: RELLIS-3D semantic ids of the paper's five classes, in the paper's order.
PAPER_CLASSES: dict[str, int] = {"grass": 3, "tree": 4, "person": 17, "bush": 19, "puddle": 31}
CLASS_NAMES: dict[int, str] = {v: k for k, v in PAPER_CLASSES.items()}

IntensityUnits = Literal[
    "ouster-raw-counts", "velodyne-8bit", "ouster-reflectivity-8bit", "kitti-remission"
]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class GridSpec(_Frozen):
    """A range-image layout this sensor produces (``rows`` beams x ``cols`` columns)."""

    rows: int = Field(gt=0)
    cols: int = Field(gt=0)
    order: GridOrder = "column-major"

    def grid(self) -> Grid:
        return Grid(self.rows, self.cols, self.order)


class NormalParams(_Frozen):
    """Surface-normal estimation parameters.

    Organised scans use range-image neighbours: a neighbour is used only when its range differs
    from the centre's by less than ``max_range_jump`` (relative), so normals never straddle a
    depth edge. 0.25 because adjacent OS1-64 beams on flat ground already differ by more than
    10 % in range beyond ~19 m (grazing incidence); 0.1 left 12 % of labelled points without
    a normal on RELLIS 000001, 0.25 leaves ~5 %.
    Unorganised scans use open3d's hybrid KD-tree search.
    """

    max_range_jump: float = Field(0.25, gt=0, le=1.0)
    radius_m: float = Field(0.5, gt=0)
    max_nn: int = Field(16, ge=3)


class EgoBox(_Frozen):
    """The axis-aligned box (sensor frame, metres) holding the vehicle's own returns.

    A sensor sees parts of the vehicle it is mounted on (body, rack, mast) in every scan; no
    scene class describes them (RELLIS-3D labels them void), and left to the classifiers they
    come out as whatever their intensity resembles (on RELLIS: "person"). Returns inside the
    box get label 0.
    """

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]

    @model_validator(mode="after")
    def _check(self) -> EgoBox:
        for axis, (lo, hi) in (("x", self.x), ("y", self.y), ("z", self.z)):
            if not (np.isfinite(lo) and np.isfinite(hi) and lo < hi):
                raise ValueError(f"ego box {axis} must be finite with min < max, got {(lo, hi)}")
        return self

    @classmethod
    def parse(cls, text: str) -> EgoBox:
        """From ``"x_min,x_max,y_min,y_max,z_min,z_max"`` (metres); ValueError if malformed."""
        parts = [p.strip() for p in text.split(",")]
        if len(parts) != 6:
            raise ValueError(f"an ego box needs 6 comma-separated numbers, got {len(parts)}")
        try:
            v = [float(p) for p in parts]
        except ValueError as exc:
            raise ValueError("an ego box needs 6 numbers (metres)") from exc
        return cls(x=(v[0], v[1]), y=(v[2], v[3]), z=(v[4], v[5]))

    @classmethod
    def from_option(cls, text: str | None) -> EgoBox | Literal["profile"] | None:
        """A user's ``ego_box`` option (HTTP query, CLI flag): omitted -> ``"profile"`` (the
        profile's box), ``none`` -> no box, else six numbers (see :meth:`parse`);
        InvalidParameter naming the expected form otherwise."""
        if text is None:
            return "profile"
        if text.strip().lower() == "none":
            return None
        try:
            return cls.parse(text)
        except ValueError as exc:  # pydantic's ValidationError included (min >= max, inf, NaN)
            raise InvalidParameter(
                "ego_box must be 'none' or six finite numbers x_min,x_max,y_min,y_max,z_min,"
                "z_max (metres, sensor frame) with min < max on every axis"
            ) from exc

    def contains(
        self, xyz: npt.NDArray[np.float32], rng: npt.NDArray[np.float32]
    ) -> npt.NDArray[np.intp]:
        """Indices of the points inside the box.

        Args:
            xyz: (N, 3) float32 metres (any values: NaN is never inside).
            rng: (N,) float32 metres, the points' ranges (a cheap pre-filter: only points
                closer than the box's farthest corner are tested).
        Returns:
            (K,) intp point indices, ascending (points with R = 0, no return, are never
            reported).
        """
        far = float(np.sqrt(sum(max(lo * lo, hi * hi) for lo, hi in (self.x, self.y, self.z))))
        out = np.empty(xyz.shape[0], dtype=np.intp)
        # One compiled pass (0.3 ms against 0.5 ms of masks and gathers on the OS1 scan); R = 0
        # is a point without a return (label 0 anyway): RELLIS stores 52k of them.
        m = box_members(
            np.asarray(xyz, dtype=np.float32), np.ascontiguousarray(rng, dtype=np.float32),
            far, *self.x, *self.y, *self.z, out,
        )
        return out[:m].copy()


class QModel(_Frozen):
    """Velodyne-to-Ouster intensity conversion ``I_ouster = Q(r) * I_velodyne``.

    ``coefficients`` are numpy ``Polynomial`` coefficients (lowest degree first) in the scaled
    variable ``x = (2 r - (r_min + r_max)) / (r_max - r_min)``, so the fit is well conditioned.
    ``r`` is clamped to ``domain`` before evaluation: a high-degree polynomial explodes
    outside the range it was fitted on.
    """

    coefficients: list[float] = Field(min_length=1)
    domain: tuple[float, float]
    #: Q(r) is divided by (r / 1 m) ** range_power (clamped r): 2 for an Ouster profile that
    #: reads REFLECTIVITY, already range-compensated (app/sensors/ouster.py). 0: a polynomial.
    range_power: float = Field(0.0, ge=0, le=4)

    @model_validator(mode="after")
    def _check_domain(self) -> QModel:
        lo, hi = self.domain
        if not (np.isfinite(lo) and np.isfinite(hi) and 0 <= lo < hi):
            raise ValueError(f"Q(r) domain must be 0 <= r_min < r_max, got {self.domain}")
        if not all(np.isfinite(self.coefficients)):
            raise ValueError("Q(r) coefficients must be finite")
        return self

    def __call__(self, r: npt.NDArray[np.floating]) -> npt.NDArray[np.float32]:
        """Q at ranges ``r`` (metres, any shape) -> float32, same shape, clamped domain."""
        lo, hi = self.domain
        x = (2.0 * np.clip(r, lo, hi) - (lo + hi)) / (hi - lo)
        q = np.polynomial.polynomial.polyval(x, np.asarray(self.coefficients, dtype=np.float64))
        if self.range_power:
            q = q / np.clip(r, lo, hi) ** self.range_power
        return np.maximum(q, 0.0).astype(np.float32)


class SensorProfile(_Frozen):
    """Everything the pipeline needs to know about one sensor (validated, immutable).

    Units: ranges in metres; intensity in ``intensity_units`` after ``intensity scale``
    detection (see :meth:`detect_intensity_scale`).
    """

    name: str = Field(pattern=r"^[a-z0-9][a-z0-9-]{0,62}$")
    sensor_model: str
    intensity_units: IntensityUnits
    #: Scales a client may have divided the intensity by (RELLIS-3D stores Ouster raw/65535).
    normalized_scales: tuple[float, ...] = ()
    #: Largest raw intensity the sensor can report (used to reject nonsense scales).
    max_raw_intensity: float = Field(gt=0)
    min_range_m: float = Field(ge=0)
    max_range_m: float = Field(gt=0)
    #: Below this range η(R) != 1 (paper: 6 m): the paper's calibration does not hold.
    near_range_m: float = Field(6.0, ge=0)
    grids: tuple[GridSpec, ...] = ()
    normals: NormalParams = NormalParams()
    #: Largest angle of incidence used in 1/cos α (avoids dividing by ~0 at grazing angles).
    alpha_max_deg: float = Field(80.0, gt=0, lt=90)
    #: Profile whose calibrated-intensity scale this one maps onto (Velodyne -> Ouster).
    reference_profile: str | None = None
    classifier: Literal["modes", "fused"] = "modes"
    #: Fused classifier: a point whose top class probability is below this gets label 0
    #: ("not confident"); chosen by the fit on the held-out protocols (report.json).
    min_confidence: float = Field(0.0, ge=0.0, le=1.0)
    #: Returns from the vehicle itself, labelled 0 (None: no such region).
    ego_box: EgoBox | None = None
    #: The beam structure this profile's sensor has (routing compares scans with it; None:
    #: a version written before profiles carried one, see app/sensors/known.py).
    layout: BeamLayout | None = None
    #: Unorganised scans without a ``ring`` field are stored laser by laser (SemanticKITTI):
    #: recover each point's ring from the point order (app/sensors/velodyne.py
    #: ``rings_from_order``, checked against the layout's beam count) and use it (or the
    #: scan's own ``ring`` field) as the rows of the fused features' projection.
    rings_from_order: bool = False
    #: Also project the normals onto those recovered rings (range-image normals: 22-26 ms of
    #: CPU per SemanticKITTI scan against 97-106 ms for open3d's KD-tree, one thread, plus
    #: 5-10 ms for the rings) instead of using the KD-tree. Off for the HDL-64E: on its
    #: held-out blocks (build_store) the fused model scored 38.1 semantickitti mIoU with
    #: KD-tree normals against 34.5 with projected ones (which also leave 3.2 % of the valid
    #: returns without a normal, against 0.4 %).
    normals_from_order_rings: bool = False

    @model_validator(mode="after")
    def _check_ranges(self) -> SensorProfile:
        if self.min_range_m >= self.max_range_m:
            raise ValueError("min_range_m must be below max_range_m")
        return self

    def detect_intensity_scale(self, intensity: npt.NDArray[np.float32],
                               evidence: IntensityEvidence | None = None) -> float:
        """Factor that brings ``intensity`` to ``intensity_units``.

        A normalised scale ``s`` is recognised when every finite value lies in [0, 1] and
        ``value * s`` is (within float32 rounding) an integer: raw sensor counts divided by s.
        Returns 1.0 when the values already look raw. ``evidence``: ``intensity``'s, when the
        caller has it already (:func:`app.scan.intensity_evidence`).
        """
        ev = evidence if evidence is not None else intensity_evidence(intensity)
        if ev.count == 0 or ev.peak > 1.0 or ev.low < 0:
            return 1.0
        sample = ev.nonzero_sample
        if sample.size == 0:
            return 1.0
        if np.all(sample == np.round(sample)):
            return 1.0  # already integral raw values (e.g. only 0 and 1): nothing to undo
        for s in self.normalized_scales:
            scaled = sample * s
            # float32 keeps ~7 significant digits: allow that much relative error.
            tol = np.maximum(1e-3, scaled * 2e-6)
            if np.all(np.abs(scaled - np.round(scaled)) <= tol):
                return float(s)
        return 1.0

    def match_grid(self, n_points: int) -> Grid | None:
        """The first declared grid with ``n_points`` cells, else None."""
        for spec in self.grids:
            if spec.rows * spec.cols == n_points:
                return spec.grid()
        return None


def builtin_profiles() -> dict[str, SensorProfile]:
    """The static parameters of the shipped sensors (fitted parts live in the store)."""
    ouster = SensorProfile(
        name="ouster-os1-64",
        sensor_model="Ouster OS1-64",
        intensity_units="ouster-raw-counts",
        normalized_scales=(65535.0,),
        max_raw_intensity=65535.0,
        min_range_m=0.8,
        max_range_m=120.0,
        near_range_m=6.0,
        grids=(
            GridSpec(rows=64, cols=2048, order="column-major"),
            GridSpec(rows=64, cols=1024, order="column-major"),
            GridSpec(rows=64, cols=512, order="column-major"),
        ),
        normals=NormalParams(max_range_jump=0.25, radius_m=0.5, max_nn=16),
        # The RELLIS-3D vehicle seen by its OS1-64: every return of 000001 in this box is
        # labelled void (16,774 of them, 0.8-2.4 m from the sensor) and no labelled return is.
        ego_box=EgoBox(x=(0.6, 2.1), y=(-1.99, 0.6), z=(-0.7, 0.6)),
    )
    velodyne = SensorProfile(
        name="velodyne-vlp32c",
        sensor_model="Velodyne VLP-32C (Ultra Puck)",
        intensity_units="velodyne-8bit",
        normalized_scales=(255.0,),
        max_raw_intensity=255.0,
        min_range_m=0.5,
        max_range_m=200.0,
        near_range_m=6.0,
        grids=(),
        normals=NormalParams(max_range_jump=0.25, radius_m=0.8, max_nn=16),
        reference_profile="ouster-os1-64",
        # The same vehicle seen by its VLP-32C (no ground truth of its own): the box around
        # the returns of vel000104 within 2.1 m of the sensor (all 8,853 of them, above the
        # ground; 8,860 returns in all, none beyond 2.22 m), mostly the vehicle behind the
        # sensor and the mount under it.
        ego_box=EgoBox(x=(-1.95, 0.5), y=(-0.75, 1.65), z=(-0.9, 0.6)),
    )
    hdl64e = SensorProfile(
        name="velodyne-hdl64e",
        sensor_model="Velodyne HDL-64E (SemanticKITTI remission)",
        # KITTI's remission: the HDL-64E's intensity byte as published by KITTI, a fraction
        # 0..0.99 in steps of 0.01; converted to Ouster counts by a fitted Q(r) like the VLP-32C.
        intensity_units="kitti-remission",
        normalized_scales=(),
        max_raw_intensity=1.0,
        min_range_m=0.9,
        max_range_m=120.0,
        near_range_m=6.0,
        grids=(),
        normals=NormalParams(max_range_jump=0.25, radius_m=0.8, max_nn=16),
        reference_profile="ouster-os1-64",
        # The KITTI car's roof under the sensor: the box (5 cm margin) around the returns of
        # seq00 frames 0-2 within 2.5 m of the sensor (32, 37, 37 of them, all unlabelled,
        # 1.30-2.26 m away; the next return is 2.67 m away).
        ego_box=EgoBox(x=(-1.55, 1.72), y=(-1.54, 1.5), z=(-0.88, -0.45)),
        # KITTI stores each laser's returns in sequence (measured on seq00 frames 0-2): the
        # rings give the features' projection its 64 rows; the normals stay the KD-tree's
        # (more accurate here, see normals_from_order_rings).
        rings_from_order=True,
    )
    return {p.name: p for p in (ouster, velodyne, hdl64e)}
