"""A drive as the writers read it, whatever made it (the simulator's ``SimScan``, a user's own
scans), and the checks every writer makes of each scan: points ``(N, 4)``, a finite stamp, and a
ground-truth pose that is a rigid transform, on every scan or on none. A drive is consumed one
scan at a time and never held whole."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class DriveScan:
    frame: int
    stamp: float  # s
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity in the LiDAR frame
    point_time: np.ndarray | None = None  # (N,) float32 s relative to stamp
    ring: np.ndarray | None = None  # (N,) uint16
    pose: np.ndarray | None = None  # (4, 4) float64 ground-truth LiDAR pose (world <- lidar)


class ScanLike(Protocol):
    """What the writers read from a scan (``DriveScan``, the simulator's ``SimScan``, ...)."""

    @property
    def frame(self) -> int: ...

    @property
    def stamp(self) -> float: ...

    @property
    def points(self) -> np.ndarray: ...

    @property
    def point_time(self) -> np.ndarray | None: ...

    @property
    def ring(self) -> np.ndarray | None: ...

    @property
    def pose(self) -> np.ndarray | None: ...


@dataclass(frozen=True)
class WriteSummary:
    path: Path  # the sequence folder for KITTI, else the file or bag folder
    format: str
    scans: int
    poses: int  # scans that had a ground-truth pose


def checked_points(scan: ScanLike, index: int) -> np.ndarray:
    pts = np.asarray(scan.points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"scan {index} (frame {scan.frame}): points must be (N, 4), got shape {pts.shape}")
    return pts


def checked_pose(scan: ScanLike, index: int) -> np.ndarray | None:
    if scan.pose is None:
        return None
    T = np.asarray(scan.pose, dtype=np.float64)
    where = f"scan {index} (frame {scan.frame})"
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: pose must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise ValueError(f"{where}: pose's last row is not [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: pose's rotation is not a rotation")
    return T


def checked_stamp(scan: ScanLike, index: int) -> float:
    stamp = float(scan.stamp)
    if not np.isfinite(stamp):
        raise ValueError(f"scan {index} (frame {scan.frame}): stamp is not finite")
    return stamp


class PoseCoverage:
    """Ground truth is all or nothing: every scan has a pose, or none has."""

    def __init__(self) -> None:
        self.first: bool | None = None
        self.count = 0

    def check(self, pose: np.ndarray | None, index: int) -> None:
        has = pose is not None
        if self.first is None:
            self.first = has
        elif has != self.first:
            raise ValueError(f"scan {index} {'has' if has else 'has no'} pose but scan 0 {'has' if self.first else 'has none'}: "
                             "ground truth must cover every scan or none")
        self.count += has
