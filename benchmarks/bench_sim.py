"""The simulator: speed, realism against the real HDL-64 scans, and odometry on it against real scans.

    .venv/bin/python benchmarks/bench_sim.py [--frames 150] [--seed 1]

1. Seconds to simulate `--frames` frames of kitti:07 (scene building included).
2. Scan statistics of the simulated frames beside the ten real KITTI 00 scans in tests/data:
   points per scan, range percentiles, intensity, ground share, points per elevation band.
3. KISS-ICP (the independent odometry) and our ICP on the simulated drive, per-pair error against
   the exact ground truth; on the real scans, where the ground truth is suspect, the two methods'
   per-pair disagreement beside the simulated drive's.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from inaf_batch.evaluation.peers import kiss_icp_poses
from inaf_batch.geometry import se3
from inaf_batch.registration.icp import ScanToMapOdometry
from inaf_batch.sim import DriveConfig, SimulatedDrive
from inaf_batch.sources.kitti import read_bin

REAL = Path(__file__).resolve().parent.parent / "tests/data/kitti_real_00_f01-10/sequences/00/velodyne"
BANDS_DEG = (-30, -20, -15, -10, -5, -2, 0, 3)
GROUND_Z = -1.73 + 0.25  # KITTI's LiDAR is 1.73 m above the road


def scan_stats(points: np.ndarray) -> dict[str, float]:
    xyz = points[:, :3].astype(np.float64)
    ranges = np.linalg.norm(xyz, axis=1)
    elevation = np.degrees(np.arctan2(xyz[:, 2], np.linalg.norm(xyz[:, :2], axis=1)))
    stats = {"points": float(len(points))}
    for q, value in zip((5, 50, 95), np.percentile(ranges, (5, 50, 95))):
        stats[f"range p{q} (m)"] = float(value)
    stats["intensity mean"] = float(points[:, 3].mean())
    stats["ground share"] = float((xyz[:, 2] < GROUND_Z).mean())
    for low, high, count in zip(BANDS_DEG[:-1], BANDS_DEG[1:], np.histogram(elevation, BANDS_DEG)[0]):
        stats[f"elevation {low}..{high} deg"] = float(count)
    return stats


def pair_errors(est: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair translation (m) and rotation (deg) of inv(rel_est) rel_ref."""
    error = se3.inverse(se3.relative_poses(est)[1:]) @ se3.relative_poses(reference)[1:]
    return np.linalg.norm(error[:, :3, 3], axis=1), np.degrees(se3.geodesic_angle(error[:, :3, :3]))


def ours(scans: list[np.ndarray]) -> np.ndarray:
    odometry = ScanToMapOdometry()
    return np.stack([odometry.register_frame(s[:, :3]).pose for s in scans])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()

    started = time.perf_counter()
    drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(0, args.frames), seed=args.seed))
    sim = list(drive.scans())
    seconds = time.perf_counter() - started
    print(f"## Simulator: {args.frames} frames of kitti:07 (seed {args.seed}) in {seconds:.1f} s ({seconds / args.frames * 1000:.0f} ms a frame, scene building included)\n")

    real = [read_bin(p) for p in sorted(REAL.glob("*.bin"))]
    real_stats = [scan_stats(s) for s in real]
    sim_stats = [scan_stats(s.points) for s in sim[:: max(1, len(sim) // 15)]]
    print("| statistic (median over scans) | real KITTI 00 (10 scans) | simulated kitti:07 |")
    print("| --- | ---: | ---: |")
    for key in real_stats[0]:
        r = np.median([s[key] for s in real_stats])
        m = np.median([s[key] for s in sim_stats])
        fmt = "{:,.0f}" if abs(r) >= 100 else "{:.3f}"
        print(f"| {key} | {fmt.format(r)} | {fmt.format(m)} |")

    gt = np.stack([s.pose for s in sim])
    sim_points = [s.points for s in sim]
    kiss_sim = kiss_icp_poses(sim_points)
    ours_sim = ours(sim_points)
    kiss_real = kiss_icp_poses(real)
    ours_real = ours(real)
    kt, kr = pair_errors(kiss_sim, gt)
    ot, orot = pair_errors(ours_sim, gt)
    dt, dr = pair_errors(ours_real, kiss_real)
    st, sr = pair_errors(ours_sim, kiss_sim)
    print("\n## Odometry per scan pair (median / max)\n")
    print("| drive | KISS-ICP vs ground truth | ours vs ground truth | ours vs KISS-ICP |")
    print("| --- | --- | --- | --- |")
    print(f"| simulated kitti:07, {len(sim)} frames | {np.median(kt) * 100:.2f} / {kt.max() * 100:.2f} cm, {np.median(kr):.3f} / {kr.max():.3f} deg "
          f"| {np.median(ot) * 100:.2f} / {ot.max() * 100:.2f} cm, {np.median(orot):.3f} / {orot.max():.3f} deg "
          f"| {np.median(st) * 100:.2f} / {st.max() * 100:.2f} cm, {np.median(sr):.3f} / {sr.max():.3f} deg |")
    print(f"| real KITTI 00, 10 frames (ground truth suspect) | - | - | {np.median(dt) * 100:.2f} / {dt.max() * 100:.2f} cm, {np.median(dr):.3f} / {dr.max():.3f} deg |")


if __name__ == "__main__":
    main()
