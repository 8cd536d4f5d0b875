"""A new sensor profile's first version: the base profile's models, the new sensor's layout.

:func:`build_profile_files` takes the files of the base profile's active version and a
:class:`~app.sensors.layout.BeamLayout` (from Ouster metadata or a Velodyne calibration) and
returns the files of version 1 of the new profile:

* ``alpha.onnx``, ``modes.json``, ``fused.onnx``: copied from the base (inherited, not fitted);
* ``profile.json``: the base's parameters with the new sensor's layout and grids (Ouster: H x W
  in both orders), no ego box (the base's box is its own vehicle's), and
  ``reference_profile`` set so that ``/calibrate/q`` can refit the intensity conversion;
* ``q.json``: the intensity conversion onto the base's reference scale. With labelled paired
  scans (a scan of the reference sensor and one of the new sensor, of the same scene, labels
  as RELLIS-3D ids) Q(r) is fitted on them by
  :func:`app.fitting.profile_fit.fit_q` with a default :class:`~app.fitting.qr.QFitter`, as
  ``/calibrate/q`` would refit it; without them it is a documented default:

  - Ouster with SIGNAL: ``Q = 1`` (photon counts, the units the Ouster models were fitted
    in; gains differ between models and firmware, unmeasured here);
  - Ouster with REFLECTIVITY only (low-data-rate UDP profile): ``Q(r) = k / r²``,
    k = :data:`app.sensors.ouster.REFLECTIVITY_TO_SIGNAL_K` (the median of five units; the
    spread is a factor 4 either way, see :mod:`app.sensors.ouster`);
  - Velodyne: the base's own Q(r) when it has one (8-bit Velodyne intensity onto Ouster
    counts, fitted for the VLP-32C), else ``Q = 1``;
* ``report.json``: what was inherited, what was fitted (Q(r) from the pairs, or nothing) and
  what was not, and under ``intensity`` which conversion was used (``"source"``: ``"paired
  scans"`` with the fit report, or ``"default"``);
* ``sensor-metadata.json`` / ``velodyne-calibration.yaml``: the file the profile came from.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import numpy as np

from app.errors import InvalidParameter, LidarSegError
from app.pipeline.segmenter import (
    ALPHA_FILE,
    FUSED_FILE,
    MODES_FILE,
    PROFILE_FILE,
    Q_FILE,
    REPORT_FILE,
    Segmenter,
)
from app.profiles import GridSpec, QModel, SensorProfile
from app.scan import Scan
from app.sensors.known import layout_of
from app.sensors.layout import BeamLayout, SensorFamily
from app.sensors.ouster import REFLECTIVITY_TO_SIGNAL_K

METADATA_FILE = "sensor-metadata.json"
CALIBRATION_FILE = "velodyne-calibration.yaml"

#: One labelled pair: (reference scan, its (N,) labels, new sensor's scan, its (M,) labels),
#: labels as RELLIS-3D ids; the order of ``/calibrate/q``'s (ouster, velodyne) parts.
PairedScans = tuple[Scan, np.ndarray, Scan, np.ndarray]


def family_of(name: str, profile: SensorProfile) -> SensorFamily:
    """The sensor family of an existing profile (its layout, else its intensity units)."""
    layout = layout_of(name, profile.layout)
    if layout is not None:
        return layout.family
    return "velodyne" if profile.intensity_units.startswith("velodyne") else "ouster"


def _default_q(layout: BeamLayout, base: SensorProfile, base_files: dict[str, bytes]
               ) -> tuple[QModel, str]:
    """The default intensity conversion and one sentence on where it comes from."""
    domain = (float(base.min_range_m), float(base.max_range_m))
    if layout.family == "ouster":
        if layout.intensity_channel == "REFLECTIVITY":
            return (QModel(coefficients=[REFLECTIVITY_TO_SIGNAL_K], domain=domain,
                           range_power=2.0),
                    f"default Q(r) = {REFLECTIVITY_TO_SIGNAL_K:g} / r^2: REFLECTIVITY back to "
                    "signal-equivalent counts with the median k of five Ouster units (k varies "
                    "138-1520 between them); not fitted for this unit")
        return (QModel(coefficients=[1.0], domain=domain),
                "default Q = 1: SIGNAL photon counts taken as the reference sensor's counts; "
                "the gain of this unit against the reference is not fitted")
    if Q_FILE in base_files:
        q = QModel.model_validate_json(base_files[Q_FILE])
        return q, (f"Q(r) of the base profile {base.name} (fitted for that Velodyne model); "
                   "not fitted for this sensor")
    return (QModel(coefficients=[1.0], domain=domain),
            f"default Q = 1: intensity taken in the base profile {base.name}'s units; not "
            "fitted for this sensor")


def _fitted_q(reference: SensorProfile, profile: SensorProfile, pairs: Sequence[PairedScans]
              ) -> tuple[QModel, str, dict[str, Any]]:
    """Q(r) of ``profile`` onto ``reference``'s scale fitted on ``pairs``, one sentence on it,
    and the fitter's report. Raises InvalidParameter for pairs that give no fit (a label
    count that differs from its scan's points, no class both scans see in enough range bins).
    """
    # Imported here: the fitting stack (ONNX training among it) is only needed with pairs.
    from app.fitting.qr import QFitter
    from app.fitting.refit import fit_q
    from app.scan import mask_impossible_intensity

    # The same masking /calibrate/q applies: intensities no sensor reports never reach a fit.
    sets = [(mask_impossible_intensity(ref_scan, reference.max_raw_intensity), ref_labels,
             mask_impossible_intensity(scan, profile.max_raw_intensity), labels)
            for ref_scan, ref_labels, scan, labels in pairs]
    try:
        fitter = fit_q(reference, profile, sets, QFitter())
    except InvalidParameter as exc:
        raise InvalidParameter(f"the paired scans give no intensity conversion: {exc}") from exc
    note = (f"Q(r) fitted on {len(pairs)} labelled pair(s) of scans of this sensor and the "
            f"reference {reference.name} (I_reference = Q(r) * I_this, paper §3.1)")
    return fitter.q_, note, fitter.report_


def derived_profile(name: str, base_name: str, base_files: dict[str, bytes],
                    layout: BeamLayout) -> SensorProfile:
    """The profile of a new sensor ``name`` with ``layout``, inheriting ``base_name``'s
    settings (the base's files: filename -> bytes). Raises InvalidParameter when the base is
    of another sensor family."""
    base = SensorProfile.model_validate_json(base_files[PROFILE_FILE])
    base_family = family_of(base_name, base)
    if base_family != layout.family:
        raise InvalidParameter(
            f"profile {base_name!r} is a{'n' if base_family == 'ouster' else ''} "
            f"{base_family.capitalize()} profile; a {layout.family.capitalize()} sensor "
            f"inherits from a {layout.family.capitalize()} profile (e.g. "
            f"{'ouster-os1-64' if layout.family == 'ouster' else 'velodyne-vlp32c'})"
        )
    update: dict[str, Any] = {
        "name": name,
        "sensor_model": layout.model + (f" (serial {layout.serial})" if layout.serial else ""),
        "layout": layout,
        "ego_box": None,
        "reference_profile": base.reference_profile or base_name,
    }
    if layout.family == "ouster":
        assert layout.columns is not None
        update["grids"] = (GridSpec(rows=layout.beams, cols=layout.columns, order="beam-major"),
                           GridSpec(rows=layout.beams, cols=layout.columns,
                                    order="column-major"))
        if layout.intensity_channel == "REFLECTIVITY":
            update.update(intensity_units="ouster-reflectivity-8bit",
                          normalized_scales=(255.0,), max_raw_intensity=255.0)
        else:
            update.update(intensity_units="ouster-raw-counts", normalized_scales=(65535.0,),
                          max_raw_intensity=65535.0)
    else:
        update["grids"] = ()
    return SensorProfile.model_validate(base.model_dump() | update)


def build_profile_files(
    name: str,
    base_name: str,
    base_version: int,
    base_files: dict[str, bytes],
    layout: BeamLayout,
    *,
    source_file: tuple[str, bytes] | None = None,
    pairs: Sequence[PairedScans] = (),
    reference: SensorProfile | None = None,
) -> tuple[dict[str, bytes], dict[str, Any]]:
    """Files of version 1 of profile ``name`` and its report (see the module docstring).

    Args:
        name: the new profile's name. base_name, base_version, base_files: the base profile's
            active version (filename -> bytes, checksums verified by the store).
        layout: the new sensor's layout.
        source_file: (file name, bytes) of the metadata / calibration it came from.
        pairs: labelled paired scans (reference sensor first, see :data:`PairedScans`); when
            given, Q(r) is fitted on them instead of the default.
        reference: the profile of the reference scale (the base's ``reference_profile``, or
            the base itself); required with ``pairs``.
    Raises:
        InvalidParameter: the base is of another sensor family, the pairs give no fit, or the
            result does not load.
    """
    base = SensorProfile.model_validate_json(base_files[PROFILE_FILE])
    profile = derived_profile(name, base_name, base_files, layout)
    fit_report: dict[str, Any] | None = None
    if pairs:
        if reference is None or reference.name != profile.reference_profile:
            raise InvalidParameter(
                f"paired scans are fitted against the reference profile "
                f"{profile.reference_profile!r}; give its profile")
        q, q_note, fit_report = _fitted_q(reference, profile, pairs)
    else:
        q, q_note = _default_q(layout, base, base_files)
    files = {k: v for k, v in base_files.items()
             if k in (ALPHA_FILE, MODES_FILE, FUSED_FILE)}
    files[PROFILE_FILE] = profile.model_dump_json(indent=2).encode()
    files[Q_FILE] = q.model_dump_json(indent=2).encode()
    if source_file is not None:
        files[source_file[0]] = source_file[1]
    inherited = sorted(k for k in files if k in (ALPHA_FILE, MODES_FILE, FUSED_FILE))
    report: dict[str, Any] = {
        "profile": name,
        "kind": f"registered sensor: models inherited from {base_name} version {base_version}",
        "base_profile": base_name,
        "base_version": base_version,
        "sensor": layout.model_dump(mode="json"),
        "fitted": ["intensity conversion Q(r) (from the paired scans, see 'intensity')"]
        if fit_report is not None else [],
        "inherited": inherited,
        "not_fitted": [
            "alpha model (inherited: it maps normals and beam vectors to an angle, which "
            "does not depend on the sensor)",
            f"classifier ({profile.classifier}; inherited, fitted on {base_name}'s scans)",
            *([] if fit_report is not None else
              ["intensity conversion (default, see 'intensity')"]),
            "ego box (none: the base's box is its own vehicle's; pass ego_box per request)",
        ],
        "intensity": {"channel": layout.intensity_channel, "units": profile.intensity_units,
                      "reference_profile": profile.reference_profile,
                      "source": "paired scans" if fit_report is not None else "default",
                      "q": q.model_dump(mode="json"), "note": q_note,
                      **({"fit": fit_report, "pairs": len(pairs)}
                         if fit_report is not None else {})},
        "next_steps": (f"refit the intensity conversion with POST /calibrate/q?sensor={name} "
                       "(paired labelled scans of this sensor and the reference), and the "
                       f"classifier with POST /calibrate/modes or /calibrate/fused?sensor={name}"
                       " (labelled scans of this sensor)"),
    }
    files[REPORT_FILE] = json.dumps(report, indent=2, default=float).encode()
    try:
        Segmenter.from_files(files)
    except LidarSegError as exc:  # a base that loads must give a new profile that loads
        raise InvalidParameter(f"the new profile would not load: {exc}") from exc
    return files, report
