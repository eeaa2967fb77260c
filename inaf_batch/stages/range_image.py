"""range_image: each scan's cylindrical range image (the DL-PE branch's input), cached so the
CNN, training and tuning never project a scan twice."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pyarrow as pa

from inaf_batch.engine.cache import CacheEntry
from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.geometry.range_image import CHANNELS, RangeImageConfig, project_columns
from inaf_batch.io.prefetch import prefetch
from inaf_batch.engine.schemas import load_schema

ROW_GROUP = 16
COLUMNS = ("x", "y", "z", "intensity")


def _table(frames: list[int], stamps: list[float], images: np.ndarray) -> pa.Table:
    """One row group from (rows, 8 * H * W) float16 images: a row per image, no copy."""
    rows, size = images.shape
    offsets = pa.array(np.arange(0, (rows + 1) * size, size, dtype=np.int32))
    return pa.table(
        {
            "frame": pa.array(frames, type=pa.int32()),
            "stamp": pa.array(stamps, type=pa.float64()),
            "image": pa.ListArray.from_arrays(offsets, pa.array(images.reshape(-1), type=pa.float16())),
        },
        schema=load_schema("range_images").arrow,
    )


def _scan_columns(scans: CacheEntry) -> Iterator[tuple[int, float, list[np.ndarray]]]:
    """(frame, stamp, [x, y, z, intensity]) per scan, each column a zero-copy slice of its row
    group's values: only these columns are read, and not stacked into (N, 4) points as
    ``iter_points`` does (1.6 ms a 120k-point scan, half the projection itself)."""
    for batch in scans.iter_batches(columns=["frame", "stamp", *COLUMNS]):
        offsets = batch.column(COLUMNS[0]).offsets.to_numpy()
        offsets = offsets - offsets[0]  # a sliced batch's values start at its first offset
        values = [batch.column(name).flatten().to_numpy(zero_copy_only=False) for name in COLUMNS]
        for row, (frame, stamp) in enumerate(zip(batch.column("frame").to_pylist(), batch.column("stamp").to_pylist())):
            yield int(frame), float(stamp), [v[offsets[row] : offsets[row + 1]] for v in values]


def compute(ctx: StageContext) -> None:
    scans = ctx.inputs["ingest"]
    config: RangeImageConfig = ctx.config
    # before the first rows: dl_pe, reading them as they are written, checks the images by it
    ctx.output.meta.update({"shape": [8, config.height, config.width], "range_image": dataclasses.asdict(config)})
    writer = ctx.output.table(row_group_rows=ROW_GROUP)
    size = len(CHANNELS) * config.height * config.width
    frames: list[int] = []
    stamps: list[float] = []
    # A fresh block per row group: the writer thread and a streaming reader still hold the last one.
    images = np.empty((ROW_GROUP, size), dtype=np.float16)
    for frame, stamp, columns in ctx.progress(prefetch(_scan_columns(scans), depth=2), scans.rows, "range_image"):
        images[len(frames)] = project_columns(*columns, config).reshape(-1)  # float32 -> float16 as astype casts
        frames.append(frame)
        stamps.append(stamp)
        if len(frames) == ROW_GROUP:
            writer.write(_table(frames, stamps, images))
            frames, stamps, images = [], [], np.empty((ROW_GROUP, size), dtype=np.float16)
    if frames:
        writer.write(_table(frames, stamps, images[: len(frames)]))


STAGE = Stage(
    name="range_image",
    version=1,
    inputs=("ingest",),
    config_type=RangeImageConfig,
    schema="range_images",
    compute=compute,
    streams=True,
    doc="cylindrical range images (x, y, z, intensity, normal, range) of every scan",
)
