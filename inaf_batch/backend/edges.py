"""What goes into the pose graph: which loop candidates become loop factors, and how loose each
odometry edge is when its ICP saw less of the scene. On arrays, so that they are tested without
a cache or a run."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def quality_sigmas(eigenvalues: np.ndarray, inlier_rmse: np.ndarray, rotation: float, translation: float,
                   clip: float = 3.0) -> np.ndarray:
    """(N-1, 6) sigmas of the N-1 odometry edges of N scans, rotation first, from each scan's ICP
    normal-matrix ``eigenvalues`` (N, 6) and ``inlier_rmse`` (N,) (scan 0 has no edge): the fixed
    sigmas scaled per edge by sqrt(median(I) / I), where I = smallest eigenvalue / inlier RMSE^2 is
    the edge's information in its weakest direction; clipped to [1/clip, clip] times the fixed ones."""
    information = np.maximum(eigenvalues[1:, 0], 1e-9) / np.maximum(inlier_rmse[1:], 1e-3) ** 2
    scale = np.clip(np.sqrt(np.median(information) / information), 1.0 / clip, clip)
    return scale[:, None] * np.array([rotation] * 3 + [translation] * 3)


def chosen_loops(distances: Sequence[float], verified: Sequence[bool], threshold: float) -> list[int]:
    """Indices of the loop candidates that become loop factors: verified and closer than ``threshold``."""
    return [i for i, (distance, ok) in enumerate(zip(distances, verified)) if ok and distance < threshold]


@dataclass(frozen=True)
class DriftGate:
    """How far from the odometry's guess a loop may land: ``max_disagreement`` plus ``drift_share``
    of the path driven between its two scans (the drift a loop may correct). A candidate the
    odometry puts further apart than that plus ``max_separation`` is a look-alike place, not worth
    verifying."""

    max_disagreement: float  # m
    drift_share: float
    max_separation: float  # m

    def allowed(self, travelled_between: float) -> float:
        """m a verified loop may lie from the odometry's guess."""
        return self.max_disagreement + self.drift_share * travelled_between

    def too_far_to_verify(self, apart: float, travelled_between: float) -> bool:
        return apart > self.allowed(travelled_between) + self.max_separation
