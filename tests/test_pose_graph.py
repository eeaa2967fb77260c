"""Tests of the gtsam pose graph (inaf_batch.backend.pose_graph), on a synthetic square drive.

The ground truth is a 4 x 25 m square driven in 1 m steps with 90-degree turns
(100 poses, the last one 1 m short of the start); the odometry adds a constant
yaw bias per step, so it drifts like real registration does: smoothly, in heading.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

pytest.importorskip("gtsam")

from inaf_batch.backend.pose_graph import LoopEdge, PoseGraphConfig, optimize  # noqa: E402
from inaf_batch.errors import InafError  # noqa: E402

BIAS = 1e-3  # rad of yaw per step: 0.1 rad (5.7 degrees) over the loop
# Odometry sigmas that cover that bias: a kernel only accepts loops the odometry can reach.
CONFIG = PoseGraphConfig(odometry_sigma=(5e-3, 1e-2))


def _yaw(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def _square(side: int = 25, bias: float = BIAS) -> tuple[np.ndarray, np.ndarray]:
    """(truth, odometry), each (4 * side, 4, 4)."""
    forward = np.eye(4)
    forward[0, 3] = 1.0
    truth, odom = [np.eye(4)], [np.eye(4)]
    for i in range(4 * side - 1):
        rel = forward @ _yaw(np.pi / 2 if (i + 1) % side == 0 else 0.0)
        truth.append(truth[-1] @ rel)
        odom.append(odom[-1] @ rel @ _yaw(bias))
    return np.stack(truth), np.stack(odom)


def _ate(poses: np.ndarray, truth: np.ndarray) -> float:
    return float(np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1).mean())


def _yaws(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def _true_loop(truth: np.ndarray, query: int, match: int) -> LoopEdge:
    return LoopEdge(query, match, np.linalg.inv(truth[match]) @ truth[query])


TRUTH, ODOM = _square()
GOOD = _true_loop(TRUTH, 99, 0)
WRONG = LoopEdge(75, 25, np.eye(4))  # opposite corners (35 m apart) claimed to coincide


def test_no_loops_keeps_the_odometry() -> None:
    result = optimize(ODOM, [], CONFIG)
    np.testing.assert_allclose(result.poses, ODOM, atol=1e-6)
    assert result.final_error < 1e-9
    assert result.loop_residuals.shape == (0,)


def test_one_correct_loop_removes_the_drift() -> None:
    before = _ate(ODOM, TRUTH)
    result = optimize(ODOM, [GOOD], CONFIG)
    assert before > 0.5
    assert _ate(result.poses, TRUTH) < before / 5
    np.testing.assert_allclose(result.poses[0], np.eye(4), atol=1e-6)
    assert result.final_error < result.initial_error
    assert result.loop_residuals[0] < 1.0  # accepted: within a sigma of its measurement


def test_cauchy_kernel_rejects_a_wrong_loop() -> None:
    only_good = optimize(ODOM, [GOOD], CONFIG)
    robust = optimize(ODOM, [GOOD, WRONG], CONFIG)
    plain = optimize(ODOM, [GOOD, WRONG], dataclasses.replace(CONFIG, robust="none"))

    np.testing.assert_allclose(robust.poses[:, :3, 3], only_good.poses[:, :3, 3], atol=0.01)
    assert robust.loop_residuals[0] < 1.0 and robust.loop_residuals[1] > 100.0
    assert _ate(robust.poses, TRUTH) < 0.05
    # Without the kernel the false match drags both corners together: metres of error.
    assert _ate(plain.poses, TRUTH) > 1.0
    assert _ate(plain.poses, TRUTH) > 20 * _ate(robust.poses, TRUTH)


def test_huber_kernel_limits_a_wrong_loop() -> None:
    huber = optimize(ODOM, [GOOD, WRONG], dataclasses.replace(CONFIG, robust="huber"))
    plain = optimize(ODOM, [GOOD, WRONG], dataclasses.replace(CONFIG, robust="none"))
    assert _ate(huber.poses, TRUTH) < _ate(plain.poses, TRUTH)


def test_odometry_sigmas_are_rotation_first() -> None:
    # Rigid rotations, free translations: the loop may move positions but not turn any pose.
    sigmas = np.tile([1e-6, 1e-6, 1e-6, 10.0, 10.0, 10.0], (len(ODOM) - 1, 1))
    result = optimize(ODOM, [GOOD], dataclasses.replace(CONFIG, robust="none"), odometry_sigmas=sigmas)
    np.testing.assert_allclose(_yaws(result.poses), _yaws(ODOM), atol=1e-4)
    before = np.linalg.norm(ODOM[99, :3, 3] - TRUTH[99, :3, 3])
    after = np.linalg.norm(result.poses[99, :3, 3] - TRUTH[99, :3, 3])
    assert before > 1.0 and after < 0.05


def test_isam2_matches_levenberg_marquardt() -> None:
    lm = optimize(ODOM, [GOOD], CONFIG)
    isam2 = optimize(ODOM, [GOOD], dataclasses.replace(CONFIG, optimizer="isam2"))
    np.testing.assert_allclose(isam2.poses, lm.poses, atol=1e-3)
    assert isam2.final_error == pytest.approx(lm.final_error, rel=1e-2, abs=1e-3)


def test_loop_weight_scales_the_information() -> None:
    # A weight of 4 halves the sigmas: the same residual reads twice as many sigmas.
    heavy = optimize(ODOM, [dataclasses.replace(WRONG, weight=4.0)], CONFIG)
    light = optimize(ODOM, [WRONG], CONFIG)
    assert heavy.loop_residuals[0] == pytest.approx(2 * light.loop_residuals[0], rel=0.05)


def test_rejects_bad_input() -> None:
    with pytest.raises(InafError):
        optimize(ODOM, [LoopEdge(0, 100, np.eye(4))], CONFIG)
    with pytest.raises(InafError):
        optimize(ODOM, [], CONFIG, odometry_sigmas=np.ones((3, 6)))
    with pytest.raises(InafError):
        PoseGraphConfig(robust="tukey")
