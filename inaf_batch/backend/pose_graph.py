"""Pose-graph optimisation of the backend: odometry chain plus Scan Context loop edges.

The paper's backend closes loops with miniSAM; this one builds the same graph
in gtsam: a prior pinning pose 0 (the gauge), a ``BetweenFactorPose3`` per
odometry step and one per loop edge, solved by Levenberg-Marquardt in one batch
(or by ISAM2, frame by frame, as an online system would).

Only the loop factors get a robust kernel.  Odometry edges come from the
registration of consecutive scans and are trusted; loop edges come from a
place-recognition descriptor and a single false match (perceptual aliasing)
would otherwise bend the whole trajectory onto it.  A Cauchy kernel makes the
cost of an edge grow only logarithmically in its whitened residual, so an edge
that contradicts the odometry by many sigmas pulls with almost no force.  The
flip side: a correct loop is only accepted when closing it costs the odometry
less than that logarithm, i.e. when the sigmas describe the real drift.

gtsam orders the Pose3 tangent space rotation first: every sigma vector here is
``[rx, ry, rz, tx, ty, tz]`` (rad, m).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np

from inaf_batch.errors import InafError

__all__ = ["LoopEdge", "OptimizedGraph", "PoseGraphConfig", "optimize"]

_ROBUST = ("cauchy", "huber", "none")
_OPTIMIZERS = ("lm", "isam2")


@dataclass(frozen=True)
class PoseGraphConfig:
    """Noise and solver settings; each sigma pair is (rotation rad, translation m)."""

    prior_sigma: tuple[float, float] = (1e-6, 1e-6)
    odometry_sigma: tuple[float, float] = (1e-3, 1e-2)  # used when no per-edge sigmas are given
    loop_sigma: tuple[float, float] = (2e-3, 3e-2)
    robust: str = "cauchy"  # kernel on loop factors only: "cauchy" | "huber" | "none"
    robust_scale: float = 1.0  # kernel scale, in whitened units (sigmas)
    optimizer: str = "lm"  # "lm" | "isam2"
    max_iterations: int = 100

    def __post_init__(self) -> None:
        if self.robust not in _ROBUST:
            raise InafError(f"robust must be one of {_ROBUST}, got {self.robust!r}")
        if self.optimizer not in _OPTIMIZERS:
            raise InafError(f"optimizer must be one of {_OPTIMIZERS}, got {self.optimizer!r}")
        if self.robust_scale <= 0 or self.max_iterations < 1:
            raise InafError("robust_scale must be > 0 and max_iterations >= 1")
        for name in ("prior_sigma", "odometry_sigma", "loop_sigma"):
            if min(getattr(self, name)) <= 0:
                raise InafError(f"{name} must be positive")


@dataclass(frozen=True)
class LoopEdge:
    """A loop closure: ``relative = inv(T_match) @ T_query``, the query's pose in the match's frame.

    ``weight`` scales the edge's information (sigmas divided by ``sqrt(weight)``),
    e.g. from the descriptor distance or the registration fitness.
    """

    query: int
    match: int
    relative: np.ndarray = field(repr=False)
    weight: float = 1.0


@dataclass(frozen=True)
class OptimizedGraph:
    """The optimised trajectory and how the solve went.

    ``loop_residuals[k]`` is the Mahalanobis norm of loop ``k``'s residual after
    optimisation (its own sigmas, before the kernel): a few sigmas for an accepted
    loop, far more for one the kernel down-weighted.
    """

    poses: np.ndarray  # (N, 4, 4)
    initial_error: float
    final_error: float
    iterations: int  # LM iterations, or ISAM2 update calls
    loop_residuals: np.ndarray  # (len(loops),)


def _sigmas(pair: tuple[float, float]) -> np.ndarray:
    rot, trans = pair
    return np.array([rot, rot, rot, trans, trans, trans], dtype=float)


def _pose(matrix: np.ndarray) -> gtsam.Pose3:
    m = np.asarray(matrix, dtype=float)
    # Integrated odometry drifts off SO(3) by round-off; project back before handing it to gtsam.
    return gtsam.Pose3(gtsam.Rot3.ClosestTo(m[:3, :3]), m[:3, 3].copy())


def _loop_noise(sigmas: np.ndarray, config: PoseGraphConfig) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Diagonal.Sigmas(sigmas)
    if config.robust == "none":
        return base
    kernel = (
        gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_scale)
        if config.robust == "cauchy"
        else gtsam.noiseModel.mEstimator.Huber.Create(config.robust_scale)
    )
    return gtsam.noiseModel.Robust.Create(kernel, base)


def optimize(
    odometry_poses: np.ndarray,
    loops: Sequence[LoopEdge] = (),
    config: PoseGraphConfig = PoseGraphConfig(),
    odometry_sigmas: np.ndarray | None = None,
) -> OptimizedGraph:
    """Optimise the pose graph whose initial values are the integrated odometry ``(N, 4, 4)``.

    ``odometry_sigmas`` ``(N-1, 6)`` gives per-edge sigmas in gtsam order
    ``[rx, ry, rz, tx, ty, tz]`` (e.g. from the registration's covariance);
    without it every edge uses ``config.odometry_sigma``.
    """
    odom = np.asarray(odometry_poses, dtype=float)
    if odom.ndim != 3 or odom.shape[1:] != (4, 4) or len(odom) == 0:
        raise InafError(f"odometry_poses must be (N, 4, 4), got {odom.shape}")
    n = len(odom)
    if odometry_sigmas is None:
        edge_sigmas = np.tile(_sigmas(config.odometry_sigma), (max(n - 1, 0), 1))
    else:
        edge_sigmas = np.asarray(odometry_sigmas, dtype=float)
        if edge_sigmas.shape != (n - 1, 6) or not np.all(edge_sigmas > 0):
            raise InafError(f"odometry_sigmas must be positive (N-1, 6) = ({n - 1}, 6), got {edge_sigmas.shape}")
    for k, loop in enumerate(loops):
        if not (0 <= loop.query < n and 0 <= loop.match < n) or loop.query == loop.match:
            raise InafError(f"loop {k}: indices ({loop.query}, {loop.match}) invalid for {n} poses")
        if loop.weight <= 0 or np.shape(loop.relative) != (4, 4):
            raise InafError(f"loop {k}: needs a 4x4 relative pose and a positive weight")

    poses = [_pose(m) for m in odom]
    prior = gtsam.PriorFactorPose3(0, poses[0], gtsam.noiseModel.Diagonal.Sigmas(_sigmas(config.prior_sigma)))
    odometry = [
        gtsam.BetweenFactorPose3(
            i, i + 1, poses[i].between(poses[i + 1]), gtsam.noiseModel.Diagonal.Sigmas(edge_sigmas[i])
        )
        for i in range(n - 1)
    ]
    loop_sigmas = [_sigmas(config.loop_sigma) / np.sqrt(loop.weight) for loop in loops]
    loop_factors = [
        gtsam.BetweenFactorPose3(loop.match, loop.query, _pose(loop.relative), _loop_noise(s, config))
        for loop, s in zip(loops, loop_sigmas)
    ]

    graph = gtsam.NonlinearFactorGraph()
    for factor in [prior, *odometry, *loop_factors]:
        graph.add(factor)
    initial = gtsam.Values()
    for i, p in enumerate(poses):
        initial.insert(i, p)

    if config.optimizer == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(config.max_iterations)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        result = optimizer.optimize()
        iterations = optimizer.iterations()
    else:
        result, iterations = _isam2(poses, prior, odometry, loops, loop_factors, config)

    loop_residuals = np.array(
        [np.linalg.norm(f.unwhitenedError(result) / s) for f, s in zip(loop_factors, loop_sigmas)], dtype=float
    )
    return OptimizedGraph(
        poses=np.stack([result.atPose3(i).matrix() for i in range(n)]),
        initial_error=float(graph.error(initial)),
        final_error=float(graph.error(result)),
        iterations=int(iterations),
        loop_residuals=loop_residuals,
    )


def _isam2(
    poses: list[gtsam.Pose3],
    prior: gtsam.PriorFactorPose3,
    odometry: list[gtsam.BetweenFactorPose3],
    loops: Sequence[LoopEdge],
    loop_factors: list[gtsam.BetweenFactorPose3],
    config: PoseGraphConfig,
) -> tuple[gtsam.Values, int]:
    """Feed the graph frame by frame, as an online system would, then relinearise to convergence.

    A new frame is initialised from the current estimate of the previous one composed
    with its odometry step, not from the raw integrated odometry: after a loop has
    corrected the past, the raw value would be far from where the graph now puts it.
    """
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(1e-4)
    params.relinearizeSkip = 1
    isam = gtsam.ISAM2(params)
    by_frame: dict[int, list[gtsam.BetweenFactorPose3]] = {}
    for loop, factor in zip(loops, loop_factors):
        by_frame.setdefault(max(loop.query, loop.match), []).append(factor)

    updates = 0
    estimate = poses[0]
    for i, pose in enumerate(poses):
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if i == 0:
            factors.add(prior)
            values.insert(0, pose)
        else:
            factors.add(odometry[i - 1])
            estimate = isam.calculateEstimatePose3(i - 1).compose(odometry[i - 1].measured())
            values.insert(i, estimate)
        for factor in by_frame.get(i, ()):
            factors.add(factor)
        isam.update(factors, values)
        updates += 1
    # Each update relinearises once; a loop closed late needs a few more passes to converge.
    previous = isam.calculateEstimate()
    for _ in range(config.max_iterations):
        isam.update()
        updates += 1
        current = isam.calculateEstimate()
        step = max(
            np.abs(gtsam.Pose3.Logmap(previous.atPose3(k).between(current.atPose3(k)))).max() for k in range(len(poses))
        )
        previous = current
        if step < 1e-9:
            break
    return previous, updates
