"""backend: the pose graph over the odometry and the verified loops closer than
``loop_threshold``, optimised by gtsam (robust kernel on the loops). Reads only the cached
odometry and loops tables, so ``--only backend --set backend.loop_threshold=...`` is quick."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from inaf_batch.backend.edges import chosen_loops, quality_sigmas
from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.geometry import se3
from inaf_batch.engine.schemas import load_schema
from inaf_batch.engine.tables import fixed_column, fixed_values, poses_column


@dataclass(frozen=True)
class BackendConfig:
    loop_threshold: float = 0.2  # Scan Context distance below which a verified candidate becomes a loop factor
    # Per odometry edge. ICP's per-pair errors on simulated KITTI 06 are 0.12 mrad and 6 mm (standard
    # deviations), but part of its drift is systematic (its pitch drifts 0.2 deg over the 900 frames),
    # so the rotation sigma is looser than the per-pair noise: that lets the graph bend the path.
    # Swept on that drive: (1e-3 rad, 1 cm) 0.63x of the odometry's ATE, (1e-4 rad, 3 cm) 0.72x.
    rotation_sigma: float = 1e-3  # rad
    translation_sigma: float = 1e-2  # m
    odometry_noise: str = "fixed"  # fixed: the sigmas above | quality: scaled per edge by the ICP's information
    # the verified loops' errors on that drive: median 0.8 mrad and 1.9 cm, at most 1.8 mrad and 4.9 cm
    loop_rotation_sigma: float = 2e-3
    loop_translation_sigma: float = 3e-2
    robust: str = "cauchy"  # on loop factors: cauchy | huber | none
    robust_scale: float = 1.0
    optimizer: str = "lm"  # lm | isam2

    def __post_init__(self) -> None:
        if self.odometry_noise not in ("fixed", "quality"):
            raise ValueError(f"odometry_noise must be fixed or quality, got {self.odometry_noise!r}")


def compute(ctx: StageContext) -> None:
    from inaf_batch.backend.pose_graph import LoopEdge, PoseGraphConfig, optimize

    c: BackendConfig = ctx.config
    trajectory = ctx.inputs["odometry"].read_table(columns=["frame", "stamp", "pose"])
    poses = poses_column(trajectory, "pose")
    loops = ctx.inputs["loops"].read_table()
    chosen = chosen_loops(loops.column("distance").to_pylist(), loops.column("verified").to_pylist(), c.loop_threshold)
    relative = poses_column(loops, "relative") if loops.num_rows else np.zeros((0, 4, 4))
    queries, matches = loops.column("query").to_numpy(), loops.column("match").to_numpy()
    edges = [LoopEdge(int(queries[i]), int(matches[i]), relative[i]) for i in chosen]
    config = PoseGraphConfig(odometry_sigma=(c.rotation_sigma, c.translation_sigma), loop_sigma=(c.loop_rotation_sigma, c.loop_translation_sigma),
                             robust=c.robust, robust_scale=c.robust_scale, optimizer=c.optimizer)
    sigmas = None
    if c.odometry_noise == "quality":
        if "icp_qe" not in ctx.inputs:
            raise ValueError("odometry_noise = quality needs the icp_qe stage in the pipeline")
        registration = ctx.inputs["icp_qe"].read_table(columns=["eigenvalues", "inlier_rmse"])
        sigmas = quality_sigmas(fixed_values(registration, "eigenvalues", 6), registration.column("inlier_rmse").to_numpy(),
                                c.rotation_sigma, c.translation_sigma)
    graph = optimize(poses, edges, config, odometry_sigmas=sigmas)
    optimised = graph.poses
    motions = se3.relative_poses(optimised)
    ctx.output.write_table(pa.table({"frame": trajectory.column("frame"), "stamp": trajectory.column("stamp"),
                                     "pose": fixed_column(optimised, 16), "relative": fixed_column(motions, 16)},
                                    schema=load_schema("trajectory").arrow))
    kept = [[e.query, e.match] for e, r in zip(edges, graph.loop_residuals) if r < 3.0]  # kept by the kernel: within 3 sigma
    ctx.output.meta.update({
        "loops_accepted": len(kept),
        "loops_in_graph": len(edges),
        "loops_rejected": int(loops.num_rows - len(kept)),
        "loop_edges": kept,
        "final_error": graph.final_error, "initial_error": graph.initial_error,
    })


STAGE = Stage(
    name="backend",
    version=2,
    inputs=("odometry", "loops"),
    optional_inputs=("icp_qe",),
    config_type=BackendConfig,
    schema="trajectory",
    compute=compute,
    doc="gtsam pose graph over odometry and verified Scan Context loops",
)
