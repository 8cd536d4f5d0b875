"""Whose fault is a failed decode? The body's (4xx) only for the library exceptions that mean
"malformed file"; anything else is ``DecoderFailure``: a 500 with the request id only, counted.

The "malformed file" exceptions of each library call were enumerated by decoding 64,000
randomly mutated valid files of every format and flavour (the mutations of ``test_fuzz.py``)
and the hand-made cases below; each case here pins one entry of a call site's list.
"""

from __future__ import annotations

import logging
import struct
import tokenize
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import lzf
import pytest
from fastapi.testclient import TestClient
from plyfile import PlyHeaderParseError
from prometheus_client import REGISTRY

import app.formats as formats
from app.errors import BadInput
from app.formats import DecoderFailure, decode_scan, encode_scan
from app.formats import npy as npy_format
from app.formats import ply as ply_format
from app.main import create_app
from tests.api.helpers import assert_error, build_store, make_settings
from tests.formats.helpers import make_scan
from tests.formats.test_pcd import PCD, pcd_header

NPY = "application/x-npy"
PLY = "application/x-ply"


def _npy(header: bytes, version: bytes = b"\x01\x00") -> bytes:
    h = header + b"\n"
    return b"\x93NUMPY" + version + struct.pack("<H", len(h)) + h


def _cause(body: bytes, media_type: str) -> BaseException | None:
    """The library exception behind the BadInput that ``body`` gets."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # numpy's "Python 2 header" warning
        with pytest.raises(BadInput) as info:
            decode_scan(body, media_type)
    return info.value.__cause__


_ASCII_PLY = (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
              b"property float z\nproperty uchar intensity\nend_header\n")


@pytest.mark.parametrize(
    "body, media_type, cause",
    [
        # numpy's header reader
        (_npy(b"{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4), 'x': 1}"), NPY,
         ValueError),
        (_npy(b"{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4)"), NPY,
         tokenize.TokenError),  # unbalanced: numpy re-tokenises it as a Python 2 header
        (_npy(b"x\n  y\n z"), NPY, SyntaxError),  # IndentationError from that re-tokenising
        (_npy(b"{'descr': [('x', '<f4', (1,), 1)], 'fortran_order': False, 'shape': (1,)}"),
         NPY, ValueError),
        # plyfile's header parser
        (_ASCII_PLY.replace(b"uchar", b"uchr"), PLY, PlyHeaderParseError),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nelement vertex 1\n"
         b"property float y\nend_header\n1\n2\n", PLY, ValueError),  # two elements, one name
        (_ASCII_PLY.replace(b"vertex 1", b"vert\xc3\xa9x 1"), PLY, UnicodeDecodeError),
        # numpy's text reader (ascii PLY and PCD data)
        (_ASCII_PLY + b"1 2 3 300\n", PLY, ValueError),  # 300 is no uchar
        (pcd_header(width=1, data="ascii") + b"1 2 3 four\n", PCD, ValueError),
        # pypcd4's header parser
        (pcd_header(width="  ,1", points=1), PCD, IndexError),  # a keyword with no value
        (pcd_header(width="x", points=1), PCD, ValueError),
        (pcd_header(size="4 4 4 0"), PCD, ValueError),  # pydantic's ValidationError
        # python-lzf (checked before pypcd4, which would fail on len(None))
        (pcd_header(data="binary_compressed") + struct.pack("<II", 2, 32) + b"\xff\x00", PCD,
         ValueError),
    ],
)
def test_each_malformed_file_exception_is_the_clients_fault(
        body: bytes, media_type: str, cause: type[BaseException]) -> None:
    assert isinstance(_cause(body, media_type), cause)


def test_compressed_data_that_expands_wrongly_is_bad_input() -> None:
    header = pcd_header(data="binary_compressed")  # 2 points of 16 bytes
    for raw in (b"\x00" * 64, b"\x00" * 16):  # more, fewer bytes than the 32 claimed
        block = lzf.compress(raw)
        assert block is not None
        body = header + struct.pack("<II", len(block), 32) + block
        with pytest.raises(BadInput, match=r"expands to .* not the 32 its size prefix claims"):
            decode_scan(body, PCD)


def test_a_decoder_bug_is_a_decoder_failure_not_bad_input(
        monkeypatch: pytest.MonkeyPatch) -> None:
    for exc in (ValueError("buffer is smaller than requested size"), MemoryError(),
                AttributeError("'NoneType' object has no attribute 'names'")):
        def explode(*args: object, exc: BaseException = exc, **kwargs: object) -> None:
            raise exc

        monkeypatch.setitem(formats._DECODERS, "npy", explode)
        with pytest.raises(DecoderFailure, match="the npy decoder failed") as info:
            decode_scan(b"\x93NUMPY", NPY)
        assert info.value.__cause__ is exc and info.value.fmt == "npy"
        assert not isinstance(info.value, BadInput)


def _failing(exc: BaseException) -> Callable[..., object]:
    def fail(*args: object, **kwargs: object) -> object:
        raise exc

    return fail


@pytest.mark.parametrize(
    "target, attribute, body, media_type",
    [
        # exceptions outside a call site's list are not the body's fault, even there
        (npy_format.np, "load", encode_scan(make_scan(5), NPY), NPY),
        (ply_format.PlyData, "_parse_header", encode_scan(make_scan(5), PLY), PLY),
        (ply_format.np, "loadtxt", encode_scan(make_scan(5), PLY, ascii=True), PLY),
    ],
)
@pytest.mark.parametrize("exc", [MemoryError(), TypeError("a bug"), KeyError("names")])
def test_unlisted_exceptions_at_a_library_call_are_decoder_failures(
        monkeypatch: pytest.MonkeyPatch, target: object, attribute: str, body: bytes,
        media_type: str, exc: BaseException) -> None:
    decode_scan(body, media_type)  # the body is fine
    monkeypatch.setattr(target, attribute, _failing(exc))
    with pytest.raises(DecoderFailure) as info:
        decode_scan(body, media_type)
    assert info.value.__cause__ is exc


def _decoder_failures() -> float:
    return REGISTRY.get_sample_value("lidarseg_errors_total", {"kind": "decoder_failure"}) or 0.0


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    store = build_store(tmp_path_factory.mktemp("decoder-failures") / "store")
    with TestClient(create_app(make_settings(store)), raise_server_exceptions=False) as c:
        yield c


def test_over_http_a_decoder_failure_is_a_500_with_the_request_id_only(
        client: TestClient, monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture, tmp_path: Path) -> None:
    body = encode_scan(make_scan(64), NPY)
    secret = f"numpy internals at {tmp_path}/numpy/lib/format.py"
    monkeypatch.setattr(npy_format.np, "load", _failing(MemoryError(secret)))
    before = _decoder_failures()
    with caplog.at_level(logging.ERROR):
        resp = client.post("/segment?sensor=ouster-os1-64", content=body,
                           headers={"Content-Type": NPY, "X-Request-ID": "rid-decode-1"})
    msg = assert_error(resp, 500)
    assert msg == "internal error; see the server log (request id rid-decode-1)"
    for leak in (secret, "MemoryError", "npy decoder", str(tmp_path)):
        assert leak not in resp.text
    assert _decoder_failures() == before + 1
    logged = [r for r in caplog.records if "rid-decode-1" in r.getMessage()]
    assert logged and logged[0].exc_info is not None
    assert isinstance(logged[0].exc_info[1], DecoderFailure)
    assert isinstance(logged[0].exc_info[1].__cause__, MemoryError)


def test_over_http_a_malformed_body_is_still_a_400_and_not_counted_as_a_failure(
        client: TestClient) -> None:
    before = _decoder_failures()
    bad = _npy(b"{'descr': '<f4', 'fortran_order': False, 'shape': (1, 4)")
    resp = client.post("/segment", content=bad, headers={"Content-Type": NPY})
    assert_error(resp, 400, contains="NPY header is invalid")
    assert _decoder_failures() == before
