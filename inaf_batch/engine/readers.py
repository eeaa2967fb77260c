"""The cached tables read back as arrays, by schema: what a stage reads of its inputs, and what
training and the export read of a run's entries (through these, never through a stage module).
They accept a committed entry or one still being streamed (anything with ``read_table`` or
``iter_batches``, as each needs). Not engine plumbing: what they return goes into entries, so
their code is part of the keys of the stages that use them."""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from inaf_batch.engine.cache import CacheEntry
from inaf_batch.engine.tables import fixed_values, poses_column
from inaf_batch.errors import ConfigError

if TYPE_CHECKING:  # the module builds scipy KD-trees: loaded only when a reader needs it
    from inaf_batch.registration.alignment import Correspondences

FEEDBACK_BATCH = 32  # scans of correspondences read at once (about 0.8 MB)


def ground_truth(scans_entry) -> tuple[np.ndarray, np.ndarray] | None:
    """(frames, gt poses) from the scans table, reading no points; None without ground truth."""
    table = scans_entry.read_table(columns=["frame", "gt_pose"])
    if table.column("gt_pose").null_count == table.num_rows:
        return None
    if table.column("gt_pose").null_count:
        raise ValueError("ground truth covers only some scans")
    return table.column("frame").to_numpy(), poses_column(table, "gt_pose")


def iter_images(entry: CacheEntry, shape: tuple[int, int, int]) -> Iterator[tuple[int, float, np.ndarray]]:
    """(frame, stamp, (8, H, W) float16 image) per scan, a row group at a time."""
    size = int(np.prod(shape))
    for batch in entry.iter_batches(columns=["frame", "stamp", "image"], batch_size=16):
        frames = batch.column("frame").to_numpy()
        stamps = batch.column("stamp").to_numpy()
        column = batch.column("image")
        values = column.flatten().to_numpy(zero_copy_only=False).reshape(-1, size)
        for row in range(batch.num_rows):
            yield int(frames[row]), float(stamps[row]), values[row].reshape(shape)


def registration_inputs(entry: CacheEntry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """frames, stamps, ICP relative motions (N, 4, 4) and the ICP-QE feature vectors (N, 18)."""
    from inaf_batch.nn.features import icp_features

    table = entry.read_table()
    features = icp_features(
        fixed_values(table, "dual_quaternion", 8),
        table.column("fitness").to_numpy(),
        table.column("inlier_rmse").to_numpy(),
        table.column("correspondences").to_numpy(),
        fixed_values(table, "eigenvalues", 6),
        table.column("iterations").to_numpy(),
    )
    return table.column("frame").to_numpy(), table.column("stamp").to_numpy(), poses_column(table, "relative"), features


def dl_inputs(entry: CacheEntry, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frames, stamps and theta_DL (N, dim); the first scan's row (no previous scan) is zeros."""
    table = entry.read_table()
    theta = table.column("theta").combine_chunks()
    values = np.zeros((table.num_rows, dim), dtype=np.float32)
    valid = ~np.asarray(theta.is_null().to_numpy(zero_copy_only=False))
    values[valid] = theta.drop_null().flatten().to_numpy().reshape(-1, dim)
    return table.column("frame").to_numpy(), table.column("stamp").to_numpy(), values


def alignment_errors(entry: CacheEntry, frames: np.ndarray) -> np.ndarray:
    """The alignment errors (N, 3), refused when the alignment covers other frames than ``frames``."""
    table = entry.read_table(columns=["frame", "errors"])  # small fixed columns: read whole
    if not np.array_equal(table.column("frame").to_numpy(), frames):
        raise ConfigError("pipeline", "alignment and icp_qe cover different frames")
    return fixed_values(table, "errors", 3).astype(np.float32)


def iter_feedback(entry: CacheEntry, batch_size: int = FEEDBACK_BATCH) -> Iterator[tuple[float, Correspondences | None]]:
    """Per scan, (overlap, correspondences or None), read ``batch_size`` scans at a time: a drive's
    correspondences (24 kB a scan, 48 kB as float64) never sit in memory together."""
    from inaf_batch.registration.alignment import Correspondences

    for batch in entry.iter_batches(columns=["overlap", "pairs"], batch_size=batch_size):
        pairs = batch.column("pairs")
        # .offsets point into .values (the whole child array, for a sliced batch too); no Python lists: 6,000 floats a scan
        offsets, values = pairs.offsets.to_numpy(), pairs.values.to_numpy(zero_copy_only=False)
        present = ~np.asarray(pairs.is_null().to_numpy(zero_copy_only=False))
        for row, overlap in enumerate(batch.column("overlap").to_numpy()):
            c = None
            if present[row]:
                rows = values[offsets[row] : offsets[row + 1]].astype(np.float64).reshape(-1, 12)
                c = Correspondences(rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9:12], float(overlap))
            yield float(overlap), c
