"""A LiDAR's vertical-angle calibration error, undone on the points.

A spinning LiDAR whose beams all sit `offset` too low sees a flat world as a shallow cone. Raising
each return's elevation by `offset` (a rotation about the horizontal axis perpendicular to its
ray, range and azimuth kept) undoes it. KISS-ICP's, CT-ICP's and IMLS-SLAM's KITTI loaders apply
0.205-0.22 degrees to KITTI's HDL-64 scans in this way."""

from __future__ import annotations

import numpy as np


def raise_elevation(points: np.ndarray, offset_deg: float) -> np.ndarray:
    """(N, >=3) points in the sensor frame -> the same points with every elevation raised by
    `offset_deg`; extra columns (intensity) are kept. Closed form of the rotation by `offset`
    about p x z: horizontal components scale by cos(o) - sin(o) z / rho, z becomes
    z cos(o) + rho sin(o), with rho the horizontal range (points on the axis stay)."""
    if offset_deg == 0.0 or len(points) == 0:
        return points
    angle = np.radians(offset_deg)
    xyz = points[:, :3].astype(np.float64)
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    tan_elevation = np.divide(xyz[:, 2], rho, out=np.zeros_like(rho), where=rho > 0)
    scale = np.where(rho > 0, np.cos(angle) - np.sin(angle) * tan_elevation, 1.0)
    out = points.copy()
    out[:, 0] = xyz[:, 0] * scale
    out[:, 1] = xyz[:, 1] * scale
    out[:, 2] = np.where(rho > 0, xyz[:, 2] * np.cos(angle) + rho * np.sin(angle), xyz[:, 2])
    return out
