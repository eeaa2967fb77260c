"""icp_qe (geometric part): scan-to-local-map ICP per scan -> relative transform, its dual
quaternion and the registration's quality features."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.geometry import dual_quaternion
from inaf_batch.registration.deskew import DeskewingOdometry
from inaf_batch.registration.icp import FrameRegistration, IcpConfig
from inaf_batch.engine.schemas import load_schema
from inaf_batch.io.prefetch import prefetch
from inaf_batch.engine.tables import fixed_column, iter_points


def _table(frames: list[int], stamps: list[float], results: list[FrameRegistration]) -> pa.Table:
    relatives = np.stack([r.relative for r in results])
    quality = [r.quality for r in results]
    return pa.table(
        {
            "frame": pa.array(frames, type=pa.int32()),
            "stamp": pa.array(stamps, type=pa.float64()),
            "relative": fixed_column(relatives, 16),
            "dual_quaternion": fixed_column(dual_quaternion.from_pose(relatives), 8),
            "fitness": pa.array([q.fitness for q in quality], type=pa.float64()),
            "inlier_rmse": pa.array([q.inlier_rmse for q in quality], type=pa.float64()),
            "correspondences": pa.array([q.correspondences for q in quality], type=pa.int32()),
            "eigenvalues": fixed_column(np.array([q.eigenvalues for q in quality], dtype=np.float64), 6),
            "iterations": pa.array([q.iterations for q in quality], type=pa.int32()),
        },
        schema=load_schema("registration").arrow,
    )


def compute(ctx: StageContext) -> None:
    scans = ctx.inputs["ingest"]
    odometry = DeskewingOdometry(ctx.config)
    frames, stamps, results = [], [], []
    for frame, stamp, points, point_time in ctx.progress(prefetch(iter_points(scans), depth=2), scans.rows, "icp_qe"):
        results.append(odometry.register_frame(points, point_time, stamp))
        frames.append(frame)
        stamps.append(stamp)
    ctx.output.write_table(_table(frames, stamps, results))


STAGE = Stage(
    name="icp_qe",
    version=3,
    inputs=("ingest",),
    config_type=IcpConfig,
    schema="registration",
    compute=compute,
    doc="point-to-plane ICP against a local map, with quality features",
)
