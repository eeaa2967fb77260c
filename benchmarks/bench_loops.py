"""Loop detection cost per frame: Scan Context descriptor, ring-key search and column-shift
re-ranking over a growing database, on real KITTI HDL-64 scans (goal: at least 10 Hz; PyICP-SLAM's
Python Scan Context runs at 1-2 Hz); and its two parts alone: one descriptor of a real scan (goal:
under 50 ms) and one column-shift distance (goal: under 1 ms).

    .venv/bin/python benchmarks/bench_loops.py [--frames 1000]

The ten real scans of tests/data, each added many times turned by a random yaw and shifted, so
the database grows to --frames entries.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from inaf_batch.backend.scan_context import ScanContextConfig, ScanContextDatabase, descriptor, distance
from inaf_batch.backend.verify import yaw_matrix
from inaf_batch.sources.kitti import read_bin

REAL = Path(__file__).resolve().parent.parent / "tests/data/kitti_real_00_f01-10/sequences/00/velodyne"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    args = parser.parse_args()
    scans = [read_bin(p) for p in sorted(REAL.glob("*.bin"))]
    rng = np.random.default_rng(0)
    database = ScanContextDatabase(ScanContextConfig())
    spent = 0.0
    for frame in range(args.frames):
        pose = yaw_matrix(rng.uniform(-np.pi, np.pi))
        pose[:2, 3] = rng.normal(0, 2, 2)
        scan = scans[frame % len(scans)].copy()
        scan[:, :3] = scan[:, :3] @ pose[:3, :3].T + pose[:3, 3]
        started = time.perf_counter()
        database.add(frame, scan)
        spent += time.perf_counter() - started
    print(f"Scan Context over {args.frames} frames of ~{np.mean([len(s) for s in scans]):,.0f} points: "
          f"{1000 * spent / args.frames:.2f} ms a frame, {args.frames / spent:.0f} Hz (goal >= 10 Hz)")
    print(f"descriptor of a real scan: {1000 * _seconds_each(lambda: [descriptor(s) for s in scans], len(scans)):.2f} ms (goal < 50 ms)")
    a, b = rng.uniform(0, 5, (2, 20, 60)).astype(np.float32)
    print(f"column-shift distance of two 20 x 60 descriptors: {1e6 * _seconds_each(lambda: distance(a, b), 1):.0f} us (goal < 1 ms)")


def _seconds_each(work, items: int, repeats: int = 20) -> float:
    """Seconds an item, the best of ``repeats`` timed calls after one warm-up (the least disturbed)."""
    work()
    best = float("inf")
    for _ in range(repeats):
        started = time.perf_counter()
        work()
        best = min(best, time.perf_counter() - started)
    return best / items


if __name__ == "__main__":
    main()
