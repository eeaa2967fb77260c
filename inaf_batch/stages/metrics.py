"""metrics: the KITTI segment errors, ATE and RPE of the trajectory against the ground truth (only
where the source has one). The summary rides in the entry's manifest; the table keeps the
per-frame errors."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.evaluation import ate_rpe
from inaf_batch.evaluation.report import compute_metrics
from inaf_batch.geometry.frames import sensor_to_reference
from inaf_batch.engine.schemas import load_schema
from inaf_batch.engine.readers import ground_truth
from inaf_batch.engine.tables import poses_column


@dataclass(frozen=True)
class MetricsConfig:
    rpe_delta: int = 1  # frames between the two poses of a relative pose error

    def __post_init__(self) -> None:
        if self.rpe_delta < 1:
            raise ValueError("rpe_delta must be at least 1")


def per_frame_errors(gt: np.ndarray, est: np.ndarray, delta: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    trans, rot = ate_rpe.rpe(gt, est, delta=delta)
    rotation, translation, _ = ate_rpe.umeyama_alignment(est[:, :3, 3], gt[:, :3, 3], with_scale=False)
    aligned = est[:, :3, 3] @ rotation.T + translation
    return trans, rot, np.linalg.norm(aligned - gt[:, :3, 3], axis=1)


def compute(ctx: StageContext) -> None:
    scans = ctx.inputs["ingest"]
    final = ctx.inputs.get("backend", ctx.inputs["odometry"])  # the optimised trajectory when there is one
    trajectory = final.read_table(columns=["frame", "stamp", "pose"])
    truth = ground_truth(scans)
    schema = load_schema("frame_errors").arrow
    if truth is None:
        ctx.output.write_table(schema.empty_table())
        ctx.output.meta["metrics"] = None
        return
    _, gt = truth
    est = sensor_to_reference(poses_column(trajectory, "pose"), scans.meta["sensor_to_gt"], gt[0])
    delta = ctx.config.rpe_delta
    trans, rot, ate = per_frame_errors(gt, est, delta)
    frames = trajectory.column("frame").to_numpy()[delta:]
    stamps = trajectory.column("stamp").to_numpy()[delta:]
    ctx.output.write_table(
        pa.table(
            {
                "frame": pa.array(frames, type=pa.int32()),
                "stamp": pa.array(stamps, type=pa.float64()),
                "rpe_trans_m": pa.array(trans, type=pa.float64()),
                "rpe_rot_deg": pa.array(rot, type=pa.float64()),
                "ate_m": pa.array(ate[delta:], type=pa.float64()),
            },
            schema=schema,
        )
    )
    metrics = compute_metrics(gt, est, fps=None)
    if "backend" in ctx.inputs:
        odometry = sensor_to_reference(poses_column(ctx.inputs["odometry"].read_table(columns=["pose"]), "pose"), scans.meta["sensor_to_gt"], gt[0])
        before = compute_metrics(gt, odometry, fps=None)
        backend = ctx.inputs["backend"].meta
        metrics.update({"odometry_ate_rmse_m": before["ate_rmse_m"], "odometry_t_err_pct": before["t_err_pct"],
                        "odometry_r_err_deg_per_100m": before["r_err_deg_per_100m"],
                        "loops_accepted": backend.get("loops_accepted"), "loops_rejected": backend.get("loops_rejected")})
    ctx.output.meta["metrics"] = metrics


STAGE = Stage(
    name="metrics",
    version=1,
    inputs=("ingest", "odometry"),
    optional_inputs=("backend",),
    config_type=MetricsConfig,
    schema="frame_errors",
    compute=compute,
    doc="KITTI t_err / r_err, ATE and RPE against the ground truth",
)
