"""Absolute trajectory error (after Umeyama alignment) and relative pose error.

These complement the KITTI segment metric: ATE measures global consistency (loop closure,
accumulated drift) and works on paths of any length; RPE measures local accuracy per frame
step, free of the error accumulated before it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from inaf_batch.geometry.se3 import geodesic_angle, inverse

__all__ = ["ate_rmse", "rmse", "rpe", "rpe_rmse", "umeyama_alignment"]


def umeyama_alignment(
    source: ArrayLike, target: ArrayLike, with_scale: bool = False
) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """``(R, t, s)`` minimising ``sum |target_i - (s R source_i + t)|^2`` (Umeyama 1991).

    The sign fix on the smallest singular direction keeps R a rotation (det +1) when the best
    orthogonal fit would be a reflection. ``s`` is 1 unless ``with_scale``. Needs N >= 1;
    with fewer than 3 non-collinear points the rotation is not unique (one optimum is returned).
    """
    x = np.asarray(source, dtype=np.float64)
    y = np.asarray(target, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or x.shape != y.shape or len(x) == 0:
        raise ValueError(f"source and target must both be (N, 3) with N >= 1, got {x.shape} and {y.shape}")
    mu_x, mu_y = x.mean(axis=0), y.mean(axis=0)
    xc, yc = x - mu_x, y - mu_y
    cov = yc.T @ xc / len(x)
    U, D, Vt = np.linalg.svd(cov)
    S = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0.0:
        S[2] = -1.0
    R = (U * S) @ Vt
    s = 1.0
    if with_scale:
        var_x = float(np.mean(np.sum(xc * xc, axis=1)))
        s = float(np.dot(D, S) / var_x) if var_x > 0.0 else 1.0
    t = mu_y - s * R @ mu_x
    return R, t, s


def rmse(values: ArrayLike) -> float:
    """Root mean square; NaN for an empty input."""
    v = np.asarray(values, dtype=np.float64)
    return float(np.sqrt(np.mean(v * v))) if v.size else float("nan")


def _check(gt: ArrayLike, est: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    g = np.asarray(gt, dtype=np.float64)
    e = np.asarray(est, dtype=np.float64)
    if g.ndim != 3 or g.shape[1:] != (4, 4) or e.shape != g.shape or len(g) == 0:
        raise ValueError(f"poses must both be (N, 4, 4) with N >= 1, got {g.shape} and {e.shape}")
    return g, e


def ate_rmse(gt_poses: ArrayLike, est_poses: ArrayLike) -> float:
    """RMSE (m) of the position residuals after rigidly aligning the estimate onto the truth.

    SE(3) alignment, no scale: a LiDAR odometry's scale is observable and its error counts.
    """
    gt, est = _check(gt_poses, est_poses)
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    R, t, _ = umeyama_alignment(p_est, p_gt, with_scale=False)
    residual = p_gt - (p_est @ R.T + t)
    return rmse(np.linalg.norm(residual, axis=1))


def rpe(
    gt_poses: ArrayLike, est_poses: ArrayLike, delta: int = 1
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-pair relative pose errors for frame offset ``delta``: (translation m, rotation deg).

    ``E_i = inv(inv(gt_i) gt_{i+d}) @ (inv(est_i) est_{i+d})`` for the ``N - delta`` pairs. The
    angle is the atan2 geodesic, which is accurate for the tiny per-frame errors here (the
    devkit's acos form would read a rounding error of 1e-16 as 1e-8 rad).
    """
    gt, est = _check(gt_poses, est_poses)
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    if len(gt) <= delta:
        return np.empty(0), np.empty(0)
    d_gt = inverse(gt[:-delta]) @ gt[delta:]
    d_est = inverse(est[:-delta]) @ est[delta:]
    E = inverse(d_gt) @ d_est
    return np.linalg.norm(E[:, :3, 3], axis=1), np.degrees(geodesic_angle(E[:, :3, :3]))


def rpe_rmse(gt_poses: ArrayLike, est_poses: ArrayLike, delta: int = 1) -> tuple[float, float]:
    """RMSE of :func:`rpe`: (translation m, rotation deg); NaN when there is no pair."""
    trans, rot = rpe(gt_poses, est_poses, delta)
    return rmse(trans), rmse(rot)
