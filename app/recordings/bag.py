"""ROS 1 and ROS 2 bags: raw Ouster packets (ouster-sdk) or ``sensor_msgs/PointCloud2``.

Read with ``rosbags`` (``AnyReader``: ROS 1 ``.bag``, ROS 2 folders, ``.mcap``). A bag with
``ouster_ros`` packet topics (``.../lidar_packets``) is decoded by ouster-sdk's own bag source,
with the metadata JSON from the bag's ``.../metadata`` topic (or ``--meta``); a PointCloud2
topic is read directly: its ``fields`` give a numpy record layout over ``data``
(x, y, z, and ``intensity`` — else ``signal`` or ``reflectivity`` — plus ``ring`` when present).

:func:`write_pointcloud_bag` writes labelled scans as PointCloud2 messages with fields
x, y, z, intensity (float32) and ``label`` (uint32, RELLIS-3D ids).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from app.errors import BadInput, InvalidParameter
from app.recordings import RecordedScan, next_read, reader_error
from app.recordings._ouster import OusterFrames, open_ouster_source
from app.scan import Grid, Scan
from app.sensors.layout import BeamLayout

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
PACKET_TYPES = ("ouster_ros/msg/PacketMsg", "ouster_sensor_msgs/msg/PacketMsg",
                "ouster_msgs/msg/PacketMsg")
#: PointField datatype -> numpy type (sensor_msgs/PointField constants 1..8).
_POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INTENSITY_FIELDS = ("intensity", "signal", "reflectivity")


def _reader(path: Path) -> Any:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_FOXY))
        reader.open()
    except Exception as exc:  # rosbags' ReaderError and friends
        raise reader_error("rosbags", path.name, exc) from exc
    return reader


def _topics(connections: list[Any]) -> str:
    return ", ".join(f"{c.topic} ({c.msgtype})" for c in connections) or "none"


def open_bag(path: Path, *, topic: str | None = None, meta: str | Path | None = None) -> Any:
    """The recording on ``topic`` of a bag (the only lidar topic when ``topic`` is None)."""
    reader = _reader(path)
    try:
        conns = list(reader.connections)
    finally:
        reader.close()
    packets = [c for c in conns if c.msgtype in PACKET_TYPES and "lidar_packets" in c.topic]
    clouds = [c for c in conns if c.msgtype == POINTCLOUD2]
    if topic is not None:
        chosen = [c for c in conns if c.topic == topic]
        if not chosen:
            raise InvalidParameter(f"{path.name} has no topic {topic}; its topics: "
                                   f"{_topics(conns)}")
        if chosen[0].msgtype == POINTCLOUD2:
            return PointCloud2Recording(path, topic)
        if chosen[0] in packets:
            return _packet_recording(path, packets.index(chosen[0]), topic, meta)
        raise InvalidParameter(f"topic {topic} carries {chosen[0].msgtype}; lidarseg reads "
                               "ouster_ros lidar packets or sensor_msgs/PointCloud2")
    lidar = [c.topic for c in packets] + [c.topic for c in clouds]
    if len(set(lidar)) != 1:
        raise InvalidParameter(
            f"{path.name} has {len(set(lidar))} lidar topics; name one with --topic "
            f"(topics: {_topics(conns)})")
    if packets:
        return _packet_recording(path, 0, packets[0].topic, meta)
    return PointCloud2Recording(path, clouds[0].topic)


def _packet_recording(path: Path, index: int, topic: str, meta: str | Path | None) -> OusterFrames:
    kwargs: dict[str, Any] = {"sensor_idx": index}
    if meta is not None:
        kwargs["meta"] = [str(meta)]
    rec = OusterFrames(open_ouster_source(str(path), f"the bag {path.name}", **kwargs), path.name)
    rec.kind = "bag"
    rec.topic = topic
    return rec


def cloud_dtype(fields: list[Any], point_step: int, big_endian: bool) -> np.dtype[Any]:
    """The numpy record type of one PointCloud2 point (fields with count 1 only)."""
    names, formats, offsets = [], [], []
    end = ">" if big_endian else "<"
    for f in fields:
        if f.datatype not in _POINTFIELD_DTYPES or f.count != 1 or f.name in names:
            continue
        names.append(f.name)
        formats.append(end + _POINTFIELD_DTYPES[f.datatype])
        offsets.append(f.offset)
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": point_step})


def cloud_to_scan(msg: Any) -> tuple[Scan, tuple[int, int] | None]:
    """A PointCloud2 message as a scan, one point per cloud point in message order.

    Returns the scan and (height, width) when the cloud is organised (height > 1).
    """
    n = int(msg.height) * int(msg.width)
    dt = cloud_dtype(list(msg.fields), int(msg.point_step), bool(msg.is_bigendian))
    missing = [k for k in ("x", "y", "z") if k not in (dt.names or ())]
    inten = next((k for k in INTENSITY_FIELDS if k in (dt.names or ())), None)
    if missing or inten is None:
        raise BadInput(f"the PointCloud2 has fields {list(dt.names or ())}; lidarseg needs x, y, "
                       f"z and one of {', '.join(INTENSITY_FIELDS)}")
    data = np.asarray(msg.data, dtype=np.uint8)
    if int(msg.row_step) * int(msg.height) > data.size or n * dt.itemsize > data.size:
        raise BadInput("the PointCloud2's data is shorter than height x row_step")
    rows = [np.frombuffer(data[r * int(msg.row_step):][: int(msg.width) * dt.itemsize].tobytes(),
                          dtype=dt) for r in range(int(msg.height))]
    rec = np.concatenate(rows) if rows else np.zeros(0, dtype=dt)
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    extra = {"ring": rec["ring"].astype(np.float32)} if "ring" in (dt.names or ()) else {}
    shape = (int(msg.height), int(msg.width)) if msg.height > 1 else None
    grid = Grid(shape[0], shape[1], "beam-major") if shape else None
    return Scan(xyz, rec[inten].astype(np.float32), grid, extra), shape


class PointCloud2Recording:
    """The PointCloud2 messages of one topic."""

    kind = "bag"
    layout: BeamLayout | None = None
    metadata_json: str | None = None

    def __init__(self, path: Path, topic: str) -> None:
        self.path = path
        self.topic: str | None = topic

    def length_hint(self) -> int | None:
        reader = _reader(self.path)
        try:
            return sum(c.msgcount for c in reader.connections if c.topic == self.topic)
        finally:
            reader.close()

    def __iter__(self) -> Iterator[RecordedScan]:
        reader = _reader(self.path)
        try:
            conns = [c for c in reader.connections if c.topic == self.topic]
            messages = reader.messages(connections=conns)
            i = 0
            # rosbags reads chunks lazily: a damaged one mid-bag fails here, not at open time.
            while (item := next_read(messages, "rosbags", self.path.name, i)) is not None:
                conn, stamp, raw = item
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:
                    raise BadInput(f"message {i} on {self.topic} cannot be decoded: {exc}") from exc
                scan, shape = cloud_to_scan(msg)
                fields = {"ring": scan.extra["ring"]} if "ring" in scan.extra else {}
                yield RecordedScan(i, scan, shape, int(stamp), str(msg.header.frame_id) or "lidar",
                                   fields)
                i += 1
        finally:
            reader.close()


class PointCloudBagWriter:
    """Writes labelled scans as PointCloud2 to a ROS 1 ``.bag`` (by suffix) or a ROS 2 folder.

    Fields: x, y, z, intensity (float32), label (uint32), and ``ring`` (uint16) when the scan
    has one. Organised scans keep their height x width.
    """

    def __init__(self, path: str | Path, topic: str = "/lidarseg/points") -> None:
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if self.path.exists():
            raise InvalidParameter(f"{self.path} exists; --write-bag needs a new path")
        self.ros1 = self.path.suffix.lower() == ".bag"
        self.typestore = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_FOXY)
        if self.ros1:
            from rosbags.rosbag1 import Writer as Writer1

            self._writer: Any = Writer1(self.path)
        else:
            from rosbags.rosbag2 import Writer as Writer2

            self._writer = Writer2(self.path)
        self._writer.open()
        self._conn = self._writer.add_connection(topic, POINTCLOUD2, typestore=self.typestore)

    def write(self, rec: RecordedScan, labels: npt.NDArray[np.uint32]) -> None:
        """One message for ``rec`` with its labels ((N,) uint32, scan order)."""
        ts = self.typestore.types
        n = len(rec.scan)
        ring = rec.scan.extra.get("ring")
        names = [("x", "<f4", 7), ("y", "<f4", 7), ("z", "<f4", 7), ("intensity", "<f4", 7),
                 ("label", "<u4", 6)] + ([("ring", "<u2", 4)] if ring is not None else [])
        dt = np.dtype([(a, b) for a, b, _ in names])
        arr = np.zeros(n, dtype=dt)
        arr["x"], arr["y"], arr["z"] = rec.scan.xyz.T
        arr["intensity"] = rec.scan.intensity
        arr["label"] = labels
        if ring is not None:
            arr["ring"] = np.asarray(ring).astype(np.uint16)
        offsets = {a: int(dt.fields[a][1]) for a, _, _ in names} if dt.fields else {}
        fields = [ts["sensor_msgs/msg/PointField"](name=a, offset=offsets[a], datatype=c,
                                                   count=1) for a, _, c in names]
        h, w = rec.shape if rec.shape is not None else (1, n)
        stamp = rec.stamp_ns if rec.stamp_ns is not None else rec.index * 100_000_000
        header_kwargs: dict[str, Any] = {
            "stamp": ts["builtin_interfaces/msg/Time"](sec=stamp // 10**9,
                                                       nanosec=stamp % 10**9),
            "frame_id": rec.frame_id,
        }
        if self.ros1:
            header_kwargs["seq"] = rec.index
        msg = ts[POINTCLOUD2](
            header=ts["std_msgs/msg/Header"](**header_kwargs), height=h, width=w, fields=fields,
            is_bigendian=False, point_step=dt.itemsize, row_step=dt.itemsize * w,
            data=np.frombuffer(arr.tobytes(), dtype=np.uint8), is_dense=False,
        )
        data = (self.typestore.serialize_ros1(msg, POINTCLOUD2) if self.ros1
                else self.typestore.serialize_cdr(msg, POINTCLOUD2))
        self._writer.write(self._conn, stamp, bytes(data))

    def close(self) -> None:
        self._writer.close()

    def __enter__(self) -> PointCloudBagWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()
