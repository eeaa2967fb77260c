"""Undoing the rolling sweep: a LiDAR turn takes 0.1 s while the vehicle moves, so each point is in
the sensor frame of its own capture time. Given the motion over one frame (the constant-velocity
estimate) and each point's time relative to the scan's stamp, move every point into the sensor
frame at the stamp."""

from __future__ import annotations

import numpy as np

from inaf_batch.geometry import se3

from .icp import FrameRegistration, IcpConfig, ScanToMapOdometry


def deskew(points: np.ndarray, point_time: np.ndarray, frame_motion: np.ndarray, period_s: float = 0.1) -> np.ndarray:
    """(N, 3) points at their capture times -> the sensor frame at the stamp.

    frame_motion is T_{t-1,t}, the sensor's motion over one period. A point taken tau seconds after
    the stamp was seen from exp(s xi) with s = tau / period and xi = log(frame_motion). All those
    poses share one rotation axis, so exp(s xi) has a closed form per point: Rodrigues' rotation
    by s*theta, and the translation s v + a(s) (w x v) + b(s) (w x (w x v)). Exact, no loops."""
    xyz = np.asarray(points[:, :3], dtype=np.float64)
    if len(xyz) == 0:
        return xyz
    xi = se3.se3_log(frame_motion)
    omega, v = xi[:3], xi[3:]
    s = (np.asarray(point_time, dtype=np.float64) / period_s)[:, None]
    theta = float(np.linalg.norm(omega))
    if theta < 1e-9:
        return xyz + s * v
    axis = omega / theta
    angle = s * theta
    cos, sin = np.cos(angle), np.sin(angle)
    rotated = xyz * cos + _cross(axis, xyz) * sin + (xyz @ axis)[:, None] * axis * (1.0 - cos)
    w_v = np.cross(omega, v)
    w_w_v = np.cross(omega, w_v)
    translation = s * v + ((1.0 - cos) / theta**2) * w_v + ((angle - sin) / theta**3) * w_w_v
    return rotated + translation


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b_i for one vector a and (N, 3) b, column by column (faster than np.cross here)."""
    out = np.empty_like(b)
    out[:, 0] = a[1] * b[:, 2] - a[2] * b[:, 1]
    out[:, 1] = a[2] * b[:, 0] - a[0] * b[:, 2]
    out[:, 2] = a[0] * b[:, 1] - a[1] * b[:, 0]
    return out


class DeskewingOdometry:
    """:class:`ScanToMapOdometry` on rolling-sweep scans: each scan is deskewed with the
    constant-velocity motion before it is registered.

    The first scan has no motion estimate, so it is registered as captured; once the second scan
    gives the first motion, both are deskewed with it and registered again on a fresh map. Without
    that, a drive that starts moving leaves its smeared first scan in the local map, and the next
    frames' ICP inherits the smear (0.27 m of forward error on one frame of the demo loop at 9 m/s).
    Scans without point times are registered as they are.
    """

    def __init__(self, config: IcpConfig = IcpConfig()) -> None:
        self.config = config
        self.odometry = ScanToMapOdometry(config)
        self._first_scan: tuple[np.ndarray, np.ndarray] | None = None

    def register_frame(self, points: np.ndarray, point_time: np.ndarray | None = None) -> FrameRegistration:
        """Register one scan ((N, 3) sensor frame, per-point times in s from its stamp, or None)."""
        odometry = self.odometry
        if point_time is None or odometry.frames == 0:
            if point_time is not None:
                self._first_scan = (points, point_time)
            return odometry.register_frame(points)
        if odometry.frames > 1 or self._first_scan is None:
            return odometry.register_frame(deskew(points, point_time, odometry.last_delta))
        first_motion = odometry.register_frame(points).relative
        self.odometry = ScanToMapOdometry(self.config)
        self.odometry.threshold = odometry.threshold  # the start's deviation from standing still is a real sample
        self.odometry.register_frame(deskew(*self._first_scan, first_motion))
        self.odometry.last_delta = first_motion
        self._first_scan = None
        return self.odometry.register_frame(deskew(points, point_time, first_motion))


def sweep_motions(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) world poses of consecutive scans -> each scan's motion over its sweep, T_{t-1,t}.
    The first scan has no predecessor and takes the second's motion (the speed it was moving at)."""
    motions = se3.relative_poses(poses)
    if len(motions) > 1:
        motions[0] = motions[1]
    return motions
