"""Ouster ``.pcap`` captures with the sensor's metadata JSON, read by ouster-sdk."""

from __future__ import annotations

from pathlib import Path

from app.errors import BadInput
from app.recordings._ouster import OusterFrames, open_ouster_source
from app.sensors.ouster import sensor_info


class PcapRecording(OusterFrames):
    """An Ouster pcap; ``meta`` is its metadata JSON (required: a pcap does not carry it)."""

    kind = "pcap"

    def __init__(self, path: Path, meta: str | Path | None) -> None:
        if meta is None:
            raise BadInput(f"{path.name} is a pcap, which does not carry the sensor's metadata: "
                           "pass the metadata JSON the sensor wrote with --meta META.json")
        mp = Path(meta)
        if not mp.is_file():
            raise BadInput(f"no such metadata file: {mp}")
        sensor_info(mp.read_bytes())  # bad metadata: one sentence before ouster-sdk's own
        super().__init__(open_ouster_source(str(path), f"the pcap {path.name}", meta=[str(mp)]),
                         path.name)
