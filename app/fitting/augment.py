"""Training-data augmentation: a labelled scan as a sensor with coarser angular sampling sees it.

One labelled scan holds each object at one range only (the RELLIS-3D ``000001`` person stands
at 6.2-6.6 m), while every window feature of the fused model (:mod:`app.pipeline.features`)
depends on how many beams and columns fall on an object, i.e. on its range: at k times the
range a sensor puts k times fewer beams and columns on it. Keeping every k-th beam of a scan
and featurising it with ``target_cols / k`` cells gives each object the sampling it would
have at k times its range, *with its own points*: no holes, no invented returns, the same
metric heights and the same range-corrected intensity (``ln(1 + I R²)`` does not change with
the range). What is not simulated: the lower raw signal and its noise at the larger range,
and the shallower incidence on the ground.

The coarse copy is featurised exactly as a scan of that sampling would be served (its own
normals, stagger and windows) and its rows join the training sample like the scan's other
feature groupings. Organised scans keep every k-th row of the range image
(:func:`coarse_scan`), unorganised ones every k-th of the beams their projection uses
(:func:`coarse_beam_points`). The held-out parts of every validation are the scans as
recorded; the copies of those parts are scored only in their own protocol
(``coarser_sampling``, :mod:`app.fitting.fused_stream`).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter
from app.pipeline.features import FeatureParams, beam_rows
from app.pipeline.geometry import ring_ranks
from app.scan import Grid, Scan

Index = npt.NDArray[np.intp]


def _check(factor: int) -> None:
    if factor < 2:
        raise InvalidParameter(f"a coarse copy needs a factor of at least 2, got {factor}")


def coarse_points(scan: Scan, factor: int) -> Index | None:
    """(M,) indices, in the scan's flat order, of the points of every ``factor``-th beam of an
    organised scan (rows 0, k, 2k, ... of its range image; the sub-image keeps the grid's
    order), or None for an unorganised scan (no beams to keep)."""
    _check(factor)
    grid = scan.grid
    if grid is None or grid.rows < 2 * factor:
        return None
    image = grid.to_image(np.arange(grid.size, dtype=np.intp))[::factor]
    return Grid(image.shape[0], grid.cols, grid.order).to_flat(image)


def _take(scan: Scan, idx: Index, grid: Grid | None, **fields: np.ndarray) -> Scan:
    """The points ``idx`` of ``scan`` (every extra field with them; ``fields`` replace some)."""
    extra = {k: np.asarray(v)[idx] for k, v in scan.extra.items()}
    extra.update({k: v for k, v in fields.items() if k in extra})
    # Every k-th row of a checked range image is one too (its rows' elevations still fall).
    return Scan(scan.xyz[idx], scan.intensity[idx], grid, extra,
                scan.grid_checked and grid is not None)


def coarse_scan(scan: Scan, factor: int) -> tuple[Scan, Index] | None:
    """(the scan with every ``factor``-th beam, the indices of its points in ``scan``), or None
    when the scan is unorganised or has fewer than ``2 factor`` beams."""
    idx = coarse_points(scan, factor)
    if idx is None:
        return None
    assert scan.grid is not None
    grid = Grid(len(idx) // scan.grid.cols, scan.grid.cols, scan.grid.order)
    return _take(scan, idx, grid), idx


def coarse_beam_points(
    xyz: npt.NDArray[np.float32], valid: npt.NDArray[np.bool_],
    ring: npt.ArrayLike | None, factor: int,
) -> tuple[Index, npt.NDArray[np.int64]] | None:
    """The valid points of every ``factor``-th beam of an unorganised scan, in scan order, and
    their beam numbers in the copy ((M,) intp indices, (M,) int64 beams 0, 1, ...), or None
    with fewer than ``2 factor`` beams.

    The beams are the scan's rings when it has usable ones (``ring``: ids ranked by mean
    elevation, :func:`app.pipeline.geometry.ring_ranks`), else the peaks of its elevation
    histogram (:func:`app.pipeline.features.beam_rows`): the rows the features' projection
    uses.
    """
    _check(factor)
    idx = np.flatnonzero(valid)
    p = np.asarray(xyz[idx], dtype=np.float64)
    sin_el = np.clip(p[:, 2] / np.linalg.norm(p, axis=1), -1.0, 1.0)
    ranked = (ring_ranks(np.asarray(ring)[idx], sin_el.astype(np.float32))
              if ring is not None else None)
    if ranked is not None:
        rank, count = ranked
        beam = (count - 1 - rank).astype(np.int64)  # 0 = top beam, as a range image's rows
    else:
        rows, count = beam_rows(np.degrees(np.arcsin(sin_el)).astype(np.float32))
        beam = rows.astype(np.int64)
    if count < 2 * factor:
        return None
    keep = beam % factor == 0
    return idx[keep], beam[keep] // factor


def coarse_beam_scan(
    scan: Scan, valid: npt.NDArray[np.bool_], ring: npt.ArrayLike | None, factor: int,
) -> tuple[Scan, Index, npt.NDArray[np.int64]] | None:
    """(the unorganised scan with every ``factor``-th beam, the indices of its points in
    ``scan``, their beams in the copy) as :func:`coarse_beam_points` finds them (a ``ring``
    field of the scan's own is renumbered to the copy's beams), or None."""
    beams = coarse_beam_points(scan.xyz, valid, ring, factor)
    if beams is None:
        return None
    idx, beam = beams
    return _take(scan, idx, None, ring=beam), idx, beam


def coarse_params(params: FeatureParams, factor: int) -> FeatureParams:
    """The feature parameters of a coarse copy: ``factor`` times wider cells (the windows
    keep their cell counts, so they span what they would at ``factor`` times the range)."""
    return dataclasses.replace(params, target_cols=max(1, params.target_cols // factor))
