"""map_scans: every scan deskewed by the odometry's motion, cut to ``max_range`` and thinned to one
point per ``voxel`` in its own sensor frame. It does not depend on the backend's poses, so a backend
re-run places these few points again instead of decoding and thinning every full scan."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.io.prefetch import prefetch
from inaf_batch.sources.base import Scan
from inaf_batch.stages.ingest import scans_batch
from inaf_batch.stages.deskewed_scans import iter_deskewed_points
from inaf_batch.engine.tables import poses_column


@dataclass(frozen=True)
class MapScansConfig:
    voxel: float = 0.35  # m: finer than the map's 0.5, so 99 % of its voxels keep a point (0.5: 96 %)
    max_range: float = 60.0  # m: far returns are sparse and noisy
    row_group_scans: int = 32

    def __post_init__(self) -> None:
        if self.voxel <= 0 or self.max_range <= 0 or self.row_group_scans < 1:
            raise ValueError("voxel and max_range must be positive, row_group_scans at least 1")


def thin(points: np.ndarray, config: MapScansConfig) -> np.ndarray:
    """(N, 4) x, y, z, intensity -> the first point of each voxel within ``max_range``."""
    return np.ascontiguousarray(points[thinned_indices(points, config)])


def thinned_indices(points: np.ndarray, config: MapScansConfig) -> np.ndarray:
    """Ascending indices of the points :func:`thin` keeps."""
    from inaf_batch.registration.voxel_map import voxel_first_indices

    xyz = points[:, :3]
    near = np.flatnonzero(np.einsum("ij,ij->i", xyz, xyz) <= config.max_range**2)
    return near[voxel_first_indices(xyz[near], config.voxel)]


def compute(ctx: StageContext) -> None:
    c: MapScansConfig = ctx.config
    scans = ctx.inputs["ingest"]
    odometry = poses_column(ctx.inputs["odometry"].read_table(columns=["pose"]), "pose")
    writer = ctx.output.table(row_group_rows=c.row_group_scans)
    pending: list[Scan] = []
    kept = 0
    # thinned by the captured positions, then deskewed: a twentieth of the points to deskew
    chosen = prefetch(iter_deskewed_points(scans, odometry, with_intensity=True, select=lambda p: thinned_indices(p, c)), depth=2)
    for frame, stamp, points, _ in ctx.progress(chosen, scans.rows, "map_scans"):
        pending.append(Scan(frame, stamp, np.ascontiguousarray(points), None))
        kept += len(pending[-1].points)
        if len(pending) == c.row_group_scans:
            writer.write(scans_batch(pending, [None] * len(pending)))
            pending = []
    if pending:
        writer.write(scans_batch(pending, [None] * len(pending)))
    ctx.output.meta.update({"points": kept, "of": int(scans.meta.get("points", 0))})


STAGE = Stage(
    name="map_scans",
    version=3,
    inputs=("ingest", "odometry"),
    config_type=MapScansConfig,
    schema="scans",
    compute=compute,
    doc="scans thinned for the map, pose-free so a backend re-run reuses them",
)
