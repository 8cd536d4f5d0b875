"""One /segment job: what the route hands to the pipeline and what comes back.

Both sides are plain picklable data, because the pipeline usually runs in a child process
(:mod:`app.api.pipeline`); the body and the encoded answer travel beside them (through the
slot's shared memory, :mod:`app.api.slot`). To add a /segment parameter: add a field to
:class:`SegmentJob`, fill it in the route, and pass it on in :func:`run_job`.
"""

from __future__ import annotations

import io
import json
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from app.formats import decode_scan
from app.pipeline.segmenter import SegmentResult
from app.profiles import EgoBox
from app.service import LidarSegService

OCTET = "application/octet-stream"
JSON = "application/json"
NPY = "application/x-npy"
#: The per-point ``Accept: application/x-npy`` record: RELLIS id, ρ̂, α and the fused model's
#: confidence (its top class probability) (NaN = not computed).
FEATURES_DTYPE = np.dtype([("label", "<u4"), ("reflectivity", "<f4"), ("alpha", "<f4"),
                           ("confidence", "<f4")])
#: The same with ``xyz=true``: the decoded coordinates too (metres), e.g. for the viewer, which
#: cannot parse PLY/PCD itself.
FEATURES_XYZ_DTYPE = np.dtype([*FEATURES_DTYPE.descr, ("x", "<f4"), ("y", "<f4"), ("z", "<f4")])


@dataclass(frozen=True)
class SegmentJob:
    """Everything /segment needs besides the body (the body travels separately, as bytes)."""

    media_type: str
    response_type: str
    fields: str | None = None
    sensor: str | None = None
    intensity_scale: float | None = None
    xyz: bool = False
    ego_box: EgoBox | Literal["profile"] | None = "profile"
    #: Points below this confidence get 0 (None: the profile's ``min_confidence``).
    min_confidence: float | None = None
    #: The request id, for the pipeline's own log lines.
    request_id: str = ""
    #: (profile, version) pairs the worker serves when it hands the job over: a pipeline slot
    #: that serves another version refreshes first, so a version just activated through this
    #: worker labels the next scan (not only after the slot's next periodic refresh).
    versions: tuple[tuple[str, int], ...] = ()


@dataclass
class RequestBody:
    """A request body as it arrived: its chunks, not joined.

    The process pipeline copies the chunks straight into its slot's shared memory (one copy of
    the body in the worker, none in the child); only the thread pipeline and bodies too large
    for the shared memory are joined into one ``bytes``.
    """

    chunks: list[bytes]
    nbytes: int

    @classmethod
    def of(cls, data: bytes) -> RequestBody:
        return cls([data], len(data))

    def join(self) -> bytes:
        return self.chunks[0] if len(self.chunks) == 1 else b"".join(self.chunks)

    def copy_into(self, buf: memoryview) -> None:
        """Write the body to the start of ``buf`` (which holds at least ``nbytes``)."""
        pos = 0
        for chunk in self.chunks:
            end = pos + len(chunk)
            buf[pos:end] = chunk
            pos = end


@dataclass
class SegmentOutcome:
    """What the route turns into the response (no arrays besides the encoded content)."""

    content: bytes
    media_type: str
    profile: str
    version: int | None
    intensity_scale: float
    routing: str
    points: int
    #: Per-stage wall times (ms): decode, the segmenter's stages, pipeline, encode.
    timing_ms: dict[str, float] = field(default_factory=dict)


def _features_npy(result: SegmentResult, xyz: np.ndarray | None = None) -> bytes:
    """(N,) structured npy of label u4, reflectivity f4 (ρ̂), alpha f4 (rad), confidence f4;
    NaN = not computed.

    With ``xyz`` ((N, 3) f32 metres, the decoded scan) also fields x, y, z.
    """
    rec = np.empty(result.labels.shape[0], dtype=FEATURES_DTYPE if xyz is None
                   else FEATURES_XYZ_DTYPE)
    rec["label"] = result.labels
    rec["reflectivity"] = result.features.reflectivity
    rec["alpha"] = result.features.alpha
    rec["confidence"] = np.nan if result.confidence is None else result.confidence
    if xyz is not None:
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    buf = io.BytesIO()
    np.save(buf, rec, allow_pickle=False)
    return buf.getvalue()


def run_job(service: LidarSegService, body: bytes | memoryview,
            job: SegmentJob) -> SegmentOutcome:
    """Decode, segment and encode one scan (all the CPU work of a /segment request).

    Raises the service's domain errors (bad body, unknown sensor, ...) unchanged.
    """
    t0 = time.perf_counter()
    scan = decode_scan(
        body, job.media_type, fields=job.fields, max_points=service.settings.max_points
    )
    t1 = time.perf_counter()
    result, decision = service.segment(scan, sensor=job.sensor,
                                       intensity_scale=job.intensity_scale, ego_box=job.ego_box,
                                       min_confidence=job.min_confidence,
                                       want_confidence=job.response_type == NPY)
    if job.response_type == NPY:
        _ = result.features.reflectivity  # α and ρ̂ of the fused path are computed on demand
    t2 = time.perf_counter()
    timing = {"decode": (t1 - t0) * 1e3, **result.features.timing_ms}
    timing["pipeline"] = (t2 - t1) * 1e3  # the whole service call, stages above included
    labels = result.labels.astype("<u4", copy=False)
    if job.response_type == JSON:
        doc = {
            "labels": labels.tolist(),
            "sensor": result.profile,
            "profile_version": result.version,
            "counts": result.counts,
            "timing_ms": {k: round(v, 3) for k, v in timing.items()},
            "intensity_scale": result.features.intensity_scale,
            "routing": decision.reason,
        }
        content = json.dumps(doc, separators=(",", ":")).encode()
    elif job.response_type == NPY:
        content = _features_npy(result, scan.xyz if job.xyz else None)
    else:
        content = labels.tobytes()
    timing["encode"] = (time.perf_counter() - t2) * 1e3
    return SegmentOutcome(
        content=content,
        media_type=job.response_type,
        profile=result.profile,
        version=result.version,
        intensity_scale=float(result.features.intensity_scale),
        routing=decision.reason,
        points=int(result.labels.shape[0]),
        timing_ms=timing,
    )
