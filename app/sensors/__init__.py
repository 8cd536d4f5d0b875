"""Sensor families: what a sensor's own calibration says about its scans.

* :mod:`app.sensors.layout` — :class:`BeamLayout`, the beam structure a profile expects (beam
  count, per-beam elevations, columns, stagger, intensity channel), and the comparison of a
  layout with what a scan shows;
* :mod:`app.sensors.ouster` — layouts from an Ouster sensor's metadata JSON (read by
  ``ouster-sdk``'s ``SensorInfo``) and ouster-sdk ``LidarFrame`` -> :class:`app.scan.Scan`;
* :mod:`app.sensors.velodyne` — layouts from the ROS velodyne driver's calibration YAML or from
  a scan's ``ring`` field;
* :mod:`app.sensors.structure` — what a scan shows (grid, beams, elevations, intensity units);
* :mod:`app.sensors.known` — layouts of the shipped profiles (for store versions written
  before profiles carried one);
* :mod:`app.sensors.onboarding` — a new profile's files from a base profile and a layout.

Nothing heavy is imported here: ``ouster-sdk`` is imported only by the functions that read
Ouster metadata or frames.
"""
