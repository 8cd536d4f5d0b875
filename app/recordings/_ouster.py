"""Shared by the Ouster readers: frames of an ouster-sdk source as :class:`RecordedScan`."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from app.errors import BadInput, InvalidParameter
from app.recordings import RecordedScan
from app.sensors.layout import BeamLayout
from app.sensors.ouster import FrameConverter, _first_sentence


def open_ouster_source(url: str, what: str, **kwargs: Any) -> Any:
    """``ouster.sdk.open_source(url, **kwargs)``; its failures as one-sentence BadInput."""
    from ouster.sdk import open_source

    try:
        return open_source(url, **kwargs)
    except Exception as exc:  # SourceURLException wraps the real reason
        inner = exc.get_sub_exception() if hasattr(exc, "get_sub_exception") else exc
        raise BadInput(f"ouster-sdk cannot read the {what}: "
                       f"{_first_sentence(str(inner))}") from exc


class OusterFrames:
    """Frames of one sensor of an ouster-sdk frame-set source, as scans."""

    kind = "ouster"
    topic: str | None = None

    def __init__(self, source: Any, sensor_index: int = 0) -> None:
        self._source = source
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
        for frames in self._source:
            frame = frames[self._idx] if len(frames) > self._idx else None
            if frame is None:
                continue
            stamp = None
            try:
                ts = frame.timestamp
                stamp = int(ts[ts > 0].min()) if (ts > 0).any() else None
            except Exception:
                stamp = None
            yield RecordedScan(n, self.converter(frame), (h, w), stamp, "os_lidar")
            n += 1
