"""The labelled scans a fit streams over: files on disk or uploads in memory, one at a time.

A :class:`ScanItem` is cheap to hold and to send to another process (a path, or for uploads
the arrays themselves): the scan is read where it is featurised, so a fit over thousands of
scans never holds more than the scans in flight. Recordings group scans for validation: the
scans of one recording share places and objects, so held-out scores count only across
recordings (or, within a single recording, across held-out blocks).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import overload

import numpy as np

from app.errors import BadInput, LidarSegError
from app.formats import EXTENSIONS
from app.scan import Scan

#: Scan file suffixes a scans folder is searched for (every format :mod:`app.formats` reads).
SCAN_SUFFIXES = tuple(EXTENSIONS)


@dataclass(frozen=True)
class ScanItem:
    """One labelled scan of a fit.

    name: what errors and reports call it (the scan file's path, or ``upload N (digest)``).
    recording: the recording it belongs to (validation groups). scan_path / label_path: the
    files (None for an upload, which carries ``scan`` and ``labels`` instead).
    """

    name: str
    recording: str
    scan_path: str | None = None
    label_path: str | None = None
    scan: Scan | None = None
    labels: np.ndarray | None = None

    def load(self) -> tuple[Scan, np.ndarray]:
        """(scan, (N,) raw label array); BadInput naming the file when it cannot be read or
        the labels do not have one entry per point."""
        if self.scan is not None and self.labels is not None:
            return self.scan, self.labels
        from app.formats import read_labels, read_scan

        assert self.scan_path is not None and self.label_path is not None
        try:
            scan = read_scan(self.scan_path)
        except LidarSegError as exc:
            raise BadInput(f"scan {self.scan_path}: {exc}") from exc
        try:
            labels = read_labels(self.label_path, n_points=len(scan))
        except LidarSegError as exc:
            raise BadInput(f"labels {self.label_path} of scan {self.scan_path}: {exc}") from exc
        return scan, labels

    def content_key(self) -> str:
        """sha256 hex of the scan's and labels' bytes (files: as stored), the cache key part
        that says which data this is wherever it lives."""
        h = hashlib.sha256()
        if self.scan_path is not None and self.label_path is not None:
            for p in (self.scan_path, self.label_path):
                try:
                    h.update(Path(p).read_bytes())
                except OSError as exc:
                    raise BadInput(f"cannot read {p}: {exc.strerror or exc}") from exc
                h.update(b"\0")
            return h.hexdigest()
        assert self.scan is not None and self.labels is not None
        h.update(np.ascontiguousarray(self.scan.xyz).tobytes())
        h.update(np.ascontiguousarray(self.scan.intensity).tobytes())
        h.update(np.ascontiguousarray(self.labels).tobytes())
        return h.hexdigest()


def uploaded_items(pairs: Sequence[tuple[Scan, np.ndarray]], sources: Sequence[str] = (),
                   recording: str = "uploads") -> list[ScanItem]:
    """Items of in-memory (scan, labels) pairs, one recording (``sources``: their names)."""
    out = []
    for i, (scan, labels) in enumerate(pairs):
        name = sources[i] if i < len(sources) else None
        item = ScanItem(name or "", recording, scan=scan, labels=np.asarray(labels))
        if not name:
            item = ScanItem(f"upload {i + 1} ({item.content_key()[:16]})", recording, scan=scan,
                            labels=item.labels)
        out.append(item)
    return out


def folder_items(folder: Path, labels_dir: Path | None = None) -> list[ScanItem]:
    """Every scan of ``folder`` with ``<name>.label`` beside it (or in ``labels_dir``).

    Scans directly in ``folder`` form one recording; each sub-folder holding scans is a
    recording of its own (labels beside its scans, or in the same sub-folder of
    ``labels_dir``). Items come sorted by recording, then file name.
    """
    if not folder.is_dir():
        raise BadInput(f"--scans-dir {folder} is not a folder")
    groups = [folder, *sorted(p for p in folder.iterdir() if p.is_dir())]
    items = []
    for g in groups:
        scans = sorted(p for p in g.iterdir() if p.is_file() and p.suffix.lower() in SCAN_SUFFIXES)
        rel = g.relative_to(folder)
        lab_dir = (labels_dir / rel) if labels_dir is not None else g
        for scan in scans:
            lab = lab_dir / (scan.stem + ".label")
            if not lab.is_file():
                raise BadInput(f"no labels {lab} for scan {scan}: put <name>.label beside each "
                               "scan or name their folder with --labels-dir")
            items.append(ScanItem(str(scan), str(rel) if str(rel) != "." else folder.name,
                                  str(scan), str(lab)))
    if not items:
        raise BadInput(f"no scan files ({', '.join(SCAN_SUFFIXES)}) in {folder} or its "
                       "sub-folders")
    return items


class LoadedPairs(Sequence[tuple[Scan, np.ndarray]]):
    """(scan, labels) of items, read when asked for: a report over thousands of scans holds
    one at a time."""

    def __init__(self, items: Sequence[ScanItem]) -> None:
        self.items = list(items)

    def __len__(self) -> int:
        return len(self.items)

    @overload
    def __getitem__(self, i: int) -> tuple[Scan, np.ndarray]: ...

    @overload
    def __getitem__(self, i: slice) -> list[tuple[Scan, np.ndarray]]: ...

    def __getitem__(self, i: int | slice) -> tuple[Scan, np.ndarray] | list[
            tuple[Scan, np.ndarray]]:
        if isinstance(i, slice):
            return [it.load() for it in self.items[i]]
        return self.items[i].load()

    def __iter__(self) -> Iterator[tuple[Scan, np.ndarray]]:
        for it in self.items:
            yield it.load()
