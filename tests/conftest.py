from __future__ import annotations

import shutil
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
REAL_KITTI = DATA / "kitti_real_00_f01-10"


def copy_real_kitti(root: Path, frames: int) -> Path:
    """A KITTI root with the first `frames` real scans of tests/data (calib, times, poses)."""
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    (root / "poses").mkdir()
    for i in range(frames):
        shutil.copy(REAL_KITTI / "sequences/00/velodyne" / f"{i:06d}.bin", seq / "velodyne")
    shutil.copy(REAL_KITTI / "sequences/00/calib.txt", seq)
    for src, dst in ((REAL_KITTI / "sequences/00/times.txt", seq / "times.txt"), (REAL_KITTI / "poses/00.txt", root / "poses/00.txt")):
        dst.write_text("\n".join(src.read_text().splitlines()[:frames]) + "\n")
    return root


@pytest.fixture
def kitti_copy(tmp_path: Path):
    """A writable copy of the real KITTI sample with the first `n` scans (all ten by default)."""

    made = iter(range(1000))

    def make(n: int = 10) -> Path:
        return copy_real_kitti(tmp_path / f"kitti{next(made)}", n)

    return make
