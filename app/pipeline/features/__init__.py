"""Per-point features of the fused classifier: calibrated intensity fused with local geometry.

Computed once per scan from the scan's points and its
:class:`~app.pipeline.segmenter.ScanFeatures` (the physics the paper path computes anyway:
intensity in reference-sensor counts, range, normals, beam vectors) and shared by the fused
model and the smoothing that follows it (:mod:`app.pipeline.fused`).

The package, by concept:

* :mod:`~app.pipeline.features.catalogue`: what each feature is (:data:`FEATURE_NAMES` and
  their definitions), the default sets and :class:`FeatureParams`;
* :mod:`~app.pipeline.features.neighbourhoods`: the depth-gated windows of organised,
  projected and k-nearest-neighbour scans (shared with the smoothing);
* :mod:`~app.pipeline.features.compute`: :func:`compute_features`, the feature matrix of a
  scan.
"""

from app.pipeline.features.catalogue import (
    DEFAULT_FEATURES,
    FEATURE_NAMES,
    GROUND_FEATURES,
    POSITION_FEATURES,
    SHAPE_FEATURES,
    TRANSFERABLE_FEATURES,
    FeatureParams,
    check_feature_names,
)
from app.pipeline.features.compute import Physics, PointFeatures, compute_features
from app.pipeline.features.neighbourhoods import (
    PROJECTION_PHASES,
    ImageNeighbourhood,
    Neighbourhood,
    PointNeighbourhood,
    ProjectedNeighbourhood,
    beam_rows,
    column_stride,
    make_neighbourhood,
    phases,
)

__all__ = [
    "DEFAULT_FEATURES", "FEATURE_NAMES", "GROUND_FEATURES", "POSITION_FEATURES",
    "PROJECTION_PHASES", "SHAPE_FEATURES", "TRANSFERABLE_FEATURES", "FeatureParams",
    "ImageNeighbourhood", "Neighbourhood", "Physics", "PointFeatures", "PointNeighbourhood",
    "ProjectedNeighbourhood", "beam_rows", "check_feature_names", "column_stride",
    "compute_features", "make_neighbourhood", "phases",
]
