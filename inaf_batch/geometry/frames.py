"""Moving an odometry estimate (sensor frame of its first scan) into the ground truth's frame."""

from __future__ import annotations

import numpy as np


def sensor_to_reference(poses: np.ndarray, sensor_to_ref: np.ndarray, first_reference_pose: np.ndarray | None = None) -> np.ndarray:
    """C_i = C_0 Tr L_i Tr^-1: with L_i the sensor-frame poses (L_0 = I), Tr the sensor -> reference
    transform (KITTI's velodyne -> camera) and C_0 the reference pose of the first scan (identity
    when there is no ground truth), so the estimate overlays the ground truth it is compared with."""
    tr = np.asarray(sensor_to_ref, dtype=np.float64).reshape(4, 4)
    start = np.eye(4) if first_reference_pose is None else np.asarray(first_reference_pose, dtype=np.float64)
    return start @ tr @ np.asarray(poses, dtype=np.float64) @ np.linalg.inv(tr)
