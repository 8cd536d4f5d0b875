"""Beam layouts of the shipped profiles, for store versions written before profiles carried one.

A profile version's own ``layout`` (``profile.json``) wins; these are the fallback by profile
name. Numbers and where they come from:

* ``ouster-os1-64``: per-row median elevation of the RELLIS-3D OS1-64 scan ``os1/000001.bin``
  (64 x 2048, returns beyond 0.5 m), top row first; the ouster-sdk OS1-64 frame (another unit,
  firmware 2.0) is within median 0.17° of these rows.
* ``velodyne-vlp32c``: ``vert_correction`` of the ROS driver's ``VeloView-VLP-32C.yaml``.
* ``velodyne-hdl64e``: measured on SemanticKITTI ``seq00/00000{0,1,2}.bin``: the point order was
  cut into rings at every jump of more than 180° in azimuth, median elevation of each ring's
  returns beyond 4 m, median over the three frames; the bottom ring, with too few returns that
  far, is put 0.5° below the next. That cut is half a turn off: KITTI's lasers change where the
  azimuth crosses the forward direction, not at the ±180° wrap
  (:func:`app.sensors.velodyne.rings_from_order` cuts there), so each "ring" here mixes halves
  of two neighbouring lasers and the elevations run about 0.27° below the true per-laser
  medians (true: 2.59, 2.20, 1.96, 1.51, ... -23.75 top to bottom). Routing's tolerances absorb
  the offset (SemanticKITTI matches this layout: 97 % of beams seen, none outside its span);
  refit it from the recovered rings when the routing figures are next re-measured.
"""

from __future__ import annotations

from app.sensors.layout import BeamLayout

_OS1_64_RELLIS = (
    17.02, 16.4, 15.84, 15.28, 14.82, 14.23, 13.66, 13.12, 12.67, 12.1, 11.54, 11.0, 10.55, 9.98,
    9.43, 8.88, 8.45, 7.89, 7.34, 6.79, 6.36, 5.79, 5.25, 4.7, 4.26, 3.71, 3.16, 2.61, 2.17, 1.62,
    1.07, 0.52, 0.08, -0.47, -1.02, -1.57, -2.02, -2.56, -3.11, -3.66, -4.11, -4.66, -5.2, -5.76,
    -6.21, -6.76, -7.31, -7.86, -8.31, -8.85, -9.4, -9.98, -10.42, -10.96, -11.52, -12.09,
    -12.55, -13.1, -13.66, -14.24, -14.71, -15.27, -15.84, -16.44,
)
_VLP_32C = (
    15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667,
    -1.0, -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333,
    -6.148, -7.254, -8.843, -11.31, -15.639, -25.0,
)
_HDL_64E_KITTI = (
    2.41, 2.08, 1.73, 1.38, 1.03, 0.69, 0.38, 0.01, -0.38, -0.71, -1.03, -1.42, -1.77, -2.09,
    -2.44, -2.77, -3.13, -3.44, -3.77, -4.11, -4.43, -4.74, -5.05, -5.4, -5.75, -6.07, -6.36,
    -6.7, -7.07, -7.33, -7.66, -8.16, -8.73, -9.21, -9.65, -10.08, -10.61, -11.17, -11.61,
    -12.05, -12.48, -12.97, -13.47, -14.02, -14.52, -14.98, -15.42, -15.93, -16.53, -17.07,
    -17.6, -18.13, -18.54, -18.96, -19.48, -20.01, -20.51, -21.07, -21.52, -21.92, -22.47,
    -23.03, -23.54, -24.04,
)

KNOWN_LAYOUTS: dict[str, BeamLayout] = {
    "ouster-os1-64": BeamLayout(
        family="ouster", model="OS1-64", beams=64, elevations_deg=_OS1_64_RELLIS,
        intensity_channel="SIGNAL",
        source="measured on RELLIS-3D os1/000001.bin (per-row median elevation)",
    ),
    "velodyne-vlp32c": BeamLayout(
        family="velodyne", model="Velodyne VLP-32C", beams=32, elevations_deg=_VLP_32C,
        intensity_channel="INTENSITY",
        source="ROS velodyne driver VeloView-VLP-32C.yaml",
    ),
    "velodyne-hdl64e": BeamLayout(
        family="velodyne", model="Velodyne HDL-64E", beams=64, elevations_deg=_HDL_64E_KITTI,
        intensity_channel="REMISSION",
        source="measured on SemanticKITTI seq00 frames 0-2 (rings from the point order)",
    ),
}


def layout_of(name: str, layout: BeamLayout | None) -> BeamLayout | None:
    """A profile's own layout, else the shipped one of that name, else None."""
    return layout if layout is not None else KNOWN_LAYOUTS.get(name)
