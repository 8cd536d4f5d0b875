"""Recordings from the CLI: every shared Ouster recording, PointCloud2 bags, registration."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.cli import main
from app.errors import BadInput
from app.recordings import RecordedScan, open_recording
from app.recordings.bag import PointCloudBagWriter
from app.scan import Scan
from tests.conftest import DATA_DIR, RELLIS_VLP_SCAN, REPO, require

REC = DATA_DIR / "ouster-sdk" / "recordings"
OS1_128_META = REC / "OS-1-128_v2.3.0_1024x10.json"
#: (recording, metadata or None (inside), scans, H, W)
RECORDINGS = [
    ("OS-0-32-U1_v2.2.0_1024x10.pcap", "OS-0-32-U1_v2.2.0_1024x10.json", 1, 32, 1024),
    ("OS-0-128-U1_v2.3.0_1024x10.pcap", "OS-0-128-U1_v2.3.0_1024x10.json", 1, 128, 1024),
    ("OS-1-32-G_v2.1.1_1024x10.pcap", "OS-1-32-G_v2.1.1_1024x10.json", 1, 32, 1024),
    ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json", 3, 128, 1024),
    ("OS-2-32-U0_v2.0.0_1024x10.pcap", "OS-2-32-U0_v2.0.0_1024x10.json", 1, 32, 1024),
    ("OS-2-128-U1_v2.3.0_1024x10.pcap", "OS-2-128-U1_v2.3.0_1024x10.json", 1, 128, 1024),
    ("OS-0-128_v3.0.1_1024x10_20241017_141645.osf", None, 3, 128, 1024),
    ("512x10_raw.bag", None, 1, 128, 512),
]


@pytest.fixture
def store(tmp_path: Path) -> Path:
    return Path(shutil.copytree(REPO / "model_store", tmp_path / "store"))


def _digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file() and p.name != ".lock":
            h.update(str(p.relative_to(root)).encode() + p.read_bytes())
    return h.hexdigest()


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize(("name", "meta", "scans", "h", "w"), RECORDINGS)
def test_every_recording_segments(
    capsys: pytest.CaptureFixture[str], store: Path,
    tmp_path: Path, name: str, meta: str | None, scans: int, h: int, w: int,
) -> None:
    require(REC / name)
    source = REC / (meta or name)  # an .osf / bag carries its own metadata
    code, _, err = _run(capsys, "profiles", "create", "new-sensor", "--from", "ouster-os1-64",
                        "--ouster-metadata", str(source), "--store", str(store))
    assert code == 0, err
    out_dir = tmp_path / "labels"
    args = ["segment", str(REC / name), "--out", str(out_dir), "--store", str(store)]
    if meta:
        args += ["--meta", str(REC / meta)]
    code, out, err = _run(capsys, *args)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["scans"] == scans and summary["profile"] == "new-sensor"
    files = sorted(out_dir.glob("*.label"))
    assert [f.name for f in files] == [f"{i:06d}.label" for i in range(scans)]
    for f in files:
        labels = np.fromfile(f, dtype="<u4")
        assert labels.size == h * w
    # Label 0 exactly where the pixel has no return (RANGE 0), for the last scan.
    rec = open_recording(REC / name, meta=REC / meta if meta else None)
    last = list(rec)[-1].scan
    no_return = ~np.any(last.xyz != 0, axis=1)
    assert not np.fromfile(files[-1], dtype="<u4")[no_return].any()


def test_os1_128_registered_over_http_then_its_pcap(capsys: pytest.CaptureFixture[str],
                                                    store: Path, tmp_path: Path) -> None:
    """POST /profiles from the OS1-128 metadata, then the OS1-128 pcap picks that profile."""
    from fastapi.testclient import TestClient

    from app.main import create_app
    from tests.api.helpers import TOKEN, make_settings

    require(OS1_128_META)
    body = {"name": "os1-128-lab", "from": "ouster-os1-64",
            "ouster_metadata": json.loads(OS1_128_META.read_text())}
    auth = {"Authorization": f"Bearer {TOKEN}"}
    with TestClient(create_app(make_settings(store))) as client:
        assert client.post("/profiles", json=body).status_code in (401, 403)
        resp = client.post("/profiles", json=body, headers=auth)
        assert resp.status_code == 201, resp.text
        doc = resp.json()
        assert (doc["sensor"], doc["version"]) == ("os1-128-lab", 1)
        assert doc["report"]["fitted"] == [] and doc["layout"]["beams"] == 128
        assert doc["layout"]["intensity_channel"] == "REFLECTIVITY"
        assert client.post("/profiles", json=body, headers=auth).status_code == 409
        before = _digest(store)
        bad = dict(body, name="broken", ouster_metadata={"beam_intrinsics": {}})
        resp = client.post("/profiles", json=bad, headers=auth)
        assert resp.status_code == 422 and set(resp.json()) == {"error"}
        resp = client.post("/profiles", content=b'{"name": "x", "from', headers=auth)
        assert resp.status_code == 400 and "not valid JSON" in resp.json()["error"]
        deep = (b'{"name": "deep", "from": "ouster-os1-64", "ouster_metadata": {"a": '
                + b"[" * 2000 + b"]" * 2000 + b"}}")  # a RecursionError in json: once a 500
        resp = client.post("/profiles", content=deep, headers=auth)
        assert resp.status_code == 422 and "nests more than" in resp.json()["error"]
        assert _digest(store) == before
        assert client.get("/profiles/os1-128-lab").json()["active"] == 1
    code, out, err = _run(capsys, "segment", str(REC / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"),
                          "--meta", str(OS1_128_META), "--out", str(tmp_path / "l"),
                          "--store", str(store))
    assert code == 0, err
    assert json.loads(out)["profile"] == "os1-128-lab"


def test_bad_input_exits_2_and_leaves_the_store(capsys: pytest.CaptureFixture[str],
                                                store: Path, tmp_path: Path) -> None:
    require(REC, DATA_DIR / "velodyne-calibration")
    before = _digest(store)
    lone = tmp_path / "alone.pcap"  # a pcap without its metadata
    shutil.copy(REC / "OS-1-32-G_v2.1.1_1024x10.pcap", lone)
    code, _, err = _run(capsys, "segment", str(lone), "--out", str(tmp_path / "o"),
                        "--store", str(store))
    assert code == 2 and "--meta" in err and "Traceback" not in err
    # No profile for this sensor yet: exit 2 saying how to create one.
    code, _, err = _run(capsys, "segment", str(REC / "OS-1-32-G_v2.1.1_1024x10.pcap"), "--meta",
                        str(REC / "OS-1-32-G_v2.1.1_1024x10.json"), "--out",
                        str(tmp_path / "o"), "--store", str(store))
    assert code == 2 and "lidarseg profiles create" in err
    truncated = tmp_path / "t.json"
    truncated.write_text(OS1_128_META.read_text()[:2000])
    three = tmp_path / "three.yaml"
    import yaml

    doc = yaml.safe_load((DATA_DIR / "velodyne-calibration" / "32db.yaml").read_text())
    doc["lasers"], doc["num_lasers"] = doc["lasers"][:3], 3
    three.write_text(yaml.safe_dump(doc))
    malformed = sorted((DATA_DIR / "ouster-sdk" / "metadata-malformed").glob("*.json"))
    cases = [("--ouster-metadata", truncated), ("--velodyne-calibration", three)] + [
        ("--ouster-metadata", m) for m in malformed if "incomplete_data_format" not in m.name]
    for flag, path in cases:
        code, _, err = _run(capsys, "profiles", "create", "bad", "--from", "ouster-os1-64"
                            if flag == "--ouster-metadata" else "velodyne-vlp32c", flag,
                            str(path), "--store", str(store))
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and lines[0].startswith("lidarseg: error:"), err
    assert _digest(store) == before


@pytest.mark.parametrize("out", ["{file}", "{file}/sub"])
def test_an_out_that_cannot_be_a_folder_is_exit_2_before_any_scan(
    capsys: pytest.CaptureFixture[str], store: Path, tmp_path: Path, out: str
) -> None:
    """The check ``segment FOLDER --out`` and ``fit --report`` share (app.cli.output_folder):
    a path under a file was an internal error (NotADirectoryError) after the first scan."""
    pcap = REC / "OS-1-32-G_v2.1.1_1024x10.pcap"
    require(pcap)
    a_file = tmp_path / "labels.txt"
    a_file.write_text("")
    target = out.format(file=a_file)
    code, _, err = _run(capsys, "segment", str(pcap), "--meta",
                        str(REC / "OS-1-32-G_v2.1.1_1024x10.json"), "--sensor", "ouster-os1-64",
                        "--out", target, "--store", str(store))
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"lidarseg: error: --out {target}")


def _segment_new_sensor(capsys: pytest.CaptureFixture[str], store: Path, out_dir: Path,
                        recording: Path, meta: Path | None) -> dict[str, Any]:
    """``profiles create`` from the recording's metadata, then ``segment`` it: the summary."""
    code, _, err = _run(capsys, "profiles", "create", "new-sensor", "--from", "ouster-os1-64",
                        "--ouster-metadata", str(meta or recording), "--store", str(store))
    assert code == 0, err
    args = ["segment", str(recording), "--out", str(out_dir), "--store", str(store)]
    code, out, err = _run(capsys, *args, *(["--meta", str(meta)] if meta else []))
    assert code == 0, err
    summary: dict[str, Any] = json.loads(out)
    return summary


def test_a_frame_cut_mid_rotation_is_reported(capsys: pytest.CaptureFixture[str],
                                              store: Path, tmp_path: Path) -> None:
    """The real OSF starts mid-rotation: its first frame has 384 of its 1,024 columns. It was
    summarised as a whole scan; now it is listed, and its missing columns are labelled 0."""
    osf = REC / "OS-0-128_v3.0.1_1024x10_20241017_141645.osf"
    require(osf)
    summary = _segment_new_sensor(capsys, store, tmp_path / "labels", osf, None)
    assert summary["scans"] == 3
    assert summary["incomplete_scans"] == [{"index": 0, "columns": 384, "of": 1024}]
    labels = np.fromfile(tmp_path / "labels" / "000000.label", dtype="<u4").reshape(128, 1024)
    arrived = np.flatnonzero(labels.any(axis=0))
    assert 0 < arrived.size <= 384  # labels only in the columns that arrived


def test_a_truncated_pcap_reports_its_last_frame(capsys: pytest.CaptureFixture[str],
                                                 store: Path, tmp_path: Path) -> None:
    """A pcap cut mid-frame (a capture stopped, a copy cut short) ends in a partial frame."""
    name, meta = "OS-1-32-G_v2.1.1_1024x10.pcap", REC / "OS-1-32-G_v2.1.1_1024x10.json"
    require(REC / name)
    cut = tmp_path / "cut.pcap"
    cut.write_bytes((REC / name).read_bytes()[:200_000])  # about half of its one frame
    whole = _segment_new_sensor(capsys, store, tmp_path / "whole", REC / name, meta)
    assert whole["incomplete_scans"] == []
    shutil.rmtree(store / "new-sensor")
    summary = _segment_new_sensor(capsys, store, tmp_path / "labels", cut, meta)
    [partial] = summary["incomplete_scans"]
    assert partial["index"] == 0 and partial["of"] == 1024 and 0 < partial["columns"] < 1024


def _pointcloud_bag(path: Path, scans: list[Scan]) -> None:
    """A PointCloud2 bag written with rosbags (labels 0: only the points matter here)."""
    with PointCloudBagWriter(path, topic="/velodyne_points") as w:
        for i, s in enumerate(scans):
            w.write(RecordedScan(i, s, None, i * 100_000_000, "velodyne"),
                    np.zeros(len(s), np.uint32))


@pytest.mark.parametrize("suffix", [".bag", "_ros2"])
def test_pointcloud2_bags(capsys: pytest.CaptureFixture[str],
                          store: Path, tmp_path: Path, suffix: str) -> None:
    """PointCloud2 bags of the real VLP-32C scan: routed, one label per point, --write-bag."""
    require(RELLIS_VLP_SCAN)
    a = np.fromfile(RELLIS_VLP_SCAN, dtype="<f4").reshape(-1, 4)
    scan = Scan(a[:, :3], a[:, 3])
    half = Scan(a[::2, :3], a[::2, 3])
    bag = tmp_path / f"in{suffix}"
    _pointcloud_bag(bag, [scan, half])
    out_bag = tmp_path / f"out{suffix}"
    code, out, err = _run(capsys, "segment", str(bag), "--out", str(tmp_path / "l"),
                          "--store", str(store), "--write-bag", str(out_bag))
    assert code == 0, err
    summary = json.loads(out)
    assert summary["scans"] == 2 and summary["profile"] == "velodyne-vlp32c"
    first = np.fromfile(tmp_path / "l" / "000000.label", dtype="<u4")
    assert first.size == len(scan)
    assert np.fromfile(tmp_path / "l" / "000001.label", dtype="<u4").size == len(half)
    # The written bag: same points, a 'label' field equal to the label files.
    items = list(open_recording(out_bag))
    assert len(items) == 2
    np.testing.assert_array_equal(items[0].scan.xyz, scan.xyz)
    from rosbags.highlevel import AnyReader

    with AnyReader([out_bag]) as reader:
        conn = reader.connections[0]
        msg = reader.deserialize(next(reader.messages([conn]))[2], conn.msgtype)
        assert "label" in [f.name for f in msg.fields]
        rec = np.frombuffer(msg.data.tobytes(), dtype=np.dtype(
            {"names": [f.name for f in msg.fields], "offsets": [f.offset for f in msg.fields],
             "formats": ["<f4"] * 4 + ["<u4"], "itemsize": msg.point_step}))
        np.testing.assert_array_equal(rec["label"], first)


def _overwrite(path: Path, offset: int, size: int) -> None:
    """Overwrite ``size`` bytes of ``path`` at ``offset`` with 0xFF (a damaged copy)."""
    data = bytearray(path.read_bytes())
    data[offset:offset + size] = b"\xff" * size
    path.write_bytes(bytes(data))


def test_a_bag_damaged_mid_file_is_exit_2_naming_it(
    capsys: pytest.CaptureFixture[str], store: Path, tmp_path: Path
) -> None:
    """Its index is intact, so it opens; ouster-sdk's bag source then met rosbags' ReaderError
    while reading packets, which was an internal error (exit 1)."""
    good = REC / "512x10_raw.bag"
    require(good)
    code, _, err = _run(capsys, "profiles", "create", "bag512", "--from", "ouster-os1-64",
                        "--ouster-metadata", str(good), "--store", str(store))
    assert code == 0, err
    bad = tmp_path / "ff.bag"
    shutil.copyfile(good, bad)
    _overwrite(bad, bad.stat().st_size // 3, 4096)
    code, _, err = _run(capsys, "segment", str(bad), "--store", str(store), "--sensor", "bag512",
                        "--out", str(tmp_path / "out"))
    errors = [ln for ln in err.splitlines() if "lidarseg:" in ln]
    assert code == 2 and len(errors) == 1, err
    assert "lidarseg: error: rosbags cannot read ff.bag before its first scan:" in errors[0]


def test_a_pointcloud2_bag_damaged_mid_file_names_the_scans_read(
    capsys: pytest.CaptureFixture[str], store: Path, tmp_path: Path
) -> None:
    """The third message's record header is damaged: two scans read, then one sentence."""
    require(RELLIS_VLP_SCAN)
    a = np.fromfile(RELLIS_VLP_SCAN, dtype="<f4").reshape(-1, 4)
    bag = tmp_path / "pc.bag"
    _pointcloud_bag(bag, [Scan(a[:, :3], a[:, 3])] * 4)
    # ROS 1 message data records are the ones with header field op=0x02.
    raw = bag.read_bytes()
    third = [m.start() for m in re.finditer(b"op=\x02", raw)][2]
    _overwrite(bag, third - 8, 48)
    read = []
    with pytest.raises(BadInput, match=r"^rosbags cannot read pc\.bag past its first 2 scans: "):
        for item in open_recording(bag):
            read.append(item.index)
    assert read == [0, 1]
    code, _, err = _run(capsys, "segment", str(bag), "--store", str(store),
                        "--out", str(tmp_path / "out"))
    assert code == 2 and "past its first 2 scans" in err and "internal error" not in err


class _FailsAfterOne:
    """An ouster-sdk source whose reading fails after its first frame set.

    ouster-sdk 1.0 tolerates damaged pcaps (it drops the bad packets) and rejects a damaged
    OSF as a whole (no scans, exit 2 "holds no complete scan"), so no real file makes it raise
    mid-file; its C++ readers would raise RuntimeError, as simulated here on real frames.
    """

    def __init__(self, source: Any) -> None:
        self._source = source
        self.sensor_info = source.sensor_info

    def __iter__(self) -> Iterator[Any]:
        it = iter(self._source)
        yield next(it)
        raise RuntimeError("ERROR: simulated read failure at packet 42\nsecond line")


@pytest.mark.parametrize(("name", "meta"), [
    ("OS-1-128_v2.3.0_1024x10_lb_n3.pcap", "OS-1-128_v2.3.0_1024x10.json"),
    ("OS-0-128_v3.0.1_1024x10_20241017_141645.osf", None),
])
def test_ouster_sdk_failing_mid_file_is_bad_input_naming_it(name: str, meta: str | None) -> None:
    require(REC / name)
    rec = open_recording(REC / name, meta=REC / meta if meta else None)
    rec._source = _FailsAfterOne(rec._source)  # type: ignore[attr-defined]
    read = []
    with pytest.raises(BadInput) as info:
        for item in rec:
            read.append(item.index)
    assert read == [0]
    assert str(info.value) == (f"ouster-sdk cannot read {name} past its first scan: "
                               "simulated read failure at packet 42")
