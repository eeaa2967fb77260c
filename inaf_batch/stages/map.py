"""map: the thinned scans (map_scans) placed by the final trajectory (the backend's optimised one
when the pipeline has it), one point per ``voxel``, streamed scan by scan. Exported as map.ply
and map.pcd."""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.io.prefetch import prefetch
from inaf_batch.engine.schemas import load_schema
from inaf_batch.engine.tables import iter_points, poses_column


@dataclass(frozen=True)
class MapConfig:
    voxel: float = 0.5  # m (the range cut and the sensor-frame thinning are map_scans' settings)

    def __post_init__(self) -> None:
        if self.voxel <= 0:
            raise ValueError("voxel must be positive")


def compute(ctx: StageContext) -> None:
    from inaf_batch.backend.global_map import VoxelMap

    trajectory = ctx.inputs.get("backend", ctx.inputs["odometry"])
    poses = poses_column(trajectory.read_table(columns=["pose"]), "pose")
    scans = ctx.inputs["map_scans"]
    voxels = VoxelMap(ctx.config.voxel)
    for index, (_, _, points, _) in enumerate(ctx.progress(prefetch(iter_points(scans, with_intensity=True), depth=2), scans.rows, "map")):
        voxels.add(points, poses[index])
    cloud = voxels.points()
    ctx.output.write_table(pa.table({name: pa.array(cloud[:, i], type=pa.float32()) for i, name in enumerate(("x", "y", "z", "intensity"))},
                                    schema=load_schema("map").arrow))
    ctx.output.meta.update({"points": int(len(cloud)), "voxel": ctx.config.voxel, "from": "backend" if "backend" in ctx.inputs else "odometry"})


STAGE = Stage(
    name="map",
    version=2,
    inputs=("map_scans", "odometry"),
    optional_inputs=("backend",),
    config_type=MapConfig,
    schema="map",
    compute=compute,
    doc="voxelised global map from the final trajectory",
)
