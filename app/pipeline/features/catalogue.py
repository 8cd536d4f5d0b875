"""The fused classifier's feature catalogue: the features' names, the default sets and the
parameters of their definitions (computed by :mod:`app.pipeline.features.compute`).

Feature catalogue (:data:`FEATURE_NAMES`; float32, defined for every cell holding a valid
point; I in reference counts, R in m, z in m in the sensor frame):

============================ ===========================================================
log_irr                      ln(1 + I R²): range-corrected intensity
log_rho                      log_irr - ln cos α with α = arccos|n·l| capped at
                             ``alpha_max_deg``: the paper's ρ̂ (eq. 3) with geometric α, where
                             it is defined (normal ok and R > ``near_range_m``); else log_irr
rho_defined                  1 where log_rho is ρ̂, else 0
cos_incidence                |n·l| (0 without a normal)
normal_z                     |n_z|: 1 on level ground, 0 on a vertical wall (0 without normal)
normal_ok                    1 where the point has a normal
sqrt_range                   sqrt(R / 1 m)
height_fine                  sqrt(z - lowest z of the point's fine xy cell)
height_coarse                sqrt(z - lowest z of the 3 x 3 coarse cells around the point)
below_top_fine               sqrt(highest z of the fine cell - z)
below_top_coarse             sqrt(highest z of the coarse cell - z)
height_above_sensor_ground   z - ground level under the sensor (m, signed): the median lowest
                             z of the coarse cells 3-20 m away, so it does not depend on how
                             high the sensor is mounted
win_intensity_mean           mean of log_irr over the window
win_intensity_std            standard deviation of log_irr over the window
win_z_std                    sqrt(std of z over the window / 1 cm)
win_range_std                sqrt(100 std(R) / R) over the window
win_normal_coherence         |mean normal| over the window's points with normals (1 on a
                             plane, lower on foliage)
win_fill                     window points used / window size (edges and holes lower it)
linearity                    (λ1 - λ2) / λ1 of the window covariance (λ1 >= λ2 >= λ3)
planarity                    (λ2 - λ3) / λ1
scattering                   λ3 / λ1 (all three 0 with fewer than 3 window points)
============================ ===========================================================

Logs and square roots are part of the definitions so that a network sees well-scaled inputs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

from app.errors import InvalidParameter

#: Every feature the fused classifier can read (see the module docstring).
FEATURE_NAMES: tuple[str, ...] = (
    "log_irr",
    "log_rho",
    "rho_defined",
    "cos_incidence",
    "normal_z",
    "normal_ok",
    "sqrt_range",
    "height_fine",
    "height_coarse",
    "below_top_fine",
    "below_top_coarse",
    "height_above_sensor_ground",
    "win_intensity_mean",
    "win_intensity_std",
    "win_z_std",
    "win_range_std",
    "win_normal_coherence",
    "win_fill",
    "linearity",
    "planarity",
    "scattering",
)

#: The height features (computed together from the xy grids of :class:`FeatureParams`).
GROUND_FEATURES: tuple[str, ...] = (
    "height_fine", "height_coarse", "below_top_fine", "below_top_coarse",
    "height_above_sensor_ground",
)
#: The covariance shape features (closed-form eigenvalues of the window covariance).
SHAPE_FEATURES: tuple[str, ...] = ("linearity", "planarity", "scattering")

#: Features that place a point relative to the *sensor* rather than describe its surface:
#: range and height above the ground under the sensor. A model that reads them learns where
#: objects were in the scans it was fitted on, which does not carry over to a new scan
#: (DESIGN §7: 70.9 -> 48.9 mIoU on an unseen RELLIS scan with them, 66.8 -> 54.3 without).
POSITION_FEATURES: tuple[str, ...] = ("sqrt_range", "height_above_sensor_ground")

#: The default feature set of a fused model: the catalogue without the position features, the
#: covariance shape features, ``win_range_std`` and ``win_normal_coherence``. Chosen on the
#: protocols that measure transfer (``make feature-audit``: 8 held-out 45° blocks with a 3°
#: guard, every labelled class learned, coarse copies, smoothed, one network, paper-protocol
#: mIoU): RELLIS OS1 blocks 38.28 (with the position features 37.50; whole catalogue 36.44,
#: catalogue without position 37.55); fitted on SemanticKITTI and run on the RELLIS scan 17.78 (3.30
#: with the position features, 4.72 whole catalogue, 19.09 catalogue without position, which
#: costs the shape features' time).
DEFAULT_FEATURES: tuple[str, ...] = tuple(
    n for n in FEATURE_NAMES
    if n not in (*POSITION_FEATURES, *SHAPE_FEATURES, "win_range_std", "win_normal_coherence")
)
#: The whole catalogue without the position features: the HDL-64E's set (same audit, on
#: SemanticKITTI's held-out blocks: vegetation 61.44 IoU, terrain 12.15; the default set
#: 60.34 / 10.28; the whole catalogue 60.70 / 28.84, but its position features do not carry
#: over to another recording: 4.72 mIoU on the RELLIS scan against 19.09). The audit fits
#: with coarse copies and one network; the HDL-64E ships without them
#: (``coarse_copies_selection`` in its report) and three networks averaged, and its held-out
#: blocks then score 63.69 / 14.67.
TRANSFERABLE_FEATURES: tuple[str, ...] = tuple(
    n for n in FEATURE_NAMES if n not in POSITION_FEATURES
)


@dataclass(frozen=True)
class FeatureParams:
    """Parameters of the feature definitions (stored in every fused model's manifest).

    half_rows, half_cols: window half sizes in cells (rows = beams). target_cols: columns of
    the reduced range image (cells of several columns) or azimuth bins of a projection.
    max_range_jump: relative depth gate in (0, 1). knn, radius_m: k-nearest-neighbour windows
    (``unorganised="knn"``). fine_cell_m, coarse_cell_m, ground_extent_m: the xy grids of the
    height features (metres). near_range_m, alpha_max_deg: where ρ̂ is defined and the cap on
    α (degrees). unorganised: how an unorganised scan gets its windows.
    """

    half_rows: int = 2
    half_cols: int = 1
    target_cols: int = 512
    max_range_jump: float = 0.1
    knn: int = 15
    radius_m: float = 1.5
    fine_cell_m: float = 1.0
    coarse_cell_m: float = 4.0
    ground_extent_m: float = 120.0
    near_range_m: float = 6.0
    alpha_max_deg: float = 80.0
    unorganised: Literal["projection", "knn"] = "projection"

    def __post_init__(self) -> None:
        if not (0 <= self.half_rows <= 4 and 0 <= self.half_cols <= 8):
            raise InvalidParameter(
                f"window half sizes must be 0-4 rows and 0-8 columns, got {self.half_rows}, "
                f"{self.half_cols}"
            )
        if not (64 <= self.target_cols <= 8192):
            raise InvalidParameter(f"target_cols must be in 64..8192, got {self.target_cols}")
        if not (0 < self.max_range_jump < 1):
            raise InvalidParameter(f"max_range_jump must be in (0, 1), got {self.max_range_jump}")
        if not (1 <= self.knn <= 64):
            raise InvalidParameter(f"knn must be in 1..64, got {self.knn}")
        for name in ("radius_m", "fine_cell_m", "coarse_cell_m", "ground_extent_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise InvalidParameter(f"{name} must be a positive number of metres, got {v}")
        if not (self.fine_cell_m <= self.coarse_cell_m <= self.ground_extent_m):
            raise InvalidParameter("cell sizes must satisfy fine <= coarse <= ground extent")
        if not (self.near_range_m >= 0 and 0 < self.alpha_max_deg < 90):
            raise InvalidParameter("near_range_m must be >= 0 and alpha_max_deg in (0, 90)")
        if self.unorganised not in ("projection", "knn"):
            raise InvalidParameter(
                f"unorganised must be 'projection' or 'knn', got {self.unorganised!r}"
            )

    @property
    def window_cells(self) -> int:
        """Cells of a full organised window."""
        return (2 * self.half_rows + 1) * (2 * self.half_cols + 1)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureParams:
        """Parse a manifest's parameters; InvalidParameter for unknown keys or bad values."""
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise InvalidParameter(f"unknown feature parameters {sorted(unknown)}")
        try:
            return cls(**d)
        except TypeError as exc:
            raise InvalidParameter(f"invalid feature parameters: {exc}") from exc


def check_feature_names(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` as a tuple when they are distinct catalogue entries, else InvalidParameter."""
    out = tuple(str(n) for n in names)
    unknown = [n for n in out if n not in FEATURE_NAMES]
    if unknown:
        raise InvalidParameter(f"unknown feature names {unknown}; see FEATURE_NAMES")
    if not out or len(set(out)) != len(out):
        raise InvalidParameter("feature names must be a non-empty list without repeats")
    return out
