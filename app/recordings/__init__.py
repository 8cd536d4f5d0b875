"""Recordings as robotics teams keep them: Ouster pcap + metadata, OSF, ROS 1/2 bags.

:func:`open_recording` picks the reader from the path; every reader yields
:class:`RecordedScan` in recording order:

* :mod:`.pcap` — Ouster ``.pcap`` with its metadata JSON (``--meta``), read by ouster-sdk;
* :mod:`.osf` — Ouster ``.osf`` (metadata inside), read by ouster-sdk;
* :mod:`.bag` — ROS 1 ``.bag``, ROS 2 folder or ``.mcap``: raw ``ouster_ros`` packets decoded by
  ouster-sdk (metadata from the bag's ``.../metadata`` topic), or ``sensor_msgs/PointCloud2``
  read with ``rosbags``; also :func:`.bag.write_pointcloud_bag`.

Ouster scans are the frames as the sensor sends them (staggered), flattened row-major in the
[beam, column] layout of ouster-sdk's ``XYZLut(info)(frame)``, with ``Grid(H, W, "beam-major")``.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from app.errors import BadInput, UnsupportedMediaType
from app.scan import Scan
from app.sensors.layout import BeamLayout

#: File suffixes read as recordings (a ROS 2 bag may also be a folder with metadata.yaml).
RECORDING_SUFFIXES = (".pcap", ".osf", ".bag", ".mcap", ".db3")


@dataclass
class RecordedScan:
    """One scan of a recording.

    index: 0-based position in the recording. scan: points (Ouster: H*W pixels, staggered,
    row-major). shape: (H, W) of an Ouster frame or an organised PointCloud2, else None.
    stamp_ns: the scan's time (nanoseconds) when the recording has one, else None.
    fields: extra per-point fields to carry into a written bag (e.g. ``ring``).
    """

    index: int
    scan: Scan
    shape: tuple[int, int] | None = None
    stamp_ns: int | None = None
    frame_id: str = "lidar"
    fields: dict[str, Any] = field(default_factory=dict)


class Recording(Protocol):
    """A readable recording (see the submodules)."""

    kind: str
    #: The sensor's layout from the recording's metadata (None: none, e.g. PointCloud2).
    layout: BeamLayout | None
    #: The sensor's metadata JSON text (Ouster), to register a profile from it.
    metadata_json: str | None
    topic: str | None

    def __iter__(self) -> Iterator[RecordedScan]: ...

    def length_hint(self) -> int | None: ...


def is_recording(path: Path) -> bool:
    """Whether ``path`` is read as a recording (by suffix, or a ROS 2 bag folder)."""
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in RECORDING_SUFFIXES


def open_recording(path: str | Path, *, meta: str | Path | None = None,
                   topic: str | None = None) -> Recording:
    """The reader for ``path`` (BadInput when it is missing or unreadable)."""
    p = Path(path)
    if not p.exists():
        raise BadInput(f"no such recording: {p}")
    suffix = p.suffix.lower()
    if suffix == ".pcap":
        from app.recordings.pcap import PcapRecording

        return PcapRecording(p, meta)
    if suffix == ".osf":
        from app.recordings.osf import OsfRecording

        return OsfRecording(p)
    if suffix in (".bag", ".mcap", ".db3") or p.is_dir():
        from app.recordings.bag import open_bag

        return open_bag(p, topic=topic, meta=meta)
    raise UnsupportedMediaType(f"{p.name} is not a recording ({', '.join(RECORDING_SUFFIXES)} "
                               "or a ROS 2 bag folder)")
