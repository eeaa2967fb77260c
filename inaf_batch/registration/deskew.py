"""Undoing the rolling sweep: a LiDAR turn takes a while (0.1 s at 10 Hz, 0.05 s at 20 Hz) while
the vehicle moves, so each point is in the sensor frame of its own capture time. Given the sensor's
velocity (the constant-velocity estimate: the last motion over the time it took, from the scan
stamps) and each point's time relative to the scan's stamp, move every point into the sensor frame
at the stamp. Nothing assumes a rate: a 20 Hz sensor, or a dropped frame (two scans 0.2 s apart at
10 Hz), gets the motion its own stamps and point times say."""

from __future__ import annotations

import numpy as np

from inaf_batch.geometry import se3

from .icp import FrameRegistration, IcpConfig, ScanToMapOdometry


def deskew(points: np.ndarray, point_time: np.ndarray, velocity: np.ndarray, dtype: type = np.float64) -> np.ndarray:
    """(N, 3) points at their capture times -> the sensor frame at the stamp, computed in ``dtype``.

    velocity is the twist xi = (omega, v), rad/s and m/s, of :func:`constant_velocity`. A point taken
    tau seconds after the stamp (before it where tau < 0) was seen from exp(tau xi). All those
    poses share one rotation axis, so exp(tau xi) has a closed form per point: Rodrigues' rotation
    by tau*theta, and the translation tau v + a(tau) (w x v) + b(tau) (w x (w x v)). Exact, no loops.
    float32 is for whole scans that stay float32 (1.6x faster; within 20 um of float64 at 100 m)."""
    xyz = np.asarray(points[:, :3], dtype=dtype)
    if len(xyz) == 0:
        return xyz
    omega, v = np.asarray(velocity[:3], dtype=np.float64), np.asarray(velocity[3:], dtype=np.float64)
    s = np.asarray(point_time, dtype=dtype)[:, None]
    theta = float(np.linalg.norm(omega))
    if theta < 1e-9:
        return xyz + s * v.astype(dtype)
    axis = (omega / theta).astype(dtype)
    angle = s * dtype(theta)
    cos, sin = np.cos(angle), np.sin(angle)
    rotated = xyz * cos + _cross(axis, xyz) * sin + (xyz @ axis)[:, None] * axis * (1.0 - cos)
    w_v = np.cross(omega, v)
    w_w_v = np.cross(omega, w_v)
    translation = s * v.astype(dtype) + ((1.0 - cos) / dtype(theta**2)) * w_v.astype(dtype) + ((angle - sin) / dtype(theta**3)) * w_w_v.astype(dtype)
    return rotated + translation


def constant_velocity(motion: np.ndarray, dt: float | None, point_time: np.ndarray) -> np.ndarray:
    """The twist (rad/s, m/s) of a sensor that moved by ``motion`` (T_{t-1,t}) in the ``dt`` s
    between two scans' stamps. Without a usable ``dt`` (no stamps, or stamps that do not increase)
    the span of the scan's own point times stands in: a spinning LiDAR sweeps back to back."""
    if dt is None or not dt > 0:
        dt = float(np.ptp(point_time)) if len(point_time) else 0.0
    return se3.se3_log(motion) / dt if dt > 0 else np.zeros(6)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b_i for one vector a and (N, 3) b, column by column (faster than np.cross here)."""
    out = np.empty_like(b)
    out[:, 0] = a[1] * b[:, 2] - a[2] * b[:, 1]
    out[:, 1] = a[2] * b[:, 0] - a[0] * b[:, 2]
    out[:, 2] = a[0] * b[:, 1] - a[1] * b[:, 0]
    return out


class DeskewingOdometry:
    """:class:`ScanToMapOdometry` on rolling-sweep scans: each scan is deskewed with the
    constant velocity (the last motion over the time between its two stamps) before it is registered.

    The first scan has no motion estimate, so it is registered as captured; once the second scan
    gives the first motion, both are deskewed with it and registered again on a fresh map. Without
    that, a drive that starts moving leaves its smeared first scan in the local map, and the next
    frames' ICP inherits the smear (0.27 m of forward error on one frame of the demo loop at 9 m/s).
    Scans without point times are registered as they are.
    """

    def __init__(self, config: IcpConfig = IcpConfig()) -> None:
        self.config = config
        self.odometry = ScanToMapOdometry(config)
        self._first_scan: tuple[np.ndarray, np.ndarray, float | None] | None = None

    def register_frame(self, points: np.ndarray, point_time: np.ndarray | None = None, stamp: float | None = None) -> FrameRegistration:
        """Register one scan ((N, 3) sensor frame, per-point times in s from its stamp or None, the
        stamp in s: the time between stamps turns the last motion into a velocity)."""
        odometry = self.odometry
        if point_time is None or odometry.frames == 0:
            if point_time is not None:
                self._first_scan = (points, point_time, stamp)
            return odometry.register_frame(points, stamp)
        if odometry.frames > 1 or self._first_scan is None:
            return self._register_deskewed(points, point_time, self._velocity(point_time), stamp)
        first = odometry.register_frame(points, stamp)
        velocity = self._velocity(point_time)
        self.odometry = ScanToMapOdometry(self.config)
        self.odometry.threshold = odometry.threshold  # the start's deviation from standing still is a real sample
        first_points, first_time, first_stamp = self._first_scan
        self._register_deskewed(first_points, first_time, velocity, first_stamp)
        self.odometry.last_delta, self.odometry.last_dt = first.relative, odometry.last_dt
        self._first_scan = None
        return self._register_deskewed(points, point_time, velocity, stamp)

    def _register_deskewed(self, points: np.ndarray, point_time: np.ndarray, velocity: np.ndarray, stamp: float | None) -> FrameRegistration:
        # Only the points the map takes are deskewed (chosen by their captured positions): a fifth of
        # the scan, and the deskew cost 18 ms a scan on all of them.
        keep = self.odometry.map_point_indices(points)
        return self.odometry.register_map_points(deskew(points[keep], point_time[keep], velocity), stamp)

    def _velocity(self, point_time: np.ndarray) -> np.ndarray:
        return constant_velocity(self.odometry.last_delta, self.odometry.last_dt, point_time)


def sweep_motions(poses: np.ndarray, stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) world poses of consecutive scans and their (N,) stamps -> each scan's motion since
    the scan before, T_{t-1,t}, and the seconds it took (for :func:`constant_velocity`). The first
    scan has no predecessor and takes the second's (the speed it was moving at)."""
    motions = se3.relative_poses(poses)
    intervals = np.diff(np.asarray(stamps, dtype=np.float64), prepend=np.nan)
    if len(motions) > 1:
        motions[0], intervals[0] = motions[1], intervals[1]
    return motions, intervals
