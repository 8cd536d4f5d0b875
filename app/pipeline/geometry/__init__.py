"""Per-scan geometry: ranges, beam vectors, surface normals and the angle of incidence.

Vectorised numpy and compiled per-cell loops (:mod:`app.pipeline.kernels`) on float32, plus
open3d's KD-tree for clouds without beams.
Normals are always oriented towards the sensor (``n · l <= 0`` with ``l = p / R`` the unit beam
vector), so ``cos α = |n · l| = -n · l``.

Normal estimators (:func:`estimate_normals` picks one):

* organised scans (a range image, ``Scan.grid`` set): neighbours in the image, no search;
* unorganised scans of a spinning multi-beam sensor (Velodyne): the points are projected into
  their range image (beams from the elevation histogram, a ``ring`` field or rings recovered
  from a laser-major point order, one column per firing, see :func:`ring_projection`) and
  the organised estimator runs on it: 5-6x less CPU than the KD-tree, flat concrete 1.6°
  from level instead of 5.9° (see :func:`estimate_normals`);
* anything else (no beams to be found): open3d ``estimate_normals``, hybrid radius/k search.

The package, one module per concept:

* :mod:`~app.pipeline.geometry.points`: ranges, beam vectors, :func:`prepare_points`,
  :func:`take_rows`, ``cos α``, the geometric α and :func:`quaternion_to_rotation`;
* :mod:`~app.pipeline.geometry.stagger`: destagger shifts of Ouster range images
  (:func:`stagger_shifts`, :func:`grid_shifts`);
* :mod:`~app.pipeline.geometry.organised`: range-image normals (:func:`organised_normals`;
  the estimators compared, with their measured errors and timings);
* :mod:`~app.pipeline.geometry.rings`: the range image of an unorganised spinning scan
  (:func:`ring_projection`, :func:`ring_ranks`, :func:`projected_normals`);
* :mod:`~app.pipeline.geometry.unorganised`: open3d KD-tree normals on merged sites
  (:func:`unorganised_normals`, :func:`normal_sites`);
* :mod:`~app.pipeline.geometry.estimate`: :func:`estimate_normals` (which of the above a
  scan gets) and :func:`grid_is_plausible`.

Every public name is re-exported here, so ``from app.pipeline.geometry import X`` keeps
working.
"""

from app.pipeline.geometry.estimate import (
    columns_sweep_one_turn,
    estimate_normals,
    grid_is_plausible,
)
from app.pipeline.geometry.organised import (
    DEFAULT_METHOD,
    PCA_WINDOW,
    OrganisedMethod,
    organised_normals,
)
from app.pipeline.geometry.points import (
    F32,
    Bool,
    Index,
    PreparedPoints,
    beam_directions,
    cos_incidence,
    geometric_alpha,
    prepare_points,
    quaternion_to_rotation,
    ranges,
    take_rows,
)
from app.pipeline.geometry.rings import (
    ORDER_MAX_SHARED_FRACTION,
    RingProjection,
    projected_normals,
    ring_projection,
    ring_ranks,
)
from app.pipeline.geometry.stagger import grid_shifts, stagger_shifts
from app.pipeline.geometry.unorganised import (
    MAX_NORMAL_SITES,
    SITE_CELL_M,
    normal_sites,
    unorganised_normals,
)

__all__ = [
    "DEFAULT_METHOD",
    "F32",
    "MAX_NORMAL_SITES",
    "ORDER_MAX_SHARED_FRACTION",
    "PCA_WINDOW",
    "SITE_CELL_M",
    "Bool",
    "Index",
    "OrganisedMethod",
    "PreparedPoints",
    "RingProjection",
    "beam_directions",
    "columns_sweep_one_turn",
    "cos_incidence",
    "estimate_normals",
    "geometric_alpha",
    "grid_is_plausible",
    "grid_shifts",
    "normal_sites",
    "organised_normals",
    "prepare_points",
    "projected_normals",
    "quaternion_to_rotation",
    "ranges",
    "ring_projection",
    "ring_ranks",
    "stagger_shifts",
    "take_rows",
    "unorganised_normals",
]
