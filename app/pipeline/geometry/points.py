"""Per-point geometry before any neighbourhood: ranges, beam vectors, angle of incidence, and
the rotation of a quaternion (sensor poses: a PCD VIEWPOINT, a transform between sensors).

Vectorised numpy and the compiled per-point pass of :mod:`app.pipeline.kernels.points`, on
float32. ``l = p / R`` is the unit beam vector; normals are oriented towards the sensor
(``n · l <= 0``, see :mod:`app.pipeline.geometry`), so ``cos α = |n · l| = -n · l``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from app.errors import BadInput
from app.pipeline.kernels import points as _points

F32 = npt.NDArray[np.float32]
Bool = npt.NDArray[np.bool_]
Index = npt.NDArray[np.intp]


# ---------------------------------------------------------------------------- small helpers
def _check_points(xyz: np.ndarray, name: str = "xyz") -> None:
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise BadInput(f"{name} must have shape (N, 3), got {xyz.shape}")


def _check_same_length(n: int, **arrays: np.ndarray) -> None:
    for name, arr in arrays.items():
        if arr.shape[:1] != (n,):
            raise BadInput(f"{name} must have one value per point ({n}), got shape {arr.shape}")


def ranges(xyz: F32) -> F32:
    """Euclidean range of each point, ``sqrt((x² + y²) + z²)`` in float32.

    Args:
        xyz: (N, 3) float32 metres, sensor frame (any strides: a column view of the decoded
            KITTI rows is read in place).
    Returns:
        (N,) float32 metres (0 for no-return points stored as the origin).
    """
    _check_points(xyz)
    x = np.asarray(xyz, dtype=np.float32)
    # Same sum order as einsum("ij,ij->i"), bit for bit, 3x faster on the strided rows of a
    # decoded body (measured 0.33 against 0.94-1.25 ms on the 131,072-point scan): 1-D
    # column passes, no (N, 3) temporary.
    out = np.multiply(x[:, 0], x[:, 0])
    tmp = np.multiply(x[:, 1], x[:, 1])
    out += tmp
    np.multiply(x[:, 2], x[:, 2], out=tmp)
    out += tmp
    return np.sqrt(out, out=out)


def beam_directions(xyz: F32, rng: F32) -> F32:
    """Unit beam vectors ``l = xyz / R``.

    Args:
        xyz: (N, 3) float32 metres. rng: (N,) float32 metres (see :func:`ranges`).
    Returns:
        (N, 3) float32 unit vectors; zeros where ``R == 0`` (or R is not finite).
    """
    _check_points(xyz)
    _check_same_length(xyz.shape[0], rng=rng)
    r = np.asarray(rng, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        usable = (r > 0) & np.isfinite(r)
    # Dividing by +inf where R is unusable gives the zeros directly (no masked divide into a
    # zeroed array), one 1-D pass per coordinate: 0.32 ms on the 131,072-point scan whether
    # ``xyz`` is contiguous or a strided view of the decoded rows, against 2.0 ms for the
    # masked (N, 3) divide and 2.6 ms for a broadcast divide of the strided view. The same
    # quotients bit for bit.
    den = np.where(usable, r, np.float32(np.inf))
    out = np.empty(xyz.shape, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        for k in range(3):
            np.divide(xyz[:, k], den, out=out[:, k])
    if not np.isfinite(out).all():
        out[~usable] = 0.0  # inf / inf and NaN / inf are NaN, not 0
    return out


@dataclass(frozen=True)
class PreparedPoints:
    """Per-point quantities of a scan before any neighbourhood (all (N,) unless noted).

    rng: float32 metres. intensity: float32 ``intensity * scale``, NaN where not finite.
    finite: bool, range and scaled intensity finite. valid: bool, finite, within the profile's
    range limits and intensity >= 0. beams: (N, 3) float32 unit beam vectors ``xyz / R``,
    zeros where not valid.
    """

    rng: F32
    intensity: F32
    finite: Bool
    valid: Bool
    beams: F32


def prepare_points(
    xyz: F32, intensity: F32, scale: float, min_range_m: float, max_range_m: float
) -> PreparedPoints:
    """Range, scaled intensity, validity and beam vector of every point in one compiled pass.

    The same bits as :func:`ranges`, ``intensity * float32(scale)`` (NaN where the point is not
    finite), the float32 range comparisons and :func:`beam_directions` of the zeroed invalid
    points (0.8 ms on the 131,072-point scan; it replaced separate numpy passes for these and
    a zeroed copy of the coordinates that alone cost 2.2 ms).

    Args:
        xyz: (N, 3) float32 metres, any strides. intensity: (N,) float32, any stride.
        scale: factor to the profile's intensity units. min_range_m, max_range_m: metres.
    Returns:
        :class:`PreparedPoints`.
    """
    _check_points(xyz)
    _check_same_length(xyz.shape[0], intensity=intensity)
    n = xyz.shape[0]
    out = PreparedPoints(
        rng=np.empty(n, dtype=np.float32),
        intensity=np.empty(n, dtype=np.float32),
        finite=np.empty(n, dtype=np.bool_),
        valid=np.empty(n, dtype=np.bool_),
        beams=np.empty((n, 3), dtype=np.float32),
    )
    _points.prepare_points(
        np.asarray(xyz, dtype=np.float32), np.asarray(intensity, dtype=np.float32),
        float(np.float32(scale)), min_range_m, max_range_m, out.rng, out.intensity,
        out.finite.view(np.uint8), out.valid.view(np.uint8), out.beams,
    )
    return out


def take_rows(values: np.ndarray, idx: npt.ArrayLike) -> np.ndarray:
    """``values[idx]`` for a C-contiguous (N, k) array, gathering whole rows at once.

    ``np.take`` on a view of each row as one opaque item moves one 12-byte row per index
    instead of k separate elements: measured 0.15 against 0.64 ms for 39,351 rows of a
    (131,072, 3) float32 array. Same values, fresh (M, k) array.

    Args:
        values: (N, k) array (any dtype). idx: (M,) integer indices.
    Returns:
        (M, k) array of the same dtype.
    """
    v = np.ascontiguousarray(values)
    if v.ndim != 2:
        raise BadInput(f"take_rows needs an (N, k) array, got shape {v.shape}")
    row = np.dtype((np.void, v.dtype.itemsize * v.shape[1]))
    rows = np.take(v.view(row).reshape(-1), np.asarray(idx, dtype=np.intp))
    return rows.view(v.dtype).reshape(-1, v.shape[1])


def cos_incidence(normals: F32, l: F32) -> F32:  # noqa: E741 (l is the paper's symbol)
    """``cos α = |n · l|`` clipped to [0, 1].

    Args:
        normals: (N, 3) unit normals (sign irrelevant). l: (N, 3) unit beam vectors.
    Returns:
        (N,) float32, 0 where either vector is zero.
    """
    _check_points(normals, "normals")
    _check_points(l, "l")
    _check_same_length(normals.shape[0], l=l)
    c = np.abs(np.einsum("ij,ij->i", normals, l, dtype=np.float32))
    return np.clip(c, 0.0, 1.0).astype(np.float32, copy=False)


def geometric_alpha(normals: F32, l: F32) -> F32:  # noqa: E741
    """Angle of incidence ``α = arccos(|n · l|)``.

    Args:
        normals: (N, 3) unit normals. l: (N, 3) unit beam vectors.
    Returns:
        (N,) float32 radians in [0, π/2] (π/2 where a vector is zero).
    """
    return np.arccos(cos_incidence(normals, l)).astype(np.float32, copy=False)


def quaternion_to_rotation(w: float, x: float, y: float, z: float) -> npt.NDArray[np.float64]:
    """(3, 3) f64 rotation matrix of the (normalised) quaternion ``w + xi + yj + zk``."""
    q = np.array([w, x, y, z], dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-12:
        raise BadInput("the rotation quaternion must be finite and non-zero")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
