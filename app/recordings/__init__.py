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
from typing import Any, Protocol, TypeVar

from app.errors import BadInput, UnsupportedMediaType
from app.scan import Scan
from app.sensors.layout import BeamLayout
from app.sensors.ouster import first_sentence

T = TypeVar("T")

#: File suffixes read as recordings (a ROS 2 bag may also be a folder with metadata.yaml).
RECORDING_SUFFIXES = (".pcap", ".osf", ".bag", ".mcap", ".db3")


@dataclass
class RecordedScan:
    """One scan of a recording.

    index: 0-based position in the recording. scan: points (Ouster: H*W pixels, staggered,
    row-major). shape: (H, W) of an Ouster frame or an organised PointCloud2, else None.
    stamp_ns: the scan's time (nanoseconds) when the recording has one, else None.
    fields: extra per-point fields to carry into a written bag (e.g. ``ring``).
    columns: (columns that arrived, columns of a whole frame) of an Ouster frame, else None.
    A recording cut mid-rotation (its first or last frame, a truncated pcap) has frames with
    columns missing; their pixels hold no return and are labelled 0.
    """

    index: int
    scan: Scan
    shape: tuple[int, int] | None = None
    stamp_ns: int | None = None
    frame_id: str = "lidar"
    fields: dict[str, Any] = field(default_factory=dict)
    columns: tuple[int, int] | None = None

    @property
    def complete(self) -> bool:
        """Whether every column of the frame arrived (always True without column data)."""
        return self.columns is None or self.columns[0] == self.columns[1]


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


def reader_error(library: str, name: str, exc: BaseException,
                 scans: int | None = None) -> BadInput:
    """A reader library's failure on the file ``name`` as one sentence.

    Used both when the file is opened (``scans`` None) and when it fails mid-way, after
    ``scans`` scans were read: a damaged file often has an intact index and fails only at
    the first damaged chunk, so the count tells the user how much of it is still good.
    ``library`` names the reader; ouster-sdk reads bags through rosbags, so a rosbags
    exception is credited to rosbags, the library whose message the user sees.
    """
    inner = exc.get_sub_exception() if hasattr(exc, "get_sub_exception") else exc
    if type(inner).__module__.split(".")[0] == "rosbags":
        library = "rosbags"
    if scans is None:
        where = name
    elif scans == 0:
        where = f"{name} before its first scan"
    elif scans == 1:
        where = f"{name} past its first scan"
    else:
        where = f"{name} past its first {scans} scans"
    return BadInput(f"{library} cannot read {where}: {first_sentence(str(inner))}")


def next_read(items: Iterator[T], library: str, name: str, scans: int) -> T | None:
    """The next item a reader library yields (None at its end), its failure as BadInput.

    Only the library's own step is guarded, so a bug in lidarseg's handling of an item still
    surfaces as an internal error instead of being blamed on the file.
    """
    try:
        return next(items, None)
    except Exception as exc:  # rosbags' ReaderError, ouster-sdk's RuntimeError/ValueError...
        raise reader_error(library, name, exc, scans) from exc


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
