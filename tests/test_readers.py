"""The cached tables read back as arrays, on tables written with the stages' own column helpers.
The readers take anything with ``read_table`` or ``iter_batches`` (a committed entry or one still
streamed); here a table in memory offers both."""

import numpy as np
import pyarrow as pa
import pytest

from inaf_batch.engine.readers import alignment_errors, ground_truth, iter_feedback
from inaf_batch.engine.tables import fixed_column, optional_list_column
from inaf_batch.errors import ConfigError


class _Entry:
    def __init__(self, table: pa.Table) -> None:
        self.table = table

    def read_table(self, columns=None) -> pa.Table:
        return self.table.select(columns) if columns else self.table

    def iter_batches(self, columns, batch_size):
        yield from self.table.select(columns).to_batches(max_chunksize=batch_size)


def test_feedback_comes_back_per_scan_across_batches_with_the_scans_without_pairs():
    rng = np.random.default_rng(0)
    pairs = [None, rng.normal(size=(5, 12)).astype(np.float32), rng.normal(size=(3, 12)).astype(np.float32), None,
             rng.normal(size=(2, 12)).astype(np.float32)]
    flat = [None if p is None else p.reshape(-1) for p in pairs]  # as the alignment stage writes them: 12 floats a pair
    table = pa.table({"overlap": pa.array([0.0, 0.9, 0.8, 0.0, 0.7]), "pairs": optional_list_column(flat, pa.float32())})
    read = list(iter_feedback(_Entry(table), batch_size=2))  # batches of 2: the later ones are slices
    assert [overlap for overlap, _ in read] == [0.0, 0.9, 0.8, 0.0, 0.7]
    for (_, c), written in zip(read, pairs, strict=True):
        if written is None:
            assert c is None
            continue
        rows = written.astype(np.float64)
        for got, columns in ((c.source, slice(0, 3)), (c.target, slice(3, 6)), (c.target_normals, slice(6, 9)),
                             (c.source_normals, slice(9, 12))):
            np.testing.assert_array_equal(got, rows[:, columns])


def test_ground_truth_is_all_or_nothing():
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[:, 0, 3] = [0.0, 1.0, 2.0]
    frames = pa.array([4, 5, 6], type=pa.int32())
    found = ground_truth(_Entry(pa.table({"frame": frames, "gt_pose": fixed_column(poses, 16)})))
    assert found is not None and found[0].tolist() == [4, 5, 6]
    np.testing.assert_array_equal(found[1], poses)
    none = fixed_column(poses, 16, nulls=np.array([True, True, True]))
    assert ground_truth(_Entry(pa.table({"frame": frames, "gt_pose": none}))) is None
    some = fixed_column(poses, 16, nulls=np.array([False, True, False]))
    with pytest.raises(ValueError, match="only some scans"):
        ground_truth(_Entry(pa.table({"frame": frames, "gt_pose": some})))


def test_alignment_errors_are_refused_for_other_frames():
    errors = np.arange(9, dtype=np.float64).reshape(3, 3)
    entry = _Entry(pa.table({"frame": pa.array([0, 1, 2], type=pa.int32()), "errors": fixed_column(errors, 3)}))
    got = alignment_errors(entry, np.array([0, 1, 2]))
    assert got.dtype == np.float32 and got.tolist() == errors.tolist()
    with pytest.raises(ConfigError, match="different frames"):
        alignment_errors(entry, np.array([0, 1, 3]))
