"""The registry in app.formats: media types, extensions, files, cross-format identity."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.errors import BadInput, InvalidParameter, UnsupportedMediaType
from app.formats import (
    DEFAULT_FIELDS,
    EXTENSIONS,
    KNOWN_FIELDS,
    MEDIA_TYPES,
    decode_scan,
    encode_scan,
    format_for_media_type,
    media_type_for_path,
    read_labels,
    read_scan,
    write_scan,
)
from tests.formats.helpers import assert_same_points, make_scan


def test_public_tables() -> None:
    assert MEDIA_TYPES == {
        "application/octet-stream": "kitti",
        "application/x-npy": "npy",
        "application/x-ply": "ply",
        "application/x-pcd": "pcd",
    }
    assert EXTENSIONS == {".bin": "kitti", ".npy": "npy", ".ply": "ply", ".pcd": "pcd"}
    assert DEFAULT_FIELDS == ("x", "y", "z", "intensity")
    expected = "x y z intensity ring time t timestamp reflectivity ambient range label _"
    assert frozenset(expected.split()) == KNOWN_FIELDS


@pytest.mark.parametrize(
    ("media_type", "fmt"),
    [
        ("application/octet-stream", "kitti"),
        ("application/octet-stream; charset=x", "kitti"),
        (" Application/X-PLY ; foo=bar", "ply"),
        ("application/npy", "npy"),
        ("application/x-pcd", "pcd"),
    ],
)
def test_media_types_with_parameters_and_aliases(media_type: str, fmt: str) -> None:
    assert format_for_media_type(media_type) == fmt


@pytest.mark.parametrize("media_type", ["text/plain", "application/json", "", ";charset=x"])
def test_wrong_media_type(media_type: str) -> None:
    with pytest.raises(UnsupportedMediaType, match="application/x-npy, application/x-ply"):
        decode_scan(encode_scan(make_scan(5), "application/octet-stream"), media_type)


def test_body_in_another_format_than_declared_is_bad_input() -> None:
    body = encode_scan(make_scan(5), "application/x-ply")
    with pytest.raises(BadInput):
        decode_scan(body, "application/x-pcd")
    with pytest.raises(BadInput):
        decode_scan(body, "application/x-npy")


def test_media_type_for_path() -> None:
    assert media_type_for_path("scan.PLY") == "application/x-ply"
    assert media_type_for_path(Path("a/b.npy")) == "application/x-npy"
    assert media_type_for_path("sweep.pcd.bin") == "application/octet-stream"
    assert media_type_for_path("cloud.pcd") == "application/x-pcd"
    with pytest.raises(UnsupportedMediaType, match=r"'scan.txt'.*\.bin, \.npy, \.ply, \.pcd"):
        media_type_for_path("scan.txt")


def test_ascii_is_only_for_ply() -> None:
    scan = make_scan(5)
    for media_type in ("application/octet-stream", "application/x-npy", "application/x-pcd"):
        with pytest.raises(InvalidParameter, match="ascii output is only available for PLY"):
            encode_scan(scan, media_type, ascii=True)


def test_same_scan_in_every_format_decodes_identically(tmp_path: Path) -> None:
    scan = make_scan(500)
    decoded = {}
    for ext in (".bin", ".npy", ".ply", ".pcd"):
        path = tmp_path / f"scan{ext}"
        write_scan(path, scan)
        decoded[ext] = read_scan(path)
    ascii_path = tmp_path / "ascii.ply"
    write_scan(ascii_path, scan, ascii=True)
    decoded["ascii.ply"] = read_scan(ascii_path)
    for name, other in decoded.items():
        assert len(other) == 500, name
        assert_same_points(other, decoded[".bin"])
        assert_same_points(other, scan)


def test_real_rellis_scan_round_trips_through_every_format(
    rellis_os1: tuple[Path, Path], tmp_path: Path
) -> None:
    original = read_scan(rellis_os1[0])
    assert len(original) == 131_072
    for ext, ascii in (
        (".bin", False),
        (".npy", False),
        (".ply", False),
        (".ply", True),
        (".pcd", False),
    ):
        path = tmp_path / f"rellis{'_ascii' if ascii else ''}{ext}"
        write_scan(path, original, ascii=ascii)
        assert_same_points(read_scan(path), original)
    # The .bin we write is byte-identical to the file we read.
    assert (tmp_path / "rellis.bin").read_bytes() == rellis_os1[0].read_bytes()


def test_fields_are_ignored_by_self_describing_formats() -> None:
    scan = make_scan(8)
    body = encode_scan(scan, "application/x-ply")
    assert_same_points(decode_scan(body, "application/x-ply", fields="x,y,z,intensity,ring"), scan)


def test_read_scan_missing_file(tmp_path: Path) -> None:
    with pytest.raises(BadInput, match="no such file"):
        read_scan(tmp_path / "nothing.bin")


def test_read_scan_unknown_extension(tmp_path: Path) -> None:
    path = tmp_path / "scan.xyz"
    path.write_bytes(b"\0" * 16)
    with pytest.raises(UnsupportedMediaType, match="from its extension"):
        read_scan(path)


def test_read_scan_directory(tmp_path: Path) -> None:
    (tmp_path / "dir.bin").mkdir()
    with pytest.raises(BadInput, match=r"scan file .*dir.bin is a folder; pass a file"):
        read_scan(tmp_path / "dir.bin")


def test_special_files_are_refused_before_they_are_opened(tmp_path: Path) -> None:
    """/dev/zero was read until memory ran out (MemoryError, exit 1); a FIFO without a
    writer blocked the CLI for good (audit)."""
    import os

    zero = tmp_path / "zero.bin"
    zero.symlink_to("/dev/zero")
    with pytest.raises(BadInput, match="is not a regular file"):
        read_scan(zero)
    fifo = tmp_path / "fifo.bin"
    os.mkfifo(fifo)
    with pytest.raises(BadInput, match="is not a regular file"):
        read_scan(fifo)  # returns at once: the FIFO is never opened
    with pytest.raises(BadInput, match=r"label file .* is not a regular file"):
        read_labels(fifo)


def test_a_file_larger_than_any_scan_is_refused_unread(tmp_path: Path) -> None:
    from app.errors import PayloadTooLarge
    from app.formats._common import read_file

    big = tmp_path / "big.bin"
    with big.open("wb") as f:
        f.truncate(2 << 20)  # sparse: nothing is written
    with pytest.raises(PayloadTooLarge, match="larger than 1 MiB"):
        read_file(big, "scan file", max_bytes=1 << 20)
    assert len(read_file(big, "scan file", max_bytes=2 << 20)) == 2 << 20


def test_write_scan_to_an_impossible_path(tmp_path: Path) -> None:
    with pytest.raises(InvalidParameter, match="cannot write scan"):
        write_scan(tmp_path / "missing" / "scan.bin", make_scan(3))


def test_non_finite_values_are_data_in_every_format() -> None:
    scan = make_scan(10)
    for media_type in MEDIA_TYPES:
        again = decode_scan(encode_scan(scan, media_type), media_type)
        assert np.isnan(again.xyz[1, 0]) and np.isinf(again.intensity[2])
        assert again.xyz[3, 2] == np.float32(1e30)


@pytest.mark.parametrize("media_type", ["application/x-npy", "application/x-ply",
                                        "application/x-pcd"])
def test_a_row_of_blank_bytes_after_the_declared_points_is_a_row(media_type: str) -> None:
    """Up to 4,096 bytes of whitespace were allowed after binary data (for a final newline):
    a header one point short, followed by a row whose bytes are spaces (float32 1.4e-19),
    lost that point silently (audit). A final newline is still fine."""
    body = encode_scan(make_scan(9), media_type)
    row = b" " * 16  # x, y, z, intensity float32
    with pytest.raises(BadInput, match="bytes after the"):
        decode_scan(body + row, media_type)
    assert len(decode_scan(body + b"\n", media_type)) == 9
