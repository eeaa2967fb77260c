"""ingest: the source's scans -> the `scans` table, in row groups; non-finite points dropped and
counted; ground truth and the sensor -> ground-truth transform carried along."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.geometry.elevation import raise_elevation
from inaf_batch.engine.schemas import load_schema
from inaf_batch.sources.base import Scan
from inaf_batch.io.prefetch import prefetch
from inaf_batch.engine.tables import fixed_column, list_column


@dataclass(frozen=True)
class IngestConfig:
    row_group_scans: int = 8  # scans per Parquet row group: what a reader holds at once
    deskew: bool = True  # keep per-point times, so registration undoes the rolling sweep
    # raise every return's elevation by this much: a vertical-angle calibration error of the
    # sensor (KISS-ICP applies 0.205 to real KITTI scans; see the README for what it does here)
    vertical_offset_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.row_group_scans < 1:
            raise ValueError("row_group_scans must be at least 1")
        if not abs(self.vertical_offset_deg) <= 2.0:
            raise ValueError("vertical_offset_deg must lie within +-2 degrees (a calibration error, not a tilt)")


def _points_column(offsets: np.ndarray, values: np.ndarray) -> pa.ListArray:
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, type=pa.float32()))


def scans_batch(scans: list[Scan], gt: list[np.ndarray | None]) -> pa.Table:
    """Rows of the `scans` table, one per scan."""
    columns = np.concatenate([s.points for s in scans]).T.copy()  # one transposing copy: x, y, z, i contiguous
    offsets = np.zeros(len(scans) + 1, dtype=np.int32)
    np.cumsum([len(s.points) for s in scans], out=offsets[1:])
    has_gt = np.array([g is not None for g in gt])
    gt_rows = np.stack([g if g is not None else np.full((4, 4), np.nan) for g in gt])
    times = [s.point_time for s in scans]
    point_time = (
        pa.nulls(len(scans), type=pa.list_(pa.float32()))
        if all(t is None for t in times)
        else list_column([t if t is not None else np.zeros(len(s.points), np.float32) for t, s in zip(times, scans)], pa.float32())
    )
    return pa.table(
        {
            "frame": pa.array([s.frame for s in scans], type=pa.int32()),
            "stamp": pa.array([s.stamp for s in scans], type=pa.float64()),
            "x": _points_column(offsets, columns[0]),
            "y": _points_column(offsets, columns[1]),
            "z": _points_column(offsets, columns[2]),
            "intensity": _points_column(offsets, columns[3]),
            "point_time": point_time,
            "gt_pose": fixed_column(gt_rows, 16, nulls=~has_gt),
        },
        schema=load_schema("scans").arrow,
    )


def _finite(scan: Scan, keep_time: bool) -> tuple[Scan, int]:
    if not keep_time and scan.point_time is not None:
        scan = Scan(scan.frame, scan.stamp, scan.points, None)
    finite = np.isfinite(scan.points)
    if finite.all():  # the common case, decided on the flat array (a per-row test is far slower)
        return scan, 0
    keep = finite.all(axis=1)
    dropped = int(keep.size - keep.sum())
    point_time = None if scan.point_time is None else scan.point_time[keep]
    return Scan(scan.frame, scan.stamp, np.ascontiguousarray(scan.points[keep]), point_time), dropped


def compute(ctx: StageContext) -> None:
    source = ctx.source
    gt_poses = source.gt_poses
    writer = ctx.output.table(row_group_rows=ctx.config.row_group_scans)
    pending: list[Scan] = []
    pending_gt: list[np.ndarray | None] = []
    dropped = points = 0
    total = len(source.frame_ids)
    for index, scan in enumerate(ctx.progress(prefetch(source.scans(), depth=4), total, "ingest")):
        scan, lost = _finite(scan, ctx.config.deskew)
        if ctx.config.vertical_offset_deg:
            scan = Scan(scan.frame, scan.stamp, raise_elevation(scan.points, ctx.config.vertical_offset_deg), scan.point_time)
        dropped += lost
        points += len(scan.points)
        pending.append(scan)
        pending_gt.append(None if gt_poses is None else gt_poses[index])
        if len(pending) == ctx.config.row_group_scans:
            writer.write(scans_batch(pending, pending_gt))
            pending, pending_gt = [], []
    if pending:
        writer.write(scans_batch(pending, pending_gt))
    ctx.output.meta.update(
        {
            "source": source.name,
            "gt_frame": source.gt_frame if gt_poses is not None else None,
            "sensor_to_gt": np.asarray(source.sensor_to_gt, dtype=np.float64).reshape(-1).tolist(),
            "points": points,
            # ROS sources drop NaN points while decoding (organised clouds): count those too
            "dropped_nonfinite": dropped + source.dropped_nonfinite,
        }
    )


STAGE = Stage(
    name="ingest",
    version=1,
    inputs=(),
    config_type=IngestConfig,
    schema="scans",
    compute=compute,
    reads_source=True,
    streams=True,
    doc="scans of the source into the cache, in row groups",
)
