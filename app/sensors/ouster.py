"""Ouster sensors: layouts from the sensor's metadata JSON and scans from ouster-sdk frames.

Everything is read by ``ouster-sdk`` (1.0.x): ``SensorInfo`` parses and validates the metadata
(legacy and non-legacy formats), ``get_field_types`` says which channels the lidar UDP profile
carries, ``XYZLut`` turns a frame's RANGE into points.

Intensity channel (measured on ``../shared/data/ouster-sdk/recordings/``): the single- and
dual-return profiles (``RNG19_RFL8_SIG16_NIR16[_DUAL]``) and ``LEGACY`` carry SIGNAL, the photon
counts the shipped OS1-64 models were fitted on (RELLIS-3D), so SIGNAL is used when present.
The low-data-rate profile ``RNG15_RFL8_NIR8`` (the OS0-128 and OS1-128 pcaps, the 512x10 bag)
has no SIGNAL: REFLECTIVITY, the sensor's own calibrated 8-bit reflectivity, is used. Unlike
SIGNAL it is already range-compensated (roughly SIGNAL · R² / k), so a profile reading it
converts it back to signal-equivalent counts with ``Q(r) = k / r²``
(:data:`REFLECTIVITY_TO_SIGNAL_K`). k is a per-unit constant: on the five recordings that
carry both channels (returns beyond 6 m with reflectivity 1-100) the median of
``SIGNAL · R² / REFLECTIVITY`` is 138 (OS2-32, fw 2.0), 233 (OS0-32), 540 (OS2-128),
1123 (OS1-32 Gen 2) and 1520 (OS0-128, fw 3.0; beyond 3 m). The default is their median,
540: an unfitted guess within a factor 4 for these units, which the profile's report says;
``/calibrate/q`` with paired scans replaces it by a fitted Q(r).
"""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import InvalidParameter, first_error
from app.scan import Grid, Scan
from app.sensors.documents import check_nesting, check_strings, parse_guard
from app.sensors.layout import MAX_MODEL_CHARS, BeamLayout, check_elevations

#: Columns per frame an Ouster lidar mode can have.
OUSTER_COLUMNS = (512, 1024, 2048, 4096)
#: Beam counts of Ouster sensors (OS0/OS1/OS2 16/32/64/128, OSDome 128).
OUSTER_BEAMS = (16, 32, 64, 128)
#: Default k of ``signal ≈ k · reflectivity / R²`` (see the module docstring: median of 5 units).
REFLECTIVITY_TO_SIGNAL_K = 540.0


def _sdk() -> Any:
    """ouster-sdk's core module (imported on first use: it takes ~0.3 s)."""
    from ouster.sdk import core

    return core


def first_sentence(text: str) -> str:
    """The first line of an ouster-sdk error, without its "ERROR:" prefix."""
    for line in str(text).splitlines():
        line = line.strip().removeprefix("ERROR:").strip()
        if line and not line.lower().startswith("critical metadata issues exist"):
            return line.rstrip(".")
    return "unreadable"


def sensor_info(metadata: str | bytes | Mapping[str, Any]) -> Any:
    """An ouster-sdk ``SensorInfo`` from the metadata JSON (text, bytes or the parsed object).

    Raises:
        InvalidParameter: not JSON, or refused by ouster-sdk (one sentence naming why).
    """
    if isinstance(metadata, Mapping):
        with parse_guard("Ouster metadata"):
            text = json.dumps(metadata)
    elif isinstance(metadata, bytes):
        try:
            text = metadata.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidParameter("the Ouster metadata is not UTF-8 JSON text") from exc
    else:
        text = metadata
    check_nesting(text, "Ouster metadata")
    try:
        parsed = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InvalidParameter(
            f"the Ouster metadata is not valid JSON ({exc.msg} at line {exc.lineno}); send the "
            "sensor's metadata file as the sensor or ouster-sdk wrote it"
        ) from exc
    if not isinstance(parsed, dict):
        raise InvalidParameter("the Ouster metadata must be a JSON object")
    _check_prod_line(parsed)  # the specific sentence first
    check_strings(parsed, "Ouster metadata")
    _check_prod_line(parsed, characters=True)
    try:
        return _sdk().SensorInfo(text)
    except Exception as exc:  # ouster-sdk raises RuntimeError / ValueError with its findings
        raise InvalidParameter(
            f"ouster-sdk refuses the metadata: {first_sentence(str(exc))}"
        ) from exc


#: What Ouster product lines are made of ("OS-1-64", "OS-0-32-U1", "OS-1-16-A0").
_PROD_LINE = re.compile(r"[A-Za-z0-9 ._/+-]*")


def _check_prod_line(doc: dict[str, Any], *, characters: bool = False) -> None:
    """InvalidParameter when the metadata's ``prod_line`` (top level in legacy metadata, in
    ``sensor_info`` otherwise) is longer than a model name may be, or (``characters``) holds
    characters no product line has. Checked before ouster-sdk sees it: SensorInfo matches it
    natively and a long one overflows the stack (measured with ouster-sdk in this venv: 5,000
    characters parse, 30,000 end the process with SIGSEGV, in the worker that reads it)."""
    info = doc.get("sensor_info")
    for holder in (doc, info if isinstance(info, dict) else {}):
        line = holder.get("prod_line")
        if isinstance(line, str) and len(line) > MAX_MODEL_CHARS:
            raise InvalidParameter(
                f"the Ouster metadata's prod_line has {len(line)} characters; a product line "
                f"has at most {MAX_MODEL_CHARS} (e.g. OS-1-64)"
            )
        if characters and isinstance(line, str) and not _PROD_LINE.fullmatch(line):
            # It becomes the profile's model name, shown in answers and report pages: markup
            # (escaped there, but stored and echoed) is no product line (audit).
            raise InvalidParameter(
                f"the Ouster metadata's prod_line {line[:40]!a} is no product line (letters, "
                "digits, spaces and . _ / + - only, e.g. OS-1-64)"
            )


def channels(info: Any) -> list[str]:
    """Names of the channels the sensor's lidar UDP profile carries (ouster-sdk's fields)."""
    return [ft.name for ft in _sdk().get_field_types(info)]


def layout_from_info(info: Any) -> BeamLayout:
    """The :class:`BeamLayout` of a parsed ``SensorInfo``; InvalidParameter when the values
    are not a real sensor's. ouster-sdk accepts e.g. all-zero beam angles, beams at or beyond
    ±90° or 0.001° apart, pixel shifts of 1e9 columns, and a ``lidar_mode`` whose columns
    differ from the data format's ``columns_per_frame``: each is refused in one sentence.
    """
    fmt = info.format
    beams = int(fmt.pixels_per_column)
    cols = int(fmt.columns_per_frame)
    # ouster-sdk takes columns_per_frame from the data format and the mode from lidar_mode
    # (legacy top level or config_params) without comparing them; it fills a missing
    # columns_per_frame from the mode, and an unknown mode is None: nothing to compare then.
    mode = info.config.lidar_mode
    mode_cols = int(mode.columns) if mode is not None else None
    alt = np.asarray(info.beam_altitude_angles, dtype=np.float64)
    azi = np.asarray(info.beam_azimuth_angles, dtype=np.float64)
    shift = [int(s) for s in np.asarray(fmt.pixel_shift_by_row)]
    if beams not in OUSTER_BEAMS:
        raise InvalidParameter(f"the Ouster metadata has {beams} pixels per column; an Ouster "
                               f"has one of {list(OUSTER_BEAMS)}")
    if cols not in OUSTER_COLUMNS:
        raise InvalidParameter(f"the Ouster metadata has {cols} columns per frame; a lidar "
                               f"mode has one of {list(OUSTER_COLUMNS)}")
    if mode_cols is not None and mode_cols != cols:
        raise InvalidParameter(f"the Ouster metadata's lidar_mode {mode} has {mode_cols} "
                               f"columns per frame but its data format gives {cols}")
    if alt.shape != (beams,) or azi.shape != (beams,):
        raise InvalidParameter(f"the Ouster metadata has {alt.size} beam altitude and "
                               f"{azi.size} azimuth angles for {beams} beams")
    if not (np.all(np.isfinite(alt)) and np.all(np.diff(alt) < 0)):
        raise InvalidParameter("the Ouster metadata's beam altitude angles are not a real "
                               "calibration (they must decrease strictly from the top beam)")
    check_elevations(alt, "the Ouster metadata is not a real calibration")
    if len(shift) != beams:
        raise InvalidParameter("the Ouster metadata's pixel_shift_by_row does not have one "
                               "entry per beam")
    # A row's shift staggers it by less than a frame (real: at most 64 of 1024 columns, 31 of
    # 512); a shift of a whole frame or more is no stagger (±W is the same as 0).
    worst = max(shift, key=abs)
    if abs(worst) >= cols:
        raise InvalidParameter(f"the Ouster metadata's pixel_shift_by_row has {worst}; a row's "
                               f"shift must be within ±{cols - 1} for {cols} columns per frame")
    chans = channels(info)
    channel = "SIGNAL" if "SIGNAL" in chans else "REFLECTIVITY"
    if channel not in chans:
        raise InvalidParameter(f"the lidar UDP profile {fmt.udp_profile_lidar} carries neither "
                               "SIGNAL nor REFLECTIVITY")
    try:
        return BeamLayout(
            family="ouster",
            model=str(info.prod_line) or "Ouster",
            beams=beams,
            elevations_deg=tuple(float(a) for a in alt),
            azimuth_offsets_deg=tuple(float(a) for a in azi),
            columns=cols,
            pixel_shift_by_row=tuple(shift),
            lidar_mode=str(info.config.lidar_mode),
            udp_profile=str(fmt.udp_profile_lidar),
            intensity_channel=channel,
            serial=str(info.sn),
            source=f"Ouster metadata (firmware {info.fw_rev}) read by ouster-sdk",
        )
    except ValueError as exc:  # pydantic's ValidationError: its first error is the sentence
        raise InvalidParameter(
            f"the Ouster metadata is not a real calibration: {first_error(exc)}"
        ) from exc


def layout_from_metadata(metadata: str | bytes | Mapping[str, Any]) -> BeamLayout:
    """:func:`layout_from_info` of :func:`sensor_info` (InvalidParameter for bad metadata)."""
    return layout_from_info(sensor_info(metadata))


class FrameConverter:
    """ouster-sdk ``LidarFrame`` -> :class:`Scan` for one sensor (the XYZ table built once).

    Coordinates: metres in Ouster's lidar frame (the sensor frame less its fixed
    ``lidar_to_sensor_transform``). The scan is the frame as the sensor sends it (staggered),
    flattened row-major: point
    ``row * W + col`` is pixel [row, col] of ``XYZLut(info)(frame)``, so labels come back in
    exactly the layout the SPEC asks for. Grid ``(H, W, "beam-major")``; pixels without a return
    (RANGE 0) are at the origin. Dual-return frames: the first (strongest) return.
    """

    def __init__(self, info: Any, channel: str | None = None) -> None:
        self.info = info
        self.layout = layout_from_info(info)
        self.channel = channel or self.layout.intensity_channel
        # Points in the lidar frame (ouster-sdk's sensor frame less lidar_to_sensor_transform,
        # a fixed 36-38 mm lift on OS sensors): from the sensor frame, an OS2-128 row's
        # elevations spread over 0.6 of the 0.17° beam gap (the range image does not look like
        # one, measured on the OS2-128 pcap); from the lidar frame 0.3 of it.
        lidar_info = copy.copy(info)
        lidar_info.lidar_to_sensor_transform = np.eye(4)
        self._lut = _sdk().XYZLut(lidar_info)
        self.h = int(info.format.pixels_per_column)
        self.w = int(info.format.columns_per_frame)

    def __call__(self, frame: Any) -> Scan:
        """(H*W, 3) float32 metres, (H*W,) float32 intensity in the channel's own units."""
        xyz = np.asarray(self._lut(frame), dtype=np.float32).reshape(-1, 3)
        try:
            inten = frame.field(self.channel)
        except Exception as exc:
            raise InvalidParameter(
                f"the recording's frames have no {self.channel} channel (they carry "
                f"{', '.join(frame.fields)})"
            ) from exc
        intensity: npt.NDArray[np.float32] = np.asarray(inten, dtype=np.float32).reshape(-1)
        return Scan(np.ascontiguousarray(xyz), intensity, Grid(self.h, self.w, "beam-major"))
