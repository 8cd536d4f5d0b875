"""Ouster ``.osf`` (Open Sensor Format) files, metadata inside, read by ouster-sdk."""

from __future__ import annotations

from pathlib import Path

from app.recordings._ouster import OusterFrames, open_ouster_source


class OsfRecording(OusterFrames):
    """An OSF file (its first sensor)."""

    kind = "osf"

    def __init__(self, path: Path) -> None:
        super().__init__(open_ouster_source(str(path), f"the OSF file {path.name}"), path.name)
