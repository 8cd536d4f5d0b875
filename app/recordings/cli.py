"""The recording half of ``lidarseg segment`` and the ``lidarseg profiles`` command.

``lidarseg segment REC --out DIR [--sensor NAME] [--meta META.json] [--topic T] [--url URL]
[--write-bag OUT]`` labels every scan of a recording (:mod:`app.recordings`) into
``DIR/NNNNNN.label`` (recording order, one label per pixel of an Ouster frame, row-major
[beam, column] as ouster-sdk's ``XYZLut`` lays it out, staggered; or one per PointCloud2 point),
shows a progress bar on stderr and prints a JSON summary on stdout.

Without ``--sensor`` the profile is the one whose layout matches the recording's sensor
metadata (beam count and elevations, as routing compares them); a recording without metadata
(PointCloud2) is routed scan by scan from its structure. No match: exit 2 saying how to
register the sensor.

``lidarseg profiles create NAME --from BASE (--ouster-metadata F | --velodyne-calibration F)
[--pair REF_SCAN REF_LABELS NEW_SCAN NEW_LABELS]...`` registers a sensor
(:meth:`app.service.LidarSegService.create_profile`); ``F`` for Ouster may also be a ``.osf``
or a bag, whose embedded metadata is used; with ``--pair`` its Q(r) is fitted on the pairs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.errors import BadInput, InvalidParameter
from app.recordings import RecordedScan, Recording, open_recording
from app.sensors.layout import BeamLayout

SUMMARY_COUNTS_KEY = "label_counts"


def matching_profiles(layout: BeamLayout, profiles: dict[str, Any]) -> list[str]:
    """Names of the profiles whose layout matches the recording's sensor ``layout``.

    Rows are compared as routing does (beam count, per-row elevations); the serial number
    decides between several matches (a profile registered from this very unit first).
    """
    from app.sensors.known import layout_of
    from app.sensors.layout import compare_rows

    found = []
    for name, prof in profiles.items():
        lay = layout_of(name, prof.layout)
        if lay is None or lay.family != layout.family:
            continue
        if compare_rows(layout.row_elevations(), lay).ok:
            found.append((0 if layout.serial and lay.serial == layout.serial else 1, name))
    return [n for _, n in sorted(found)]


def _how_to_register(rec: Recording, path: Path) -> str:
    src = "META.json" if rec.kind == "pcap" else str(path)
    what = rec.layout.describe() if rec.layout else "unknown"
    return (f"no profile matches the recording's sensor ({what}); "
            f"register it with: lidarseg profiles create NAME --from ouster-os1-64 "
            f"--ouster-metadata {src}, then pass --sensor NAME")


class _Labeller:
    """Labels one scan in-process or through a server."""

    def __init__(self, args: argparse.Namespace) -> None:
        from app.profiles import EgoBox

        self.ego_box_text: str | None = args.ego_box
        self.ego_box = EgoBox.from_option(args.ego_box)
        self.url = args.url
        self.client: Any = None
        self.svc: Any = None
        if args.url:
            from app.client import LidarSegClient

            self.client = LidarSegClient(args.url, timeout=args.timeout)
        else:
            from app.cli import _service

            self.svc = _service(args.store)

    def profiles(self) -> dict[str, Any]:
        """name -> SensorProfile of the serving profiles (from the server with --url)."""
        from app.profiles import SensorProfile

        if self.svc is not None:
            return {n: s.profile for n, s in self.svc.registry.serving().items()}
        out = {}
        for entry in self.client.profiles():
            name = entry["name"] if isinstance(entry, dict) else str(entry)
            detail = self.client.profile(name)
            params = detail.get("parameters") if isinstance(detail, dict) else None
            if isinstance(params, dict):
                out[name] = SensorProfile.model_validate(params)
        return out

    def labels(self, rec: RecordedScan, sensor: str | None) -> tuple[np.ndarray, str]:
        """(N,) uint32 labels and the profile that gave them."""
        if self.svc is not None:
            result, decision = self.svc.segment(rec.scan, sensor=sensor, intensity_scale=None,
                                                ego_box=self.ego_box)
            return np.asarray(result.labels, dtype=np.uint32), str(decision.profile)
        import httpx

        from app.cli import _client_error, _Unreachable
        from app.client import LidarSegHTTPError, LidarSegProtocolError

        try:
            resp = self.client.segment(rec.scan, sensor=sensor, ego_box=self.ego_box_text)
        except LidarSegHTTPError as exc:
            raise _client_error(exc) from exc
        except LidarSegProtocolError as exc:
            raise _Unreachable(f"{self.url}: {exc}") from exc
        except httpx.TransportError as exc:
            raise _Unreachable(f"cannot reach the server at {self.url}: {exc}") from exc
        return np.asarray(resp.labels, dtype=np.uint32), str(resp.sensor)

    def close(self) -> None:
        if self.client is not None:
            self.client.close()


def segment_recording(args: argparse.Namespace) -> int:
    """``lidarseg segment REC --out DIR ...`` (see the module docstring)."""
    from app.cli import _bar, output_folder
    from app.formats import write_labels

    path = Path(args.scan)
    if not args.out:
        raise InvalidParameter("segmenting a recording needs --out DIR for the label files")
    rec = open_recording(path, meta=args.meta, topic=args.topic)
    out = output_folder(Path(args.out), "--out",
                        " (a recording is labelled into one .label file per scan there)")
    lab = _Labeller(args)
    writer = None
    try:
        sensor = args.sensor
        if sensor is None and rec.layout is not None:
            names = matching_profiles(rec.layout, lab.profiles())
            if not names:
                raise InvalidParameter(_how_to_register(rec, path))
            sensor = names[0]
        if args.write_bag:
            from app.recordings.bag import PointCloudBagWriter

            writer = PointCloudBagWriter(args.write_bag)
        out.mkdir(parents=True, exist_ok=True)
        bar = _bar(rec.length_hint() or 0, "segment", unit="scan")
        totals: dict[str, int] = {}
        used: dict[str, int] = {}
        shapes: set[tuple[int, int] | None] = set()
        incomplete: list[dict[str, int]] = []
        n_scans = points = 0
        t0 = time.perf_counter()
        for item in rec:
            labels, profile = lab.labels(item, sensor)
            write_labels(out / f"{item.index:06d}.label", labels)
            if writer is not None:
                writer.write(item, labels)
            ids, counts = np.unique(labels, return_counts=True)
            for i, c in zip(ids, counts, strict=True):
                totals[str(int(i))] = totals.get(str(int(i)), 0) + int(c)
            used[profile] = used.get(profile, 0) + 1
            shapes.add(item.shape)
            if not item.complete and item.columns is not None:
                incomplete.append({"index": item.index, "columns": item.columns[0],
                                   "of": item.columns[1]})
            n_scans += 1
            points += labels.size
            bar.update(1)
        bar.close()
        if n_scans == 0:
            raise BadInput(f"{path.name} holds no scan")
        elapsed = time.perf_counter() - t0
        summary = {
            "recording": str(path), "kind": rec.kind, "topic": rec.topic,
            "scans": n_scans, "points": points,
            "profile": sensor if sensor is not None else (next(iter(used)) if len(used) == 1
                                                          else used),
            "profiles": used,
            "sensor": rec.layout.describe() if rec.layout is not None else None,
            "intensity_channel": rec.layout.intensity_channel if rec.layout else None,
            "shape": [list(s) if s else None for s in sorted(shapes, key=str)],
            "labels": str(out), "bag": str(args.write_bag) if args.write_bag else None,
            "seconds": round(elapsed, 3),
            # Frames with columns missing (labelled, their missing pixels 0): not whole scans.
            "incomplete_scans": incomplete,
            SUMMARY_COUNTS_KEY: dict(sorted(totals.items(), key=lambda kv: int(kv[0]))),
        }
        print(json.dumps(summary))
        return 0
    finally:
        if writer is not None:
            writer.close()
        lab.close()


def _metadata_from(path: Path) -> str:
    """The Ouster metadata JSON text of ``path``: a .json as it is, or a recording's own."""
    if path.suffix.lower() == ".json":
        return path.read_text(encoding="utf-8", errors="replace")
    rec = open_recording(path)
    if rec.metadata_json is None:
        raise BadInput(f"{path.name} carries no Ouster metadata")
    return rec.metadata_json


def cmd_profiles(args: argparse.Namespace) -> int:
    """``lidarseg profiles create|list``."""
    from app.cli import _service

    svc = _service(args.store)
    if args.profiles_cmd == "list":
        print(json.dumps({"profiles": svc.profiles_summary()}, indent=2))
        return 0
    src = Path(args.ouster_metadata or args.velodyne_calibration)
    if not src.is_file():
        raise BadInput(f"no such file: {src}")
    pairs = []
    if args.pair:
        from app.fitting.build_store import load_q_sets

        # Read (and label counts checked) before anything is registered.
        pairs = load_q_sets(*(list(col) for col in zip(*args.pair, strict=True)))
    if args.ouster_metadata:
        result = svc.create_profile(args.name, args.base, ouster_metadata=_metadata_from(src),
                                    pairs=pairs)
    else:
        result = svc.create_profile(args.name, args.base, velodyne_calibration=src.read_bytes(),
                                    pairs=pairs)
    lay = result["layout"]
    print(f"created profile {args.name} version {result['version']} (active) from "
          f"{args.base} version {result['base_version']}: {lay['model']}, {lay['beams']} beams, "
          f"intensity from {lay['intensity_channel']}, Q(r) "
          f"{'fitted on the pairs' if pairs else 'default'}", file=sys.stderr)
    print(json.dumps(result, indent=2, default=float))
    return 0


def add_recording_arguments(s: argparse.ArgumentParser) -> None:
    """The recording options of ``lidarseg segment``."""
    s.add_argument("--meta", metavar="META.json",
                   help="the sensor's metadata JSON of an Ouster pcap (or to override a bag's)")
    s.add_argument("--topic", help="the bag topic to read (ouster_ros lidar packets or "
                   "sensor_msgs/PointCloud2; default: the only lidar topic)")
    s.add_argument("--write-bag", metavar="OUT",
                   help="also write the labelled scans as PointCloud2 with a 'label' field "
                   "(OUT.bag: ROS 1; otherwise a ROS 2 bag folder)")


def add_profiles_parser(sub: Any) -> None:
    """``lidarseg profiles ...`` subcommands."""
    s = sub.add_parser("profiles", help="list profiles or register a sensor")
    ps = s.add_subparsers(dest="profiles_cmd", required=True)
    c = ps.add_parser("create", help="register a sensor: a new profile inheriting BASE's models")
    c.add_argument("name")
    c.add_argument("--from", dest="base", required=True, metavar="BASE",
                   help="the profile whose models the new one inherits")
    g = c.add_mutually_exclusive_group(required=True)
    g.add_argument("--ouster-metadata", metavar="FILE",
                   help="the sensor's metadata JSON (or an .osf / bag carrying it)")
    g.add_argument("--velodyne-calibration", metavar="FILE.yaml",
                   help="the ROS velodyne driver's calibration YAML")
    c.add_argument("--pair", nargs=4, action="append", default=[],
                   metavar=("REF_SCAN", "REF_LABELS", "NEW_SCAN", "NEW_LABELS"),
                   help="labelled scans of one scene by the reference sensor (BASE's reference "
                   "profile, or BASE) and by the new sensor, RELLIS-3D ids; repeatable. Q(r) "
                   "is fitted on them instead of the default")
    c.add_argument("--store", default=None)
    c.set_defaults(func=cmd_profiles)
    ls = ps.add_parser("list", help="the profiles of the store")
    ls.add_argument("--store", default=None)
    ls.set_defaults(func=cmd_profiles)
