"""odometry: the relative motions of the chosen head, integrated into a trajectory: the ICP
transforms themselves (``head = "icp"``) or the learned model's (``head = "learned"``, from the
fusion stage)."""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.errors import ConfigError
from inaf_batch.geometry import se3
from inaf_batch.engine.schemas import load_schema
from inaf_batch.engine.tables import fixed_column, poses_column

HEADS = ("icp", "learned")
_SOURCE = {"icp": "icp_qe", "learned": "fusion"}


@dataclass(frozen=True)
class OdometryConfig:
    head: str = "icp"  # which relative motions to integrate

    def __post_init__(self) -> None:
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {', '.join(HEADS)}, got '{self.head}'")


def compute(ctx: StageContext) -> None:
    name = _SOURCE[ctx.config.head]
    if name not in ctx.inputs:
        raise ConfigError("odometry.head", f"head '{ctx.config.head}' integrates the {name} stage's motions: add it to the pipeline")
    registration = ctx.inputs[name].read_table(columns=["frame", "stamp", "relative"])
    relatives = poses_column(registration, "relative")
    poses = se3.integrate(relatives)
    ctx.output.write_table(
        pa.table(
            {
                "frame": registration.column("frame"),
                "stamp": registration.column("stamp"),
                "pose": fixed_column(poses, 16),
                "relative": fixed_column(relatives, 16),
            },
            schema=load_schema("trajectory").arrow,
        )
    )


STAGE = Stage(
    name="odometry",
    version=1,
    inputs=(),
    optional_inputs=("icp_qe", "fusion"),
    config_type=OdometryConfig,
    schema="trajectory",
    compute=compute,
    doc="integrates the relative motions into poses",
)
