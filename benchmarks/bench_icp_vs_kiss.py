"""The `icp` pipeline against KISS-ICP on the same scans, in one run.

    .venv/bin/python benchmarks/bench_icp_vs_kiss.py [--input KITTI_ROOT --sequence 00] [--repeat 3]

Prints frames/s of both and the ratio, for the whole cold pipeline (reading, caching, ICP,
integration, metrics) and for the ICP stage alone, plus each method's per-pair motion and its error
against the ground truth. KISS-ICP is timed from reading the .bin files to its pose, as its own
pipeline does. The best of --repeat passes counts, for both.
"""

from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

import inaf_batch
from inaf_batch.evaluation.peers import kiss_icp_poses
from inaf_batch.geometry import se3
from inaf_batch.sources.base import FrameSelection
from inaf_batch.sources.kitti import KittiSource, read_bin

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_INPUT = ROOT / "tests/data/kitti_real_00_f01-10"


def run_ours(input_path: Path, sequence: str, frames: str | None) -> tuple[float, float, np.ndarray]:
    """(seconds of a cold run of the whole pipeline, seconds of the icp_qe stage run alone on
    cached scans, poses in the ground truth's frame)."""
    with tempfile.TemporaryDirectory() as tmp:
        options = dict(sequence=sequence, frames=frames, pipeline="icp", out=Path(tmp) / "out")
        started = time.perf_counter()
        inaf_batch.run(input_path, cache_dir=Path(tmp) / "cold", **options)
        total = time.perf_counter() - started
        poses = np.loadtxt(Path(tmp) / "out" / "trajectory_kitti.txt").reshape(-1, 3, 4)
        inaf_batch.run(input_path, cache_dir=Path(tmp) / "warm", until="ingest", **options)
        warm = inaf_batch.run(input_path, cache_dir=Path(tmp) / "warm", until="icp_qe", **options)
        icp_seconds = next(r.seconds for r in warm.records if r.name == "icp_qe")
    return total, icp_seconds, poses


def run_kiss(bins: list[Path]) -> tuple[float, np.ndarray]:
    """Seconds from reading the first .bin to the last pose, and the poses."""
    started = time.perf_counter()
    poses = kiss_icp_poses(read_bin(path) for path in bins)
    return time.perf_counter() - started, poses


def to_4x4(lines: np.ndarray) -> np.ndarray:
    poses = np.tile(np.eye(4), (len(lines), 1, 1))
    poses[:, :3, :] = lines
    return poses


def pair_errors(est: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair translation error (m) and the estimated step length (m)."""
    rel_est = se3.relative_poses(est)[1:]
    rel_gt = se3.relative_poses(gt)[1:]
    error = se3.inverse(rel_est) @ rel_gt
    return np.linalg.norm(error[:, :3, 3], axis=1), np.linalg.norm(rel_est[:, :3, 3], axis=1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--input", type=Path, default=DEFAULT_INPUT)
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--frames")
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()

    source = KittiSource(args.input, args.sequence, FrameSelection.parse(args.frames))
    frames = len(source.frame_ids)
    ours = [run_ours(args.input, args.sequence, args.frames) for _ in range(args.repeat)]
    kiss = [run_kiss(source.bins) for _ in range(args.repeat)]
    pipeline_s = min(o[0] for o in ours)
    icp_s = min(o[1] for o in ours)
    kiss_s = min(k[0] for k in kiss)
    our_poses = to_4x4(ours[0][2])
    # KISS-ICP's poses are in the LiDAR frame of its first scan: move them into the ground truth's.
    from inaf_batch.geometry.frames import sensor_to_reference

    gt = source.gt_poses
    kiss_poses = sensor_to_reference(kiss[0][1], source.sensor_to_gt, None if gt is None else gt[0])

    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"scans: {args.input} sequence {args.sequence}, {frames} frames, best of {args.repeat}")
    print(f"{'':32}{'frames/s':>10}{'ratio to KISS-ICP':>20}")
    print(f"{'KISS-ICP 1.3.0 (read + register)':32}{frames / kiss_s:10.1f}{1.0:20.2f}")
    print(f"{'icp pipeline, cold (all stages)':32}{frames / pipeline_s:10.1f}{kiss_s / pipeline_s:20.2f}")
    print(f"{'icp_qe stage on cached scans':32}{frames / icp_s:10.1f}{kiss_s / icp_s:20.2f}")
    ours_step = np.linalg.norm(se3.relative_poses(our_poses)[1:, :3, 3], axis=1)
    kiss_step = np.linalg.norm(se3.relative_poses(kiss_poses)[1:, :3, 3], axis=1)
    between = se3.inverse(se3.relative_poses(our_poses)[1:]) @ se3.relative_poses(kiss_poses)[1:]
    print(f"per-pair step, ours:     {np.array2string(ours_step, precision=3)}")
    print(f"per-pair step, KISS-ICP: {np.array2string(kiss_step, precision=3)}")
    print(f"ours vs KISS-ICP per pair: mean {np.linalg.norm(between[:, :3, 3], axis=1).mean() * 100:.2f} cm, max {np.linalg.norm(between[:, :3, 3], axis=1).max() * 100:.2f} cm")
    if gt is not None:
        ours_err, _ = pair_errors(our_poses, gt)
        kiss_err, _ = pair_errors(kiss_poses, gt)
        print(f"per-pair error against the ground truth: ours {ours_err.mean():.3f} m, KISS-ICP {kiss_err.mean():.3f} m (mean over {len(ours_err)} pairs)")


if __name__ == "__main__":
    main()
