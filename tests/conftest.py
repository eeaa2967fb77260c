from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

# The suite runs on pytest-xdist, one worker a core (scripts/test.sh): a worker, and the runs it
# starts, take one thread for torch and OpenMP, or two workers' four threads fight over two cores.
# Read when torch starts, so set before any test module imports it.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")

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


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The files with slow tests first: xdist hands out whole files in this order, so the long ones
    start at once and the short ones fill in the end, rather than one long file finishing alone."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # stable: each file's own order is kept
