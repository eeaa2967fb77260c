"""Ingest throughput: decoding a long MCAP of KITTI-size clouds.

    .venv/bin/python benchmarks/bench_ingest.py [--frames 1000] [--layout velodyne|xyzi]

Writes an MCAP of `--frames` real KITTI HDL-64 clouds (the ten scans of tests/data, cycled, with
a per-point time and ring from their azimuth and elevation), then times the MCAP source decoding
every cloud, and the ingest stage (decode, drop non-finite points, write the Parquet cache).
Goal: at least 100 frames/s decoding on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import inaf_batch
from inaf_batch.io.drive import DriveScan
from inaf_batch.io.ros_logs import write_mcap
from inaf_batch.sources.kitti import estimate_sweep_channels, read_bin
from inaf_batch.sources.rosbag import McapSource

REAL = Path(__file__).resolve().parent.parent / "tests/data/kitti_real_00_f01-10/sequences/00/velodyne"
EPOCH_S = 1_600_000_000.0


def drive(frames: int):
    scans = [read_bin(p) for p in sorted(REAL.glob("*.bin"))]
    channels = [estimate_sweep_channels(s) for s in scans]
    for i in range(frames):
        k = i % len(scans)
        yield DriveScan(i, EPOCH_S + 0.1 * i, scans[k], channels[k][0], channels[k][1], np.eye(4))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--layout", default="velodyne")
    parser.add_argument("--compression", default="zstd", choices=["zstd", "lz4", "none"], help="of the MCAP's chunks")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "drive.mcap"
        started = time.perf_counter()
        write_mcap(drive(args.frames), path, layout=args.layout, compression=args.compression)
        written = time.perf_counter() - started
        print(f"wrote {args.frames} clouds ({args.layout} layout, {args.compression} chunks, {path.stat().st_size / 1e9:.2f} GB) in {written:.1f} s")

        source = McapSource(path)
        started = time.perf_counter()
        source.validate()
        points = sum(len(scan.points) for scan in source.scans())
        decoded = time.perf_counter() - started
        print(f"MCAP source, index pass + decode every cloud: {args.frames / decoded:.0f} frames/s ({points / args.frames:,.0f} points a cloud)")

        started = time.perf_counter()
        result = inaf_batch.run(path, out=Path(tmp) / "out", cache_dir=Path(tmp) / "cache", until="ingest")
        ingest = time.perf_counter() - started
        print(f"ingest stage (open, decode, Parquet cache): {args.frames / ingest:.0f} frames/s; {result.records[0].rows} rows")


if __name__ == "__main__":
    main()
