"""Loaded segmenters, one per profile, following the store's ACTIVE files.

Each worker process owns one registry. ``refresh`` (called at start-up, periodically and after an
activation) loads a profile's active version when it changed: the files are checksum-verified
and the ONNX session built *before* the swap, so a corrupt version is refused with a logged
reason and the previous one keeps serving. In-flight requests hold a reference to the segmenter
they started with, so a swap never drops them.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np

from app.errors import LidarSegError, NotFound, NotReady, Overloaded
from app.formats._common import quoted
from app.pipeline.segmenter import Segmenter
from app.scan import Scan
from app.store import ModelStore

log = logging.getLogger("lidarseg.registry")


@dataclass(frozen=True)
class ProfileState:
    """What one profile looks like from this worker."""

    active: int | None  # version named by ACTIVE
    loaded: int | None  # version actually serving
    error: str | None  # why ``active`` could not be loaded, if it could not


def _warm_up(seg: Segmenter) -> None:
    """Run a small synthetic scan through the whole pipeline once before serving.

    The first ONNX run allocates its arenas, and the unorganised path imports open3d (~1 s):
    both would otherwise land on the first client's request. A version that cannot label a
    trivial scan is refused like a corrupt one.
    """
    gen = np.random.default_rng(0)
    az = gen.uniform(-np.pi, np.pi, 512)
    r = gen.uniform(7.0, 30.0, 512)
    xyz = np.stack([r * np.cos(az), r * np.sin(az), gen.uniform(-1.7, 2.0, 512)], axis=1)
    intensity = gen.integers(1, 200, 512).astype(np.float32)
    seg.segment(Scan(xyz.astype(np.float32), intensity))


class ProfileRegistry:
    """Thread-safe map profile name -> serving :class:`Segmenter`."""

    def __init__(self, store: ModelStore, *, threads: int = 1) -> None:
        self.store = store
        self.threads = threads
        self._segmenters: dict[str, Segmenter] = {}
        self._errors: dict[str, tuple[int | None, str]] = {}
        self._lock = threading.Lock()

    def refresh(self) -> list[str]:
        """Load every profile whose ACTIVE version differs from the one serving.

        Returns the names whose serving version changed. Never raises for a bad version.
        """
        changed = []
        with self._lock:
            names = self.store.profiles()
            for name in names:
                active = self.store.active_version(name)
                current = self._segmenters.get(name)
                if active is None:
                    self._errors[name] = (None, "no ACTIVE version")
                    continue
                if current is not None and current.version == active:
                    # Back on the version that serves (e.g. ACTIVE rolled back after a refused
                    # one): the refusal is history, not the state to report.
                    self._errors.pop(name, None)
                    continue
                if self._errors.get(name, (None, ""))[0] == active:
                    continue  # already refused this version; do not retry (and log) every poll
                try:
                    files = self.store.verify(name, active)
                    seg = Segmenter.from_files(files, version=active, threads=self.threads)
                    if seg.profile.name != name:
                        raise NotFound(f"profile.json names {seg.profile.name!r}, not {name!r}")
                    _warm_up(seg)
                except LidarSegError as exc:
                    self._errors[name] = (active, str(exc))
                    log.error("refusing %s version %s: %s", name, active, exc)
                    continue
                self._segmenters[name] = seg
                self._errors.pop(name, None)
                changed.append(name)
                log.info("serving %s version %s", name, active)
            for gone in set(self._segmenters) - set(names):
                del self._segmenters[gone]
        return changed

    def get(self, name: str) -> Segmenter:
        """The serving segmenter of ``name``: NotFound if unknown, NotReady if none loaded."""
        seg = self._segmenters.get(name)
        if seg is not None:
            return seg
        if name in self._errors:
            raise NotReady(f"profile {name!r} has no loadable active version yet")
        if self.store.has_profile(name):
            # Registered (or first activated) through another worker or process, whose change
            # this worker picks up within LIDARSEG_RELOAD_INTERVAL_S: not the client's fault,
            # so no 404 (with 2 workers, half the scans sent just after a 201 got one).
            raise Overloaded(f"profile {name!r} is not loaded in this worker yet (it was just "
                             "registered or activated elsewhere); retry in a second", 1)
        raise NotFound(
            f"unknown sensor profile {quoted(name)}; known: {', '.join(self.names()) or 'none'}"
        )

    def names(self) -> list[str]:
        return sorted(set(self._segmenters) | set(self._errors))

    def serving(self) -> dict[str, Segmenter]:
        """A snapshot of the loaded segmenters."""
        return dict(self._segmenters)

    def state(self, name: str) -> ProfileState:
        seg = self._segmenters.get(name)
        err = self._errors.get(name)
        return ProfileState(
            active=self.store.active_version(name) if self.store.has_profile(name) else None,
            loaded=seg.version if seg else None,
            error=err[1] if err else None,
        )

    @property
    def ready(self) -> bool:
        """True once every profile in the store has a serving version."""
        names = self.names()
        return bool(names) and all(n in self._segmenters for n in names)
