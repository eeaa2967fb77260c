"""Read and write trajectories in the KITTI and TUM text formats.

KITTI: one pose a line, 12 numbers, the top 3x4 block of the 4x4 pose in row-major order, no
stamps (frame i is line i). TUM: ``stamp tx ty tz qx qy qz qw`` a line (quaternion scalar
LAST, unlike :mod:`inaf_batch.geometry.dual_quaternion`). Both are written with ``%.17g`` so
every float64 survives a write/read round trip bit for bit.

Readers skip blank lines and ``#`` comment lines (TUM files have a header comment) and raise
:class:`inaf_batch.errors.InputError` naming the file and the 1-based line of the first
problem, because these files come from users and from other tools.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from inaf_batch.errors import InputError
from inaf_batch.geometry.dual_quaternion import matrix_from_quaternion, quaternion_from_matrix
from inaf_batch.geometry.se3 import kitti_lines_to_poses, poses_to_kitti_lines

__all__ = [
    "FORMATS",
    "Trajectory",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "read_tum_rows",
    "write_kitti",
    "write_trajectory",
    "write_tum",
    "write_tum_rows",
]

TrajectoryFormat = Literal["kitti", "tum"]
FORMATS: tuple[str, ...] = ("kitti", "tum")
_FLOAT_FORMAT = "%.17g"


@dataclass(frozen=True)
class Trajectory:
    """Poses ``(N, 4, 4)`` float64 and, for formats that carry them, stamps ``(N,)`` in seconds."""

    poses: NDArray[np.float64]
    stamps: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.poses.ndim != 3 or self.poses.shape[1:] != (4, 4):
            raise ValueError(f"poses must be (N, 4, 4), got {self.poses.shape}")
        if self.stamps is not None and self.stamps.shape != (len(self.poses),):
            raise ValueError(f"stamps must be ({len(self.poses)},), got {self.stamps.shape}")

    def __len__(self) -> int:
        return len(self.poses)


def _data_lines(path: Path) -> Iterator[tuple[int, str]]:
    """(1-based line number, stripped text) of the non-blank, non-comment lines."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(path, f"cannot read trajectory: {exc}") from exc
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield number, line


def _parse_rows(path: Path, columns: int, what: str) -> tuple[NDArray[np.float64], list[int]]:
    """All data lines as an ``(N, columns)`` float64 array (every value finite) and their line numbers."""
    rows: list[list[float]] = []
    numbers: list[int] = []
    for number, line in _data_lines(path):
        tokens = line.split()
        if len(tokens) != columns:
            raise InputError(path, f"expected {columns} numbers ({what}), found {len(tokens)}", line=number)
        try:
            values = [float(tok) for tok in tokens]
        except ValueError:
            bad = next(tok for tok in tokens if not _is_float(tok))
            raise InputError(path, f"not a number: {bad!r}", line=number) from None
        if not all(math.isfinite(v) for v in values):
            raise InputError(path, "non-finite value (nan or inf)", line=number)
        rows.append(values)
        numbers.append(number)
    if not rows:
        raise InputError(path, "no poses: the file is empty or has only comments")
    return np.array(rows, dtype=np.float64), numbers


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _write_rows(path: Path, rows: NDArray[np.float64]) -> None:
    np.savetxt(path, rows, fmt=_FLOAT_FORMAT, delimiter=" ")


def read_kitti(path: str | Path) -> NDArray[np.float64]:
    """Poses ``(N, 4, 4)`` from a KITTI poses file."""
    path = Path(path)
    rows, _ = _parse_rows(path, 12, "a row-major 3x4 pose")
    return kitti_lines_to_poses(rows)


def write_kitti(path: str | Path, poses: ArrayLike) -> None:
    """Write ``(N, 4, 4)`` poses as a KITTI poses file (``%.17g``, so reading gives the same bits)."""
    _write_rows(Path(path), poses_to_kitti_lines(poses))


def read_tum_rows(path: str | Path) -> NDArray[np.float64]:
    """The raw ``(N, 8)`` rows ``stamp tx ty tz qx qy qz qw`` of a TUM file, untouched."""
    path = Path(path)
    rows, numbers = _parse_rows(path, 8, "stamp tx ty tz qx qy qz qw")
    bad = np.flatnonzero(np.linalg.norm(rows[:, 4:], axis=1) < 1e-12)
    if bad.size:
        raise InputError(path, "zero quaternion", line=numbers[int(bad[0])])
    return rows


def write_tum_rows(path: str | Path, rows: ArrayLike) -> None:
    """Write ``(N, 8)`` rows ``stamp tx ty tz qx qy qz qw`` with ``%.17g``."""
    rows = np.asarray(rows, dtype=np.float64)
    if rows.ndim != 2 or rows.shape[1] != 8:
        raise ValueError(f"TUM rows must be (N, 8), got {rows.shape}")
    _write_rows(Path(path), rows)


def read_tum(path: str | Path) -> Trajectory:
    """Trajectory with stamps from a TUM file; quaternions are normalised on the way in."""
    rows = read_tum_rows(path)
    q_wxyz = rows[:, [7, 4, 5, 6]]
    poses = np.zeros((len(rows), 4, 4))
    poses[:, :3, :3] = matrix_from_quaternion(q_wxyz)
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, 3, 3] = 1.0
    return Trajectory(poses=poses, stamps=rows[:, 0].copy())


def write_tum(path: str | Path, poses: ArrayLike, stamps: ArrayLike) -> None:
    """Write poses ``(N, 4, 4)`` with stamps ``(N,)`` as a TUM file."""
    poses = np.asarray(poses, dtype=np.float64)
    stamps = np.asarray(stamps, dtype=np.float64)
    if stamps.shape != (len(poses),):
        raise ValueError(f"stamps must be ({len(poses)},), got {stamps.shape}")
    q = quaternion_from_matrix(poses[:, :3, :3])
    rows = np.column_stack([stamps, poses[:, :3, 3], q[:, 1:], q[:, :1]])
    write_tum_rows(path, rows)


def read_trajectory(path: str | Path, fmt: str) -> Trajectory:
    """Read a trajectory in ``fmt`` ("kitti": no stamps, or "tum")."""
    if fmt == "kitti":
        return Trajectory(poses=read_kitti(path), stamps=None)
    if fmt == "tum":
        return read_tum(path)
    raise InputError(path, f"unknown trajectory format {fmt!r} (expected one of {', '.join(FORMATS)})")


def write_trajectory(path: str | Path, trajectory: Trajectory, fmt: str) -> None:
    """Write ``trajectory`` in ``fmt``; TUM needs stamps (use frame indices if there are none)."""
    if fmt == "kitti":
        write_kitti(path, trajectory.poses)
    elif fmt == "tum":
        if trajectory.stamps is None:
            raise ValueError("the TUM format needs stamps; this trajectory has none")
        write_tum(path, trajectory.poses, trajectory.stamps)
    else:
        raise ValueError(f"unknown trajectory format {fmt!r} (expected one of {', '.join(FORMATS)})")
