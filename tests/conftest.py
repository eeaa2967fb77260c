from __future__ import annotations

import shutil
from pathlib import Path

import pytest

DATA = Path(__file__).parent / "data"
REAL_KITTI = DATA / "kitti_real_00_f01-10"


@pytest.fixture
def kitti_copy(tmp_path: Path):
    """A writable copy of the real KITTI sample with the first `n` scans (all ten by default)."""

    made = iter(range(1000))

    def make(n: int = 10) -> Path:
        root = tmp_path / f"kitti{next(made)}"
        seq = root / "sequences" / "00"
        (seq / "velodyne").mkdir(parents=True)
        (root / "poses").mkdir()
        for i in range(n):
            shutil.copy(REAL_KITTI / "sequences/00/velodyne" / f"{i:06d}.bin", seq / "velodyne")
        shutil.copy(REAL_KITTI / "sequences/00/calib.txt", seq)
        times = (REAL_KITTI / "sequences/00/times.txt").read_text().splitlines()[:n]
        (seq / "times.txt").write_text("\n".join(times) + "\n")
        poses = (REAL_KITTI / "poses/00.txt").read_text().splitlines()[:n]
        (root / "poses" / "00.txt").write_text("\n".join(poses) + "\n")
        return root

    return make
