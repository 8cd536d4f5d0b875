"""Labelled scans for ``make bench-fit``: distinct copies of the real labelled scans, rotated
about z by different angles, written as KITTI ``.bin`` + ``.label`` pairs.

A copy rotated by θ is the scan a sensor mounted θ further round would have taken: the same
returns, labels and order (an organised Ouster scan stays organised), different coordinates,
so its features, row keys and cache entries are its own. Angles are spread over the circle
(copy i of n: 360 i / n + 7 degrees), so no two copies coincide.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: The labelled scans of ``../shared/data`` the copies come from (scan, labels), per profile.
SOURCES = {
    "ouster-os1-64": [("rellis3d/os1/000001.bin", "rellis3d/os1/000001.label")],
    "velodyne-hdl64e": [(f"semantickitti/seq00/00000{i}.bin",
                         f"semantickitti/seq00/00000{i}.label") for i in range(3)],
}


def write_copies(data: Path, out: Path, profile: str, n: int) -> list[Path]:
    """``n`` rotated copies of ``profile``'s labelled scans in ``out`` (emptied first)."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    sources = SOURCES[profile]
    written = []
    for i in range(n):
        scan_rel, label_rel = sources[i % len(sources)]
        pts = np.fromfile(data / scan_rel, dtype=np.float32).reshape(-1, 4)
        theta = np.deg2rad(360.0 * i / n + 7.0)
        c, s = np.cos(theta), np.sin(theta)
        rot = pts.copy()
        rot[:, 0] = c * pts[:, 0] - s * pts[:, 1]
        rot[:, 1] = s * pts[:, 0] + c * pts[:, 1]
        stem = out / f"{i:05d}"
        rot.astype(np.float32).tofile(stem.with_suffix(".bin"))
        shutil.copyfile(data / label_rel, stem.with_suffix(".label"))
        written.append(stem.with_suffix(".bin"))
    return written


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default="../shared/data")
    p.add_argument("--profile", choices=sorted(SOURCES), default="ouster-os1-64")
    p.add_argument("-n", type=int, required=True)
    p.add_argument("out")
    args = p.parse_args(argv)
    write_copies(Path(args.data), Path(args.out), args.profile, args.n)
    print(f"{args.n} copies in {args.out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
