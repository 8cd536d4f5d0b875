"""Shared by the Ouster readers: frames of an ouster-sdk source as :class:`RecordedScan`."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from app.errors import BadInput, InvalidParameter
from app.recordings import RecordedScan, next_read, reader_error
from app.sensors.layout import BeamLayout
from app.sensors.ouster import FrameConverter


def open_ouster_source(url: str, what: str, **kwargs: Any) -> Any:
    """``ouster.sdk.open_source(url, **kwargs)``; its failures as one-sentence BadInput.

    ``what`` names the file in the message (e.g. "the pcap x.pcap").
    """
    from ouster.sdk import open_source

    try:
        return open_source(url, **kwargs)
    except Exception as exc:  # SourceURLException wraps the real reason (reader_error unwraps)
        raise reader_error("ouster-sdk", what, exc) from exc


class OusterFrames:
    """Frames of one sensor of an ouster-sdk frame-set source, as scans."""

    kind = "ouster"
    topic: str | None = None

    def __init__(self, source: Any, name: str, sensor_index: int = 0) -> None:
        """``source``: an open ouster-sdk frame-set source; ``name``: its file, for messages."""
        self._source = source
        self.name = name
        self._idx = sensor_index
        infos = source.sensor_info
        if not infos:
            raise BadInput("the recording holds no Ouster sensor metadata")
        self.info = infos[sensor_index]
        try:
            self.converter = FrameConverter(self.info)
        except InvalidParameter as exc:
            raise InvalidParameter(f"the recording's sensor metadata is unusable: {exc}") from exc
        self.layout: BeamLayout | None = self.converter.layout
        self.metadata_json: str | None = str(self.info.to_json_string())

    def length_hint(self) -> int | None:
        try:
            return int(self._source.__length_hint__())
        except Exception:
            return None

    def __iter__(self) -> Iterator[RecordedScan]:
        h, w = self.converter.h, self.converter.w
        n = 0
        frame_sets = iter(self._source)
        # ouster-sdk reads lazily: a damaged chunk mid-file fails here, not at open time.
        while (frames := next_read(frame_sets, "ouster-sdk", self.name, n)) is not None:
            frame = frames[self._idx] if len(frames) > self._idx else None
            if frame is None:
                continue
            stamp = None
            try:
                ts = frame.timestamp
                stamp = int(ts[ts > 0].min()) if (ts > 0).any() else None
            except Exception:
                stamp = None
            yield RecordedScan(n, self.converter(frame), (h, w), stamp, "os_lidar",
                               columns=(_columns_arrived(frame), w))
            n += 1


def _columns_arrived(frame: Any) -> int:
    """How many columns of an ouster-sdk frame arrived (bit 0 of its column status: the
    column's packet was received and valid)."""
    return int(np.count_nonzero(np.asarray(frame.status) & 1))
