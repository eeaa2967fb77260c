"""range_image: each scan's cylindrical range image (the DL-PE branch's input), cached so the
CNN, training and tuning never project a scan twice."""

from __future__ import annotations

import dataclasses

import numpy as np
import pyarrow as pa

from inaf_batch.dag import Stage, StageContext, register
from inaf_batch.geometry.range_image import RangeImageConfig, project
from inaf_batch.prefetch import prefetch
from inaf_batch.schemas import load_schema
from inaf_batch.stages.tables import iter_points, list_column

ROW_GROUP = 16


def _table(frames: list[int], stamps: list[float], images: list[np.ndarray]) -> pa.Table:
    return pa.table(
        {
            "frame": pa.array(frames, type=pa.int32()),
            "stamp": pa.array(stamps, type=pa.float64()),
            "image": list_column([i.reshape(-1) for i in images], pa.float16()),
        },
        schema=load_schema("range_images").arrow,
    )


def compute(ctx: StageContext) -> None:
    scans = ctx.inputs["ingest"]
    config: RangeImageConfig = ctx.config
    writer = ctx.output.table(row_group_rows=ROW_GROUP)
    frames: list[int] = []
    stamps: list[float] = []
    images: list[np.ndarray] = []
    for frame, stamp, points, _ in ctx.progress(prefetch(iter_points(scans, with_intensity=True), depth=2), scans.rows, "range_image"):
        frames.append(frame)
        stamps.append(stamp)
        images.append(project(points, config).astype(np.float16))
        if len(frames) == ROW_GROUP:
            writer.write(_table(frames, stamps, images))
            frames, stamps, images = [], [], []
    if frames:
        writer.write(_table(frames, stamps, images))
    ctx.output.meta.update({"shape": [8, config.height, config.width], "range_image": dataclasses.asdict(config)})


STAGE = register(
    Stage(
        name="range_image",
        version=1,
        inputs=("ingest",),
        config_type=RangeImageConfig,
        schema="range_images",
        compute=compute,
        doc="cylindrical range images (x, y, z, intensity, normal, range) of every scan",
    )
)
