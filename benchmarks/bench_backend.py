"""The backend on a drive that returns to its start: loops accepted, ATE before and after the pose
graph, the same graph closed with ground-truth loop edges (what any loop closure could reach on this
odometry), and a backend-only re-run against the cold run (goal: 20x).

    .venv/bin/python benchmarks/bench_backend.py --input KITTI_ROOT --sequence 06 [--set icp_qe.voxel_size=2.5]

Without --input it simulates KITTI 06 frames 0-900 (seed 5), about five minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

import inaf_batch
from inaf_batch.api import plan_run
from inaf_batch.backend.pose_graph import LoopEdge, PoseGraphConfig, optimize
from inaf_batch.evaluation.report import compute_metrics
from inaf_batch.geometry.frames import sensor_to_reference
from inaf_batch.simulate import simulate
from inaf_batch.backend.edges import chosen_loops
from inaf_batch.stages.backend import BackendConfig
from inaf_batch.engine.tables import poses_column


def timed_run(root: Path, sequence: str, out: Path, cache: Path, overrides: list[str], **kwargs) -> tuple[float, dict]:
    started = time.perf_counter()
    result = inaf_batch.run(root, sequence=sequence, pipeline="icp_lc", out=out, cache_dir=cache, overrides=overrides, **kwargs)
    return time.perf_counter() - started, result.metrics


def ground_truth_loops(root: Path, sequence: str, cache: Path, overrides: list[str], frames: str | None) -> float:
    """ATE of the pose graph whose loop edges (the accepted candidates) carry the exact relative poses."""
    plan, _, store, _ = plan_run(root, sequence=sequence, pipeline="icp_lc", cache_dir=cache, overrides=overrides, frames=frames)
    entries = {p.stage.name: store.lookup(p.stage.name, p.key) for p in plan}
    config: BackendConfig = next(p.config for p in plan if p.stage.name == "backend")
    scans = entries["ingest"]
    gt = poses_column(scans.read_table(columns=["gt_pose"]), "gt_pose")
    to_gt = np.asarray(scans.meta["sensor_to_gt"]).reshape(4, 4)
    truth = np.linalg.inv(to_gt) @ np.linalg.inv(gt[0]) @ gt @ to_gt  # sensor poses, first scan's frame
    odometry = poses_column(entries["odometry"].read_table(columns=["pose"]), "pose")
    loops = entries["loops"].read_table()
    chosen = chosen_loops(loops.column("distance").to_pylist(), loops.column("verified").to_pylist(), config.loop_threshold)
    q, m = loops.column("query").to_numpy(), loops.column("match").to_numpy()
    edges = [LoopEdge(int(q[i]), int(m[i]), np.linalg.inv(truth[m[i]]) @ truth[q[i]]) for i in chosen]
    graph = optimize(odometry, edges, PoseGraphConfig(odometry_sigma=(config.rotation_sigma, config.translation_sigma),
                                                      loop_sigma=(config.loop_rotation_sigma, config.loop_translation_sigma)))
    return compute_metrics(gt, sensor_to_reference(graph.poses, scans.meta["sensor_to_gt"], gt[0]), fps=None)["ate_rmse_m"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--input", type=Path, help="KITTI root (default: simulate KITTI 06 0-900)")
    parser.add_argument("--sequence", default="06")
    parser.add_argument("--frames")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="section.key=value, for every run")
    args = parser.parse_args()
    overrides = list(args.overrides)
    with tempfile.TemporaryDirectory() as tmp:
        root = args.input
        if root is None:
            root = Path(tmp) / "drive"
            simulate("kitti:06", root, frames="0:900", fmt="kitti", seed=5, sequence="06")
        cache = Path(tmp) / "cache"
        cold, metrics = timed_run(root, args.sequence, Path(tmp) / "cold", cache, overrides, frames=args.frames)
        rerun_overrides = [*overrides, "backend.loop_threshold=0.25"]
        rerun, _ = timed_run(root, args.sequence, Path(tmp) / "rerun", cache, rerun_overrides, frames=args.frames, only="backend")
        ceiling = ground_truth_loops(root, args.sequence, cache, overrides, args.frames)
    odometry_ate, ate = metrics["odometry_ate_rmse_m"], metrics["ate_rmse_m"]
    print(f"{metrics['frames']} frames, {metrics['path_length_m']:.0f} m, overrides {overrides or 'none'}")
    print(f"  loops accepted {metrics['loops_accepted']}, rejected {metrics['loops_rejected']}")
    print(f"  ATE: odometry {odometry_ate:.3f} m, after the backend {ate:.3f} m ({ate / odometry_ate:.2f}x; bar <= 0.7x), "
          f"with ground-truth loop edges {ceiling:.3f} m ({ceiling / odometry_ate:.2f}x)")
    print(f"  t_err: odometry {metrics['odometry_t_err_pct']:.3f} %, after the backend {metrics['t_err_pct']:.3f} %")
    print(f"  cold run {cold:.1f} s, backend-only re-run {rerun:.1f} s: {cold / rerun:.1f}x (goal 20x, bar 5x)")


if __name__ == "__main__":
    main()
