"""Arrow <-> numpy conversions of the cached tables (poses as 16 float64, point lists), for the
stages that write them and for whatever reads them back."""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import pyarrow as pa

from inaf_batch.engine.cache import CacheEntry


def list_column(arrays: Sequence[np.ndarray], value_type: pa.DataType) -> pa.ListArray:
    """Variable-length lists from numpy arrays without a per-element Python loop."""
    offsets = np.zeros(len(arrays) + 1, dtype=np.int32)
    np.cumsum([len(a) for a in arrays], out=offsets[1:])
    values = np.concatenate(arrays) if arrays else np.zeros(0)
    return pa.ListArray.from_arrays(pa.array(offsets), pa.array(values, type=value_type))


def optional_list_column(rows: Sequence[np.ndarray | None], value_type: pa.DataType) -> pa.ListArray:
    """Variable-length lists with nulls where a row is None (a scan with no pair, no feedback)."""
    offsets = np.zeros(len(rows) + 1, dtype=np.int32)
    np.cumsum([0 if r is None else len(r) for r in rows], out=offsets[1:])
    present = [np.asarray(r).reshape(-1) for r in rows if r is not None]
    values = pa.array(np.concatenate(present) if present else np.zeros(0), type=value_type)
    return pa.ListArray.from_arrays(pa.array(offsets), values, mask=pa.array([r is None for r in rows], type=pa.bool_()))


def fixed_column(rows: np.ndarray, width: int, nulls: np.ndarray | None = None) -> pa.FixedSizeListArray:
    """(N, ...) float64 rows flattened to fixed-size lists of `width` (e.g. 4x4 poses as 16)."""
    flat = np.ascontiguousarray(rows, dtype=np.float64).reshape(-1)
    mask = None if nulls is None else pa.array(nulls)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), width, mask=mask)


def poses_column(table: pa.Table, name: str) -> np.ndarray:
    """A fixed_size_list<float64,16> column as (N, 4, 4)."""
    column = table.column(name).combine_chunks()
    return column.values.to_numpy(zero_copy_only=False).reshape(-1, 4, 4)


def fixed_values(table: pa.Table, name: str, width: int) -> np.ndarray:
    column = table.column(name).combine_chunks()
    return column.values.to_numpy(zero_copy_only=False).reshape(-1, width)


def _list_values(batch: pa.RecordBatch, name: str) -> tuple[np.ndarray, np.ndarray]:
    column = batch.column(name)
    offsets = column.offsets.to_numpy()
    values = column.flatten().to_numpy(zero_copy_only=False)  # starts at offsets[0] for a slice
    return offsets, values


def iter_points(entry: CacheEntry, with_intensity: bool = False) -> Iterator[tuple[int, float, np.ndarray, np.ndarray | None]]:
    """(frame, stamp, points, point_time or None) per scan from a scans entry, a row group at a time."""
    names = ["x", "y", "z", "intensity"] if with_intensity else ["x", "y", "z"]
    for batch in entry.iter_batches(columns=["frame", "stamp", *names, "point_time"]):
        frames = batch.column("frame").to_numpy()
        stamps = batch.column("stamp").to_numpy()
        columns = [_list_values(batch, n) for n in names]
        offsets = columns[0][0]
        stacked = np.stack([values for _, values in columns], axis=1)
        base = offsets[0]
        times = batch.column("point_time")
        time_offsets, time_values = _list_values(batch, "point_time") if times.null_count < batch.num_rows else (None, None)
        for row in range(batch.num_rows):
            points = stacked[offsets[row] - base : offsets[row + 1] - base]
            point_time = None
            if time_offsets is not None and times[row].is_valid:
                point_time = time_values[time_offsets[row] - time_offsets[0] : time_offsets[row + 1] - time_offsets[0]]
            yield int(frames[row]), float(stamps[row]), points, point_time
