"""Destaggering range images: the per-beam column shift, measured from each scan's data.

Staggered Ouster data (RELLIS-3D ``.bin``, ouster-sdk frames) is destaggered before its
normals are taken (:func:`stagger_shifts`, measured from the data), otherwise vertical image
neighbours are up to 2.5° apart in azimuth. Measuring costs 0.77 ms on the 131,072-point
RELLIS scan, and is done for every scan (:func:`grid_shifts`): shifts cached from one scan
and re-checked on the next (0.2-0.3 ms) let one client's scan change the labels of every
later client's (an audit's crafted scan stored shifts one column off on 19 beams, which every
clean scan then passed the re-check with: 2,010 labels of the RELLIS scan changed).
"""

from __future__ import annotations

import functools

import numpy as np
import numpy.typing as npt

from app.pipeline.geometry.points import F32, Bool
from app.scan import Grid

#: Columns sampled per row when estimating the stagger or checking a grid.
_SAMPLE_COLS = 64


def _row_medians(values: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median of ``values[r, mask[r]]`` for every row r of (H, M) arrays, vectorised.

    Returns (H,) float64 medians (NaN for empty rows) and (H,) int64 counts.
    """
    counts = mask.sum(axis=1)
    srt = np.sort(np.where(mask, values, np.inf), axis=1)
    lo = np.clip((counts - 1) // 2, 0, None)
    hi = np.clip(counts // 2, 0, None)
    lo = np.minimum(lo, values.shape[1] - 1)
    hi = np.minimum(hi, values.shape[1] - 1)
    med = 0.5 * (
        np.take_along_axis(srt, lo[:, None], axis=1)[:, 0]
        + np.take_along_axis(srt, hi[:, None], axis=1)[:, 0]
    )
    return np.where(counts > 0, med, np.nan), counts


def stagger_shifts(xyz_img: F32, valid: Bool) -> npt.NDArray[np.int64]:
    """Per-beam column shift that destaggers a range image.

    Ouster frames that are not destaggered (the RELLIS-3D OS1-64 ``.bin``, the ouster-sdk
    frames) fire each beam at its own azimuth offset: in one column, adjacent beams are up to
    ~2.5° (14 columns at 2048) apart, so "vertical" image neighbours are not vertical
    neighbours on the surface. ``D[r, c] = X[r, (c + shift[r]) % W]`` puts points of equal
    azimuth into one column.

    Measured on a few thousand sampled points: beam r at column c has azimuth
    ``θ0 + off_r ± 2π c / W``. The sweep direction (±) is the one under which the
    de-rotated sample directions ``exp(i (az ∓ 2π c / W))`` add up coherently, ``θ0`` is the
    angle of that sum, ``off_r`` the row median of the remainder, and
    ``shift_r = round(∓ off_r W / 2π)`` relative to the median beam.

    Args:
        xyz_img: (H, W, 3) float32 metres. valid: (H, W) bool.
    Returns:
        (H,) int64 columns; zeros for rows without data, or all zeros when the image shows no
        coherent azimuth sweep (not a range image).
    """
    h, w = valid.shape
    shifts = np.zeros(h, dtype=np.int64)
    if w < 8:
        return shifts
    stride = max(1, w // _SAMPLE_COLS)
    z = _unit_xy(xyz_img[:, ::stride], valid[:, ::stride])
    n_valid = int(np.count_nonzero(z))
    if n_valid < 16:
        return shifts
    rot = _sweep(w, stride)  # exp(-i 2π c / W) for the sampled columns
    # The sweep direction is the one under which the de-rotated directions add up.
    s_dec, s_inc = (z * np.conj(rot)).sum(), (z * rot).sum()
    sign, total = (-1.0, s_dec) if abs(s_dec) >= abs(s_inc) else (1.0, s_inc)
    if abs(total) < 0.5 * n_valid:
        return shifts
    derot = (rot if sign > 0 else np.conj(rot)) * (abs(total) / total)
    off, counts = _row_medians(np.angle(z * derot), z != 0)
    # Rows with few samples (mostly sky) are measured again on 8x more of their columns.
    sparse = np.flatnonzero(counts < 8)
    if sparse.size and stride > 1:
        fine = max(1, stride // 8)
        zf = _unit_xy(xyz_img[sparse, ::fine], valid[sparse, ::fine])
        rf = _sweep(w, fine)
        dense = (rf if sign > 0 else np.conj(rf)) * (abs(total) / total)
        off[sparse], counts[sparse] = _row_medians(np.angle(zf * dense), zf != 0)
    rows = counts >= 3
    if not rows.any():
        return shifts
    sh = np.round(-sign * off[rows] * w / (2.0 * np.pi)).astype(np.int64)
    shifts[rows] = sh - int(np.sort(sh)[sh.size // 2])
    # A shift beyond a quarter turn is no stagger: the image is not what it claims to be.
    if np.abs(shifts).max() > w // 4:
        return np.zeros(h, dtype=np.int64)
    return shifts


def grid_shifts(grid: Grid, xyz: F32, valid: Bool) -> npt.NDArray[np.int64]:
    """(H,) int64 destagger shifts of one organised scan (``xyz`` (N, 3) f32 m, ``valid``
    (N,) bool in ``grid``'s point order), measured from that scan alone."""
    return stagger_shifts(grid.to_image(xyz), grid.to_image(valid))


@functools.lru_cache(maxsize=16)
def _sweep(w: int, stride: int) -> npt.NDArray[np.complex128]:
    """exp(-i 2π c / w) for columns c = 0, stride, 2 stride, ... (read-only, cached)."""
    out = np.exp(-2j * np.pi * np.arange(0, w, stride) / w)
    out.setflags(write=False)
    return out


def _unit_xy(xyz: np.ndarray, valid: np.ndarray) -> npt.NDArray[np.complex128]:
    """Horizontal unit directions x + iy (rows, cols) of an image block; 0 where invalid
    (invalid points' coordinates may be anything, NaN and inf included)."""
    with np.errstate(invalid="ignore", over="ignore"):
        z = xyz[..., 0] + 1j * xyz[..., 1].astype(np.float64)
        mag = np.abs(z)
        use = valid & (mag > 0) & np.isfinite(mag)
        return np.where(use, z / np.where(use, mag, 1.0), 0.0)

