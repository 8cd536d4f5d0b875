"""A small HTTP client for the lidarseg service, sync (:class:`LidarSegClient`) and async
(:class:`AsyncLidarSegClient`).

Both share one request builder and one response parser (:class:`_Api`); they differ only in how
the request is sent. Every HTTP error answer raises :class:`LidarSegHTTPError` carrying the
server's one-sentence ``error``; an answer lidarseg never sends (another service on the port, a
proxy's redirect, a broken server: a short, oversized or garbled body, unknown label ids)
raises :class:`LidarSegProtocolError`; network failures are httpx's own exceptions, and an
answer that has not fully arrived within the client's ``timeout`` is an ``httpx.ReadTimeout``
(the timeout bounds the whole answer, not each read of it).

>>> with LidarSegClient("http://127.0.0.1:8000") as c:            # doctest: +SKIP
...     r = c.segment_file("000001.bin")
...     r.labels.shape, r.sensor, r.profile_version, r.routing
"""

from __future__ import annotations

import contextlib
import io
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, TypeVar
from urllib.parse import quote

import httpx
import numpy as np
import numpy.typing as npt

from app.errors import LidarSegError
from app.formats import encode_scan, media_type_for_path
from app.formats._common import read_file
from app.reports.ontology import RELLIS_ONTOLOGY
from app.scan import Scan

T = TypeVar("T")
PathLike = str | os.PathLike[str]
ScanBody = Scan | bytes | bytearray | memoryview | npt.NDArray[Any]

OCTET = "application/octet-stream"
#: The most an error answer may hold (it is one sentence; more is not lidarseg's).
MAX_ERROR_BYTES = 1 << 20
#: The most any other answer may hold; a /segment answer also at most this per point (a
#: features npy with x, y, z is 28 bytes per point) plus MAX_ERROR_BYTES for its header.
MAX_ANSWER_BYTES = 64 << 20
SEGMENT_BYTES_PER_POINT = 32
#: Characters of a server's error sentence kept in the exception.
MAX_MESSAGE_CHARS = 500
NPY = "application/x-npy"


class LidarSegProtocolError(LidarSegError):
    """The server's answer is not one a lidarseg server sends (see the module docstring).

    A :class:`~app.errors.LidarSegError` outside the HTTP table: the CLI prints its one
    sentence and exits 1 (the server's fault, not the user's input)."""


class LidarSegHTTPError(Exception):
    """The server answered with an error status; ``message`` is its ``error`` sentence.

    ``candidates``: a routing refusal's (422) profiles, each ``{"sensor", "expects",
    "mismatch"}``: what each profile expects and what of the scan did not match it (empty for
    every other error).
    """

    def __init__(self, status: int, message: str,
                 candidates: list[dict[str, Any]] | None = None) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status = status
        self.message = message
        self.candidates: list[dict[str, Any]] = candidates or []


@dataclass(frozen=True)
class SegmentResponse:
    """One segmented scan.

    labels: (N,) uint32 RELLIS-3D ids in the input's point order (0 = no label).
    features: with ``features=True``, an (N,) structured array with fields ``label`` (u4),
        ``reflectivity`` (f4, calibrated ρ̂), ``alpha`` (f4, radians) and ``confidence`` (f4,
        the fused model's top class probability); NaN where not computed.
    timing_ms: server-side stage timings in milliseconds (from ``Server-Timing``).
    """

    labels: npt.NDArray[np.uint32]
    sensor: str
    profile_version: int | None
    intensity_scale: float
    routing: str
    timing_ms: dict[str, float] = field(default_factory=dict)
    features: np.ndarray | None = None


@dataclass(frozen=True)
class _Call(Generic[T]):
    """One request, fully built, and how to read its answer."""

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    params: dict[str, str] = field(default_factory=dict)
    headers: dict[str, str] = field(default_factory=dict)
    content: bytes | None = None
    files: list[tuple[str, tuple[str, bytes, str]]] | None = None


def _json_or_none(resp: httpx.Response) -> Any:
    """The answer's JSON, or None when it is none (nested too deep to parse included)."""
    try:
        return resp.json()
    except (ValueError, RecursionError):
        return None


def _error_message(resp: httpx.Response, body: Any) -> str:
    """The error sentence of an answer whose parsed JSON is ``body`` (None: not JSON)."""
    if isinstance(body, dict) and isinstance(body.get("error"), str):
        message: str = body["error"]
    else:
        message = " ".join(resp.text.split()) or resp.reason_phrase
    if len(message) > MAX_MESSAGE_CHARS:
        message = message[: MAX_MESSAGE_CHARS - 3] + "..."
    return message


def _candidates(body: Any) -> list[dict[str, Any]]:
    found = body.get("candidates") if isinstance(body, dict) else None
    return [c for c in found if isinstance(c, dict)] if isinstance(found, list) else []


def _check(resp: httpx.Response, *, ok: tuple[int, ...] = ()) -> httpx.Response:
    if resp.status_code >= 400 and resp.status_code not in ok:
        body = _json_or_none(resp)  # once: a hostile answer may nest deep
        raise LidarSegHTTPError(resp.status_code, _error_message(resp, body), _candidates(body))
    return resp


def _json(resp: httpx.Response) -> Any:
    _check(resp)
    body = _json_or_none(resp)
    if body is None:
        raise LidarSegProtocolError(
            f"the server answered {resp.status_code} to {resp.request.url.path} with no JSON "
            f"({resp.headers.get('content-type') or 'no content type'}); is it a lidarseg server?"
        )
    return body


def answer_limit(resp: httpx.Response) -> int:
    """How many bytes of ``resp``'s body may be read (from its status and headers)."""
    if resp.status_code >= 400:
        return MAX_ERROR_BYTES
    points = resp.headers.get("x-points", "")
    if points.isdigit() and resp.request.url.path.endswith("/segment"):
        return SEGMENT_BYTES_PER_POINT * int(points) + MAX_ERROR_BYTES
    return MAX_ANSWER_BYTES


class _AnswerBody:
    """Collects a streamed answer's chunks within its byte limit and the call's deadline."""

    def __init__(self, resp: httpx.Response, deadline: float, timeout_s: float) -> None:
        self.resp, self.deadline, self.timeout_s = resp, deadline, timeout_s
        self.limit = answer_limit(resp)
        self.chunks: list[bytes] = []
        self.size = 0

    def add(self, chunk: bytes) -> None:
        self.size += len(chunk)
        if self.size > self.limit:
            raise LidarSegProtocolError(
                f"the server's {self.resp.status_code} answer to {self.resp.request.url.path} "
                f"goes on past {self.limit} bytes, more than lidarseg sends; is it a lidarseg "
                "server?"
            )
        if time.monotonic() > self.deadline:
            raise httpx.ReadTimeout(
                f"the answer did not arrive within {self.timeout_s:g} s", request=self.resp.request)
        self.chunks.append(chunk)

    def response(self) -> httpx.Response:
        """The answer with its whole body, for the parsers."""
        return httpx.Response(self.resp.status_code, headers=self.resp.headers,
                              content=b"".join(self.chunks), request=self.resp.request)


def parse_server_timing(value: str) -> dict[str, float]:
    """``"decode;dur=0.4, alpha;dur=9.1"`` -> ``{"decode": 0.4, "alpha": 9.1}``."""
    out: dict[str, float] = {}
    for item in value.split(","):
        name, *params = (p.strip() for p in item.split(";"))
        for p in params:
            key, _, dur = p.partition("=")
            if name and key == "dur":
                with contextlib.suppress(ValueError):
                    out[name] = float(dur)
    return out


def _not_labels(resp: httpx.Response, why: str) -> LidarSegProtocolError:
    return LidarSegProtocolError(
        f"the server's {resp.status_code} answer to /segment is not a lidarseg answer: {why}; "
        "is it a lidarseg server?")


def _parse_segment(resp: httpx.Response) -> SegmentResponse:
    _check(resp)
    h = resp.headers
    if resp.status_code != 200:
        raise _not_labels(resp, "labels come with 200")
    points = h.get("x-points", "")
    if not points.isdigit():
        raise _not_labels(resp, "it has no X-Points header")
    n = int(points)
    media = h.get("content-type", "").split(";", 1)[0].strip().lower()
    features = None
    if media == NPY:
        try:
            features = np.load(io.BytesIO(resp.content), allow_pickle=False)
            labels = np.asarray(features["label"], dtype=np.uint32)
        except (ValueError, TypeError, KeyError, IndexError, EOFError, OSError) as exc:
            raise _not_labels(resp, f"its npy body does not load ({exc})") from exc
        if features.shape != (n,):
            raise _not_labels(resp, f"its npy body has shape {features.shape} for {n} points")
    elif media == OCTET:
        if len(resp.content) != 4 * n:
            raise _not_labels(resp, f"{len(resp.content)} bytes for {n} points (4 each)")
        labels = np.frombuffer(resp.content, dtype="<u4").astype(np.uint32)
    else:
        raise _not_labels(resp, f"its content type is {media or 'missing'}")
    unknown = np.setdiff1d(np.unique(labels), np.fromiter(RELLIS_ONTOLOGY, np.uint32))
    if unknown.size:
        raise _not_labels(resp, f"it holds label ids {unknown[:5].tolist()} that are no "
                                "RELLIS-3D ids")
    version = h.get("x-profile-version", "")
    return SegmentResponse(
        labels=labels,
        sensor=h.get("x-sensor-profile", ""),
        profile_version=int(version) if version.isdigit() else None,
        intensity_scale=float(h.get("x-intensity-scale", "nan")),
        routing=h.get("x-routing", ""),
        timing_ms=parse_server_timing(h.get("server-timing", "")),
        features=features,
    )


def _scan_body(scan: ScanBody, media_type: str) -> bytes:
    """Bytes of a scan for ``media_type``: encoded Scan, raw bytes, or an (N, >=4) array."""
    if isinstance(scan, Scan):
        return encode_scan(scan, media_type)
    if isinstance(scan, np.ndarray):
        if media_type == NPY:
            buf = io.BytesIO()
            np.save(buf, scan, allow_pickle=False)
            return buf.getvalue()
        if media_type == OCTET:
            return np.ascontiguousarray(scan, dtype="<f4").tobytes()
        raise ValueError(f"pass a Scan or bytes for {media_type}; arrays go as {OCTET} or {NPY}")
    return bytes(scan)


def _file_part(name: str, path: PathLike, media_type: str) -> tuple[str, tuple[str, bytes, str]]:
    p = Path(path)
    return name, (p.name, read_file(p, f"the {name} file"), media_type)


class _Api:
    """Builds every request of the service's API (no I/O besides reading upload files)."""

    def __init__(self, token: str | None) -> None:
        #: Sent with every request (the open endpoints ignore it).
        self.auth = {"Authorization": f"Bearer {token}"} if token else {}

    def send_kwargs(self, call: _Call[Any]) -> dict[str, Any]:
        """Keyword arguments of ``httpx.Client.request`` for ``call``."""
        return {
            "params": call.params or None,
            "headers": {**self.auth, **call.headers} or None,
            "content": call.content,
            "files": call.files,
        }

    def segment(
        self,
        scan: ScanBody,
        *,
        sensor: str | None,
        media_type: str,
        intensity_scale: float | None,
        fields: Sequence[str] | None,
        features: bool,
        ego_box: str | None = None,
    ) -> _Call[SegmentResponse]:
        params: dict[str, str] = {}
        if sensor is not None:
            params["sensor"] = sensor
        if ego_box is not None:
            params["ego_box"] = ego_box
        if intensity_scale is not None:
            params["intensity_scale"] = repr(float(intensity_scale))
        if fields is not None:
            params["fields"] = ",".join(fields)
        headers = {"Content-Type": media_type, "Accept": NPY if features else OCTET}
        return _Call("POST", "/segment", _parse_segment, params, headers,
                     content=_scan_body(scan, media_type))

    def profiles(self) -> _Call[list[dict[str, Any]]]:
        return _Call("GET", "/profiles", lambda r: list(_json(r)["profiles"]))

    def profile(self, name: str) -> _Call[dict[str, Any]]:
        return _Call("GET", f"/profiles/{_segment(name)}", _json)

    def calibrate_modes(
        self, pairs: Sequence[tuple[PathLike, PathLike]], *, sensor: str, activate: bool
    ) -> _Call[dict[str, Any]]:
        files = []
        for scan_path, labels_path in pairs:
            files.append(_file_part("scan", scan_path, media_type_for_path(scan_path)))
            files.append(_file_part("labels", labels_path, OCTET))
        return self._calibrate("/calibrate/modes", files, sensor, activate)

    def calibrate_q(
        self,
        sets: Sequence[tuple[PathLike, PathLike, PathLike, PathLike]],
        *,
        sensor: str,
        activate: bool,
    ) -> _Call[dict[str, Any]]:
        files = []
        for o_scan, o_labels, v_scan, v_labels in sets:
            files.append(_file_part("ouster_scan", o_scan, media_type_for_path(o_scan)))
            files.append(_file_part("ouster_labels", o_labels, OCTET))
            files.append(_file_part("velodyne_scan", v_scan, media_type_for_path(v_scan)))
            files.append(_file_part("velodyne_labels", v_labels, OCTET))
        return self._calibrate("/calibrate/q", files, sensor, activate)

    @staticmethod
    def _calibrate(
        path: str, files: list[tuple[str, tuple[str, bytes, str]]], sensor: str, activate: bool
    ) -> _Call[dict[str, Any]]:
        params = {"sensor": sensor, "activate": "true" if activate else "false"}
        return _Call("POST", path, _json, params, files=files)

    def activate(self, name: str, version: int) -> _Call[dict[str, Any]]:
        return _Call("POST", f"/profiles/{_segment(name)}/activate", _json,
                     {"version": str(version)})

    def health(self) -> _Call[dict[str, Any]]:
        return _Call("GET", "/healthz", _json)

    def ready(self) -> _Call[dict[str, Any]]:
        # 503 is an answer here (not ready, and why), not an error.
        return _Call("GET", "/readyz", lambda r: _check(r, ok=(503,)).json())


def _segment(name: str) -> str:
    """A URL path segment: anything that is not a plain name is percent-encoded."""
    return quote(name, safe="")


def _http_kwargs(base_url: str, timeout: float) -> dict[str, Any]:
    return {"base_url": base_url, "headers": {"User-Agent": "lidarseg-client"}, "timeout": timeout}




class LidarSegClient:
    """Synchronous client (``httpx.Client``); use as a context manager or call ``close``."""

    def __init__(
        self,
        base_url: str,
        *,
        token: str | None = None,
        timeout: float = 30,
        http: httpx.Client | None = None,
    ) -> None:
        """``http``: an existing client to send through (e.g. a ``TestClient``); ``base_url``
        and ``timeout`` are then its own."""
        self._http = http if http is not None else httpx.Client(
            **_http_kwargs(base_url, timeout))
        self._api = _Api(token)
        self._timeout_s = float(timeout)

    def _send(self, call: _Call[T]) -> T:
        deadline = time.monotonic() + self._timeout_s
        with self._http.stream(call.method, call.path, **self._api.send_kwargs(call)) as resp:
            body = _AnswerBody(resp, deadline, self._timeout_s)
            for chunk in resp.iter_bytes():
                body.add(chunk)
        return call.parse(body.response())

    def segment(
        self,
        scan: ScanBody,
        *,
        sensor: str | None = None,
        media_type: str = OCTET,
        intensity_scale: float | None = None,
        fields: Sequence[str] | None = None,
        features: bool = False,
        ego_box: str | None = None,
    ) -> SegmentResponse:
        """Segment a Scan, raw body bytes or an (N, >=4) float array (see ``SegmentResponse``);
        ``ego_box``: ``"none"`` or ``"x_min,x_max,y_min,y_max,z_min,z_max"`` (metres), None:
        the profile's box."""
        return self._send(self._api.segment(
            scan, sensor=sensor, media_type=media_type, intensity_scale=intensity_scale,
            fields=fields, features=features, ego_box=ego_box))

    def segment_file(
        self,
        path: PathLike,
        *,
        sensor: str | None = None,
        intensity_scale: float | None = None,
        fields: Sequence[str] | None = None,
        features: bool = False,
        ego_box: str | None = None,
    ) -> SegmentResponse:
        """Segment a scan file (``.bin``, ``.npy``, ``.ply``, ``.pcd``, type by extension)."""
        return self.segment(read_file(path, "scan file"), sensor=sensor,
                            media_type=media_type_for_path(path),
                            intensity_scale=intensity_scale, fields=fields, features=features,
                            ego_box=ego_box)

    def profiles(self) -> list[dict[str, Any]]:
        return self._send(self._api.profiles())

    def profile(self, name: str) -> dict[str, Any]:
        return self._send(self._api.profile(name))

    def calibrate_modes(
        self, pairs: Sequence[tuple[PathLike, PathLike]], *, sensor: str, activate: bool = False
    ) -> dict[str, Any]:
        """Refit ``sensor``'s mode table from (scan file, label file) pairs (admin)."""
        return self._send(self._api.calibrate_modes(pairs, sensor=sensor, activate=activate))

    def calibrate_q(
        self,
        sets: Sequence[tuple[PathLike, PathLike, PathLike, PathLike]],
        *,
        sensor: str = "velodyne-vlp32c",
        activate: bool = False,
    ) -> dict[str, Any]:
        """Refit Q(r) from (ouster scan, ouster labels, velodyne scan, velodyne labels) sets."""
        return self._send(self._api.calibrate_q(sets, sensor=sensor, activate=activate))

    def activate(self, name: str, version: int) -> dict[str, Any]:
        """Make ``version`` of profile ``name`` active (admin; rollback)."""
        return self._send(self._api.activate(name, version))

    def health(self) -> dict[str, Any]:
        return self._send(self._api.health())

    def ready(self) -> dict[str, Any]:
        """The readiness body; ``["ready"]`` is False (not an exception) while not ready."""
        return self._send(self._api.ready())

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> LidarSegClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncLidarSegClient:
    """Asynchronous client (``httpx.AsyncClient``), same methods as :class:`LidarSegClient`."""

    def __init__(
        self,
        base_url: str,
        *,
        token: str | None = None,
        timeout: float = 30,
        http: httpx.AsyncClient | None = None,
    ) -> None:
        self._http = http if http is not None else httpx.AsyncClient(
            **_http_kwargs(base_url, timeout))
        self._api = _Api(token)
        self._timeout_s = float(timeout)

    async def _send(self, call: _Call[T]) -> T:
        deadline = time.monotonic() + self._timeout_s
        async with self._http.stream(call.method, call.path,
                                     **self._api.send_kwargs(call)) as resp:
            body = _AnswerBody(resp, deadline, self._timeout_s)
            async for chunk in resp.aiter_bytes():
                body.add(chunk)
        return call.parse(body.response())

    async def segment(
        self,
        scan: ScanBody,
        *,
        sensor: str | None = None,
        media_type: str = OCTET,
        intensity_scale: float | None = None,
        fields: Sequence[str] | None = None,
        features: bool = False,
        ego_box: str | None = None,
    ) -> SegmentResponse:
        return await self._send(self._api.segment(
            scan, sensor=sensor, media_type=media_type, intensity_scale=intensity_scale,
            fields=fields, features=features, ego_box=ego_box))

    async def segment_file(
        self,
        path: PathLike,
        *,
        sensor: str | None = None,
        intensity_scale: float | None = None,
        fields: Sequence[str] | None = None,
        features: bool = False,
        ego_box: str | None = None,
    ) -> SegmentResponse:
        return await self.segment(read_file(path, "scan file"), sensor=sensor,
                                  media_type=media_type_for_path(path),
                                  intensity_scale=intensity_scale, fields=fields,
                                  features=features, ego_box=ego_box)

    async def profiles(self) -> list[dict[str, Any]]:
        return await self._send(self._api.profiles())

    async def profile(self, name: str) -> dict[str, Any]:
        return await self._send(self._api.profile(name))

    async def calibrate_modes(
        self, pairs: Sequence[tuple[PathLike, PathLike]], *, sensor: str, activate: bool = False
    ) -> dict[str, Any]:
        return await self._send(self._api.calibrate_modes(pairs, sensor=sensor, activate=activate))

    async def calibrate_q(
        self,
        sets: Sequence[tuple[PathLike, PathLike, PathLike, PathLike]],
        *,
        sensor: str = "velodyne-vlp32c",
        activate: bool = False,
    ) -> dict[str, Any]:
        return await self._send(self._api.calibrate_q(sets, sensor=sensor, activate=activate))

    async def activate(self, name: str, version: int) -> dict[str, Any]:
        return await self._send(self._api.activate(name, version))

    async def health(self) -> dict[str, Any]:
        return await self._send(self._api.health())

    async def ready(self) -> dict[str, Any]:
        return await self._send(self._api.ready())

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncLidarSegClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
