"""Binary PLY and PCD point clouds (x, y, z, intensity as float32), written a chunk at a time.

Open3D wrote these before, from tensors it copies the whole cloud into, after an import of
about 100 MiB: on a long drive's map that set the run's peak memory. Both formats are a text
header and the points interleaved, so numpy writes them from the columns directly; Open3D, PCL
and CloudCompare read them (the tests read them back with Open3D).
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["FIELDS", "write_pcd", "write_ply"]

FIELDS = ("x", "y", "z", "intensity")
_CHUNK = 1 << 18  # points per write: 4 MiB interleaved


def _columns(columns: Sequence[np.ndarray]) -> list[np.ndarray]:
    if len(columns) != len(FIELDS):
        raise ValueError(f"expected {len(FIELDS)} columns ({', '.join(FIELDS)}), got {len(columns)}")
    arrays = [np.asarray(c).reshape(-1) for c in columns]
    if len({len(a) for a in arrays}) != 1:
        raise ValueError(f"columns of different lengths: {[len(a) for a in arrays]}")
    return arrays


def _write(path: Path | str, header: list[str], columns: list[np.ndarray]) -> None:
    """The header's lines, then the columns interleaved as little-endian float32 records,
    ``_CHUNK`` points at a time."""
    n = len(columns[0])
    buffer = np.empty((min(n, _CHUNK), len(columns)), dtype="<f4")
    with open(path, "wb") as stream:
        stream.write(("\n".join(header) + "\n").encode("ascii"))
        for start in range(0, n, _CHUNK):
            chunk = buffer[: min(_CHUNK, n - start)]
            for j, column in enumerate(columns):
                chunk[:, j] = column[start : start + len(chunk)]
            stream.write(memoryview(chunk).cast("B"))


def write_ply(path: Path | str, columns: Sequence[np.ndarray]) -> None:
    """A ``binary_little_endian`` PLY of one vertex element with float x, y, z, intensity."""
    arrays = _columns(columns)
    header = ["ply", "format binary_little_endian 1.0", "comment written by inaf-batch", f"element vertex {len(arrays[0])}"]
    _write(path, header + [f"property float {name}" for name in FIELDS] + ["end_header"], arrays)


def write_pcd(path: Path | str, columns: Sequence[np.ndarray]) -> None:
    """A PCD v0.7 with ``DATA binary``: an unorganised cloud of float x, y, z, intensity."""
    arrays = _columns(columns)
    n = len(arrays[0])
    header = ["# .PCD v0.7 - Point Cloud Data file format", "VERSION 0.7", f"FIELDS {' '.join(FIELDS)}",
              "SIZE 4 4 4 4", "TYPE F F F F", "COUNT 1 1 1 1", f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0",
              f"POINTS {n}", "DATA binary"]
    _write(path, header, arrays)
