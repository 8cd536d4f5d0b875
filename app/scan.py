"""The in-memory scan every decoder produces and the pipeline consumes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter

FloatArray = npt.NDArray[np.float32]
GridOrder = Literal["column-major", "beam-major"]


@dataclass(frozen=True)
class Grid:
    """How the flat point order maps onto the sensor's range image.

    ``rows`` are beams (row 0 = top beam), ``cols`` azimuth columns.
    ``column-major``: flat index = col * rows + row (RELLIS-3D OS1-64 ``.bin``:
    ``reshape(2048, 64)`` gives [column, beam]).
    ``beam-major``: flat index = row * cols + col (Ouster SDK frames).
    """

    rows: int
    cols: int
    order: GridOrder = "column-major"

    @property
    def size(self) -> int:
        return self.rows * self.cols

    def to_image(self, flat: np.ndarray) -> np.ndarray:
        """(N, ...) -> (rows, cols, ...) view (a copy only for column-major, via transpose)."""
        if flat.shape[0] != self.size:
            raise BadInput(
                f"scan has {flat.shape[0]} points but the {self.rows}x{self.cols} grid needs "
                f"{self.size}"
            )
        tail = flat.shape[1:]
        if self.order == "column-major":
            img = flat.reshape(self.cols, self.rows, *tail)
            return np.swapaxes(img, 0, 1)
        return flat.reshape(self.rows, self.cols, *tail)

    def to_flat(self, image: np.ndarray) -> np.ndarray:
        """(rows, cols, ...) -> (N, ...) in this grid's flat order (inverse of ``to_image``)."""
        tail = image.shape[2:]
        if self.order == "column-major":
            return np.ascontiguousarray(np.swapaxes(image, 0, 1)).reshape(self.size, *tail)
        return np.ascontiguousarray(image).reshape(self.size, *tail)


@dataclass
class Scan:
    """One LiDAR sweep.

    Attributes:
        xyz: (N, 3) float32, metres, sensor frame. No-return points may be (0, 0, 0).
        intensity: (N,) float32, in the units the file carried (the profile converts them).
        grid: range-image organisation when known, else None (unorganised).
        extra: other per-point fields by name, each (N,) (e.g. ``ring``, ``time``).
        grid_checked: ``grid`` was found by the range-image check (the routing's), so the
            segmenter need not check it again (0.6-0.9 ms per OS1-64 scan).
    """

    xyz: FloatArray
    intensity: FloatArray
    grid: Grid | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    grid_checked: bool = False

    def __post_init__(self) -> None:
        xyz = np.asarray(self.xyz)
        inten = np.asarray(self.intensity)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise BadInput(f"xyz must have shape (N, 3), got {xyz.shape}")
        if inten.shape != (xyz.shape[0],):
            raise BadInput(
                f"intensity must have one value per point ({xyz.shape[0]}), got {inten.shape}"
            )
        if xyz.dtype != np.float32:
            xyz = xyz.astype(np.float32)
        if inten.dtype != np.float32:
            inten = inten.astype(np.float32)
        self.xyz = xyz
        self.intensity = inten
        if self.grid is not None and self.grid.size != xyz.shape[0]:
            raise BadInput(
                f"grid {self.grid.rows}x{self.grid.cols} does not match {xyz.shape[0]} points"
            )
        for name, values in self.extra.items():
            if np.asarray(values).shape[:1] != (xyz.shape[0],):
                raise BadInput(f"field {name!r} must have one value per point")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def with_grid(self, grid: Grid | None, *, checked: bool = False) -> Scan:
        """The same points with another organisation (no copy of the arrays); ``checked``:
        the point order was found to form ``grid``."""
        return Scan(self.xyz, self.intensity, grid, self.extra, checked and grid is not None)


#: The explicit intensity scales the pipeline can apply: it multiplies float32 intensities, so
#: a factor outside float32's normal range turns every value into 0 or inf (all labels 0).
_F32 = np.finfo(np.float32)


def check_intensity_scale(intensity_scale: float) -> float:
    """``intensity_scale`` as a float when it is a usable factor (finite, positive and within
    float32's normal range, about 1.2e-38 to 3.4e38); InvalidParameter otherwise."""
    s = float(intensity_scale)
    if not (np.isfinite(s) and float(_F32.tiny) <= s <= float(_F32.max)):
        raise InvalidParameter(
            f"intensity_scale must be a positive finite number within float32's range "
            f"({float(_F32.tiny):.3g} to {float(_F32.max):.3g}), got {intensity_scale}"
        )
    return s


def check_scale_fits(intensity: FloatArray, intensity_scale: float, limit: float,
                     sensor: str) -> None:
    """InvalidParameter when an explicit ``intensity_scale`` puts every positive intensity of
    the scan above ``limit`` (the largest raw value ``sensor`` reports): every point would be
    masked as impossible and labelled 0, so the factor, not the scan, is wrong.

    Args:
        intensity: (N,) float32 in the file's units (NaN: no value).
        intensity_scale: the client's factor to the sensor's raw units.
        limit: the sensor's largest raw intensity.
    """
    with np.errstate(invalid="ignore"):
        positive = intensity[(intensity > 0) & (intensity < np.inf)]
    if positive.size == 0:
        return
    smallest = float(positive.min()) * float(intensity_scale)
    if smallest > limit:
        raise InvalidParameter(
            f"intensity_scale={intensity_scale:g} puts every intensity of the scan beyond what "
            f"{sensor} reports (the smallest becomes {smallest:.3g}, the sensor's largest raw "
            f"value is {limit:g}): send the factor that turns the values into raw units, or "
            "leave intensity_scale out to have it detected"
        )


def mask_impossible_intensity(scan: Scan, limit: float,
                              evidence: IntensityEvidence | None = None) -> Scan:
    """``scan`` with every intensity no sensor can report set to NaN (no copy when there is none).

    Impossible values (negative, above ``limit``, NaN, inf) are data, not errors (SPEC): such
    points get label 0 like no-return points. They must not reach the intensity-scale
    detection, the routing or the fits: one -1 or 1e30 in a RELLIS-style raw/65535 scan would
    otherwise make the whole scan look un-normalised and mislabel every other point, and a
    1e30 return would be classified as the brightest class.

    Args:
        scan: intensity (N,) float32 in the file's units.
        limit: the largest value a sensor can report in those units (> 0).
        evidence: the scan intensity's (:func:`intensity_evidence`), when the caller has it:
            a scan it shows to be all possible is returned without another pass.
    Returns:
        The same scan, or a new one sharing ``xyz``/``grid``/``extra`` whose (N,) float32
        intensity is NaN at the impossible values.
    """
    if evidence is not None and evidence.all_within(len(scan), limit):
        return scan
    intensity = scan.intensity
    with np.errstate(invalid="ignore"):
        possible = (intensity >= 0) & (intensity <= np.float32(limit))
    if possible.all():
        return scan
    clean = np.where(possible, intensity, np.float32(np.nan)).astype(np.float32, copy=False)
    return Scan(scan.xyz, clean, scan.grid, scan.extra, scan.grid_checked)


#: Values sampled (evenly spaced) for the integrality tests of :class:`IntensityEvidence`.
INTENSITY_SAMPLES = 4096


@dataclass(frozen=True)
class IntensityEvidence:
    """What a scan's intensity values say of their units, computed once per scan and shared
    by the routing's unit checks and every profile's scale detection (each pass over the
    values costs 0.3-0.6 ms per OS1-64 scan; it was made once per profile and again for the
    segmenter).

    Attributes:
        count: finite values. low, peak: their minimum and maximum (0 when none).
        integral: the evenly spaced sample of the finite values is all integers.
        nonzero_sample: (M,) float64, evenly spaced finite values > 0 (every
            ``max(1, m // 4096)``-th of the m such values: M < 8192).
    """

    count: int
    peak: float
    integral: bool
    low: float = 0.0
    nonzero_sample: npt.NDArray[np.float64] = field(
        default_factory=lambda: np.zeros(0, dtype=np.float64))

    def all_within(self, n: int, limit: float) -> bool:
        """Are all ``n`` values of these finite and within 0..``limit`` (float32)?"""
        return self.count == n and n > 0 and self.low >= 0 and \
            self.peak <= float(np.float32(limit))


def intensity_evidence(intensity: npt.NDArray[np.float32]) -> IntensityEvidence:
    """The :class:`IntensityEvidence` of (N,) float32 ``intensity`` (NaN = no value)."""
    fin = np.isfinite(intensity)
    v = intensity if fin.all() else intensity[fin]  # no copy in the common case
    if v.size == 0:
        return IntensityEvidence(0, 0.0, True)
    sample = v[:: max(1, v.size // INTENSITY_SAMPLES)]
    nonzero = v[v > 0]
    return IntensityEvidence(
        count=int(v.size), peak=float(v.max()), integral=bool(np.all(sample == np.round(sample))),
        low=float(v.min()),
        nonzero_sample=nonzero[:: max(1, nonzero.size // INTENSITY_SAMPLES)].astype(np.float64),
    )

