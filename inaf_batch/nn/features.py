"""The ICP-QE branch's input vector, from the geometric stage's per-scan columns (numpy).

Counts and eigenvalues span orders of magnitude, so they enter as logarithms; the encoder then
normalises every feature by the training set's mean and deviation."""

from __future__ import annotations

import numpy as np

ICP_FEATURE_NAMES = (
    "dq_rw", "dq_rx", "dq_ry", "dq_rz", "dq_dw", "dq_dx", "dq_dy", "dq_dz",
    "fitness", "inlier_rmse", "log_correspondences",
    "log_eig0", "log_eig1", "log_eig2", "log_eig3", "log_eig4", "log_eig5",
    "iterations",
)
ICP_FEATURES = len(ICP_FEATURE_NAMES)
ICP_QUALITY = slice(8, 17)  # fitness to the eigenvalues: how well the registration is determined, not the motion


def icp_features(dual_quaternion: np.ndarray, fitness: np.ndarray, inlier_rmse: np.ndarray, correspondences: np.ndarray,
                 eigenvalues: np.ndarray, iterations: np.ndarray) -> np.ndarray:
    """(N, 18) float32: the dual quaternion (8), fitness, inlier RMSE, log(1 + correspondences),
    log10 of the six point-to-plane eigenvalues (floored at 1e-12) and the iteration count."""
    return np.column_stack(
        [
            np.asarray(dual_quaternion, dtype=np.float64).reshape(-1, 8),
            fitness,
            inlier_rmse,
            np.log1p(np.asarray(correspondences, dtype=np.float64)),
            np.log10(np.maximum(np.asarray(eigenvalues, dtype=np.float64).reshape(-1, 6), 1e-12)),
            iterations,
        ]
    ).astype(np.float32)
