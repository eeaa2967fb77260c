"""The peer a user would pick instead, run the same way everywhere we compare against it: KISS-ICP
with its KITTI settings (1 m voxels, 100 m range, no deskew), poses in the LiDAR frame of the
first scan. Optional: `pip install kiss-icp==1.3.0` (the test and bench extras have it)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def kiss_icp(voxel_size: float = 1.0, max_range: float = 100.0, deskew: bool = False):  # noqa: ANN201 - its own type
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError as exc:
        raise ImportError("KISS-ICP is not installed: pip install kiss-icp==1.3.0") from exc
    config = KISSConfig()
    config.data.max_range = max_range
    config.data.min_range = 0.0
    config.data.deskew = deskew
    config.mapping.voxel_size = voxel_size
    return KissICP(config)


def kiss_icp_poses(scans: Iterable[np.ndarray], **settings: float) -> np.ndarray:
    """(N, 4, 4) poses of KISS-ICP over (M, >=3) scans, one scan at a time."""
    odometry = kiss_icp(**settings)
    poses = []
    for scan in scans:
        points = np.asarray(scan)[:, :3].astype(np.float64)
        odometry.register_frame(points, np.zeros(len(points)))
        poses.append(odometry.last_pose.copy())
    return np.asarray(poses)
