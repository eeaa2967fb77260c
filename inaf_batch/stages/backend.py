"""backend: the pose graph over the odometry and the verified loops closer than
``loop_threshold``, optimised by gtsam (robust kernel on the loops). Reads only the cached
odometry and loops tables, so ``--only backend --set backend.loop_threshold=...`` is quick."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from inaf_batch.dag import Stage, StageContext, register
from inaf_batch.geometry import se3
from inaf_batch.schemas import load_schema
from inaf_batch.stages.tables import fixed_column, poses_column


@dataclass(frozen=True)
class BackendConfig:
    loop_threshold: float = 0.2  # Scan Context distance below which a verified candidate becomes a loop factor
    rotation_sigma: float = 1e-3  # rad, per odometry edge
    translation_sigma: float = 1e-2  # m, per odometry edge
    loop_rotation_sigma: float = 5e-3
    loop_translation_sigma: float = 5e-2
    robust: str = "cauchy"  # on loop factors: cauchy | huber | none
    robust_scale: float = 1.0
    optimizer: str = "lm"  # lm | isam2


def compute(ctx: StageContext) -> None:
    from inaf_batch.backend.pose_graph import LoopEdge, PoseGraphConfig, optimize

    c: BackendConfig = ctx.config
    trajectory = ctx.inputs["odometry"].read_table(columns=["frame", "stamp", "pose"])
    poses = poses_column(trajectory, "pose")
    loops = ctx.inputs["loops"].read_table()
    chosen = [i for i, (d, ok) in enumerate(zip(loops.column("distance").to_pylist(), loops.column("verified").to_pylist()))
              if ok and d < c.loop_threshold]
    relative = poses_column(loops, "relative") if loops.num_rows else np.zeros((0, 4, 4))
    queries, matches = loops.column("query").to_numpy(), loops.column("match").to_numpy()
    edges = [LoopEdge(int(queries[i]), int(matches[i]), relative[i]) for i in chosen]
    config = PoseGraphConfig(odometry_sigma=(c.rotation_sigma, c.translation_sigma), loop_sigma=(c.loop_rotation_sigma, c.loop_translation_sigma),
                             robust=c.robust, robust_scale=c.robust_scale, optimizer=c.optimizer)
    graph = optimize(poses, edges, config)
    optimised = graph.poses
    motions = np.tile(np.eye(4), (len(optimised), 1, 1))
    motions[1:] = se3.inverse(optimised[:-1]) @ optimised[1:]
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


STAGE = register(
    Stage(
        name="backend",
        version=1,
        inputs=("odometry", "loops"),
        config_type=BackendConfig,
        schema="trajectory",
        compute=compute,
        doc="gtsam pose graph over odometry and verified Scan Context loops",
    )
)
