"""alignment: INAF's feedback per scan pair. Correspondences of this scan onto the previous one
at the ICP estimate (fixed from then on, so the losses are smooth in the pose) and the three
alignment losses there; the fusion stage normalises the losses into the gate's input and, when
adapting online, re-evaluates them at its own predicted pose."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from inaf_batch.engine.cache import CacheEntry
from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.io.prefetch import prefetch
from inaf_batch.engine.schemas import load_schema
from inaf_batch.engine.tables import fixed_column, optional_list_column, poses_column

if TYPE_CHECKING:  # the module imports torch: loaded only when the stage runs
    from inaf_batch.registration.alignment import IndexedCloud

# the errors when no correspondence set could be drawn: the gate's largest inputs
NO_PAIRS_ERRORS = (1.0, 1.0, 4.0)
ROW_GROUP = 64  # scans per Parquet row group


@dataclass(frozen=True)
class AlignmentStageConfig:
    pairs: int = 512  # correspondences kept per scan pair
    cloud_points: int = 10_000  # each scan subsampled to this before its KD-tree (~10 ms CPU a scan, reading included)
    max_distance: float = 1.0  # m, correspondence gate at the ICP estimate
    normal_neighbours: int = 10
    min_pairs: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        if self.pairs < 1 or self.cloud_points < 100 or self.max_distance <= 0 or self.min_pairs < 1:
            raise ValueError("pairs >= 1, cloud_points >= 100, max_distance > 0 and min_pairs >= 1 are needed")


def compute(ctx: StageContext) -> None:
    from inaf_batch.registration.alignment import AlignmentConfig, TooFewCorrespondences, alignment_errors, find_correspondences

    config: AlignmentStageConfig = ctx.config
    relatives = poses_column(ctx.inputs["icp_qe"].read_table(columns=["relative"]), "relative")
    scans = ctx.inputs["ingest"]
    search = AlignmentConfig(points=config.pairs, max_distance=config.max_distance, normal_neighbours=config.normal_neighbours,
                             min_correspondences=config.min_pairs, seed=config.seed)
    # Written ROW_GROUP scans at a time: a drive's correspondences (24 kB a scan) never sit in memory together.
    writer = ctx.output.table(row_group_rows=ROW_GROUP)
    rows = _Rows()
    previous = None
    clouds = prefetch(_indexed_clouds(scans, config.cloud_points, config.seed), depth=2)
    for index, (frame, stamp, cloud) in enumerate(ctx.progress(clouds, scans.rows, "alignment")):
        e, overlap, kept = NO_PAIRS_ERRORS, 0.0, None
        if previous is not None:
            try:
                c = find_correspondences(cloud, previous, relatives[index], search)
                e, overlap = tuple(alignment_errors(relatives[index], c)), c.overlap
                kept = np.hstack([c.source, c.target, c.target_normals, c.source_normals]).astype(np.float32).reshape(-1)
            except TooFewCorrespondences:
                pass
        rows.append(frame, stamp, e, overlap, kept)
        if len(rows.frames) == ROW_GROUP:
            writer.write(rows.table())
            rows = _Rows()
        previous = cloud  # its tree serves as the next pair's target
    if rows.frames:
        writer.write(rows.table())


@dataclass
class _Rows:
    """The scans of one row group, until it is written."""

    frames: list[int] = field(default_factory=list)
    stamps: list[float] = field(default_factory=list)
    errors: list[tuple[float, float, float]] = field(default_factory=list)
    overlaps: list[float] = field(default_factory=list)
    pairs: list[np.ndarray | None] = field(default_factory=list)

    def append(self, frame: int, stamp: float, errors: tuple[float, float, float], overlap: float, pairs: np.ndarray | None) -> None:
        self.frames.append(frame)
        self.stamps.append(stamp)
        self.errors.append(errors)
        self.overlaps.append(overlap)
        self.pairs.append(pairs)

    def table(self) -> pa.Table:
        return _table(self.frames, self.stamps, np.asarray(self.errors, dtype=np.float64), self.overlaps, self.pairs)


def _indexed_clouds(scans: CacheEntry, count: int, seed: int) -> Iterator[tuple[int, float, IndexedCloud]]:
    """(frame, stamp, the scan's seeded ``count``-point subsample with its KD-tree) per scan.

    The same points as ``iter_points`` then ``points[subsample_indices(...), :3]``, but gathered
    straight from the x, y, z value arrays: stacking all ~120k points of a scan first cost
    more than the gather.  Run in the prefetch thread, so the tree is built there as well.
    """
    from inaf_batch.registration.alignment import index_cloud, subsample_indices

    for batch in scans.iter_batches(columns=["frame", "stamp", "x", "y", "z"]):
        offsets = batch.column("x").offsets.to_numpy()
        xyz = [batch.column(name).flatten().to_numpy(zero_copy_only=False) for name in ("x", "y", "z")]
        for row, (frame, stamp) in enumerate(zip(batch.column("frame").to_pylist(), batch.column("stamp").to_pylist())):
            start, stop = offsets[row] - offsets[0], offsets[row + 1] - offsets[0]
            take = start + subsample_indices(int(stop - start), count, seed)
            yield int(frame), float(stamp), index_cloud(np.stack([values[take] for values in xyz], axis=1))


def _table(frames: list[int], stamps: list[float], errors: np.ndarray, overlaps: list[float], pairs: list[np.ndarray | None]) -> pa.Table:
    return pa.table(
        {
            "frame": pa.array(frames, type=pa.int32()),
            "stamp": pa.array(stamps, type=pa.float64()),
            "errors": fixed_column(errors, 3),
            "overlap": pa.array(overlaps, type=pa.float64()),
            "pairs": optional_list_column(pairs, pa.float32()),
        },
        schema=load_schema("alignment").arrow,
    )


STAGE = Stage(
    name="alignment",
    version=1,
    inputs=("ingest", "icp_qe"),
    config_type=AlignmentStageConfig,
    schema="alignment",
    compute=compute,
    doc="correspondences and alignment losses of each scan pair at the ICP estimate (INAF's feedback)",
)
