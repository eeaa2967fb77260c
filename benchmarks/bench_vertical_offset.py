"""What the HDL-64 vertical-angle correction (`--set ingest.vertical_offset_deg=0.205`, KISS-ICP's
KITTI value) does to real KITTI scans, beside KISS-ICP given the same corrected scans.

    .venv/bin/python benchmarks/bench_vertical_offset.py [--input KITTI_ROOT --sequence 00] [--offsets 0,0.205,0.4]

Two measures per offset:
- the ground's shape: a plane fitted to the ground 4-12 m around the sensor, then the slope of the
  ground points' height above it against range, 4-40 m (mm per 10 m). A sensor whose beams all sit
  `d` too low sees flat ground as a cone of slope -d (0.205 deg is 36 mm per 10 m); where the
  correction is right, it brings the slope to zero;
- the motion: each method's path length over the drive and per-pair translation, `icp` pipeline
  (ingest applies the offset) and KISS-ICP on the same corrected points.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

import inaf_batch
from inaf_batch.evaluation.peers import kiss_icp_poses
from inaf_batch.geometry.elevation import raise_elevation
from inaf_batch.sources.kitti import read_bin

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_INPUT = ROOT / "tests/data/kitti_real_00_f01-10"


def ground_slope_mm_per_10m(points: np.ndarray) -> float:
    """Slope of the ground's height above its near-field plane against horizontal range."""
    xyz = points[:, :3].astype(np.float64)
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    near = xyz[(rho > 4) & (rho < 12) & (xyz[:, 2] < -1.3)]
    keep = np.ones(len(near), dtype=bool)
    for _ in range(5):  # least squares z = a x + b y + c, refitted on the points within 10 cm
        design = np.c_[near[keep, 0], near[keep, 1], np.ones(keep.sum())]
        a, b, c = np.linalg.lstsq(design, near[keep, 2], rcond=None)[0]
        keep = np.abs(near[:, 2] - (a * near[:, 0] + b * near[:, 1] + c)) < 0.1
    height = (xyz[:, 2] - (a * xyz[:, 0] + b * xyz[:, 1] + c)) / np.sqrt(1 + a * a + b * b)
    ground = (np.abs(height) < 0.3) & (rho > 4) & (rho < 40) & (xyz[:, 2] < -1.0)
    slope = np.polyfit(rho[ground], height[ground], 1)[0]
    return float(slope * 1e4)


def path_steps(poses: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)


def icp_poses(input_path: Path, sequence: str, offset: float) -> np.ndarray:
    with tempfile.TemporaryDirectory() as tmp:
        inaf_batch.run(input_path, sequence=sequence, pipeline="icp", out=Path(tmp) / "out", cache_dir=Path(tmp) / "cache",
                       overrides={"ingest.vertical_offset_deg": offset})
        lines = np.loadtxt(Path(tmp) / "out" / "trajectory_kitti.txt").reshape(-1, 3, 4)
    poses = np.tile(np.eye(4), (len(lines), 1, 1))
    poses[:, :3, :] = lines
    return poses


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--input", type=Path, default=DEFAULT_INPUT)
    parser.add_argument("--sequence", default="00")
    parser.add_argument("--offsets", default="0,0.205,0.4")
    args = parser.parse_args()
    offsets = [float(v) for v in args.offsets.split(",")]
    bins = sorted((args.input / "sequences" / args.sequence / "velodyne").glob("*.bin"))
    scans = [read_bin(path) for path in bins]
    print(f"{len(scans)} scans of {args.input}/sequences/{args.sequence}")
    print("| offset deg | ground slope mm/10 m (median, min..max over scans) | icp path m | KISS-ICP path m | icp steps m |")
    print("| ---: | --- | ---: | ---: | --- |")
    for offset in offsets:
        corrected = [raise_elevation(scan, offset) for scan in scans]
        slopes = np.array([ground_slope_mm_per_10m(scan) for scan in corrected])
        ours = path_steps(icp_poses(args.input, args.sequence, offset))
        kiss = path_steps(kiss_icp_poses(corrected))
        print(f"| {offset:g} | {np.median(slopes):+.1f} ({slopes.min():+.1f}..{slopes.max():+.1f}) | {ours.sum():.4f} | {kiss.sum():.4f} | "
              f"{' '.join(f'{s:.3f}' for s in ours)} |")


if __name__ == "__main__":
    main()
