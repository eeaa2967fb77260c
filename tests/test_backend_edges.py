"""The pose graph's inputs on arrays: which loop candidates become factors, how loose each
odometry edge is, and the drift gate that refuses a loop the odometry cannot have drifted onto."""

import numpy as np
import pytest

from inaf_batch.backend.edges import DriftGate, chosen_loops, quality_sigmas


def test_quality_sigmas_grow_where_the_icp_saw_less_and_stay_within_the_clip():
    eigenvalues = np.array([[0.0] * 6, [100.0] * 6, [100.0] * 6, [1.0] * 6, [1e6] * 6])  # first row: the first scan
    sigmas = quality_sigmas(eigenvalues, np.array([0.0, 0.05, 0.05, 0.05, 0.05]), rotation=1e-4, translation=3e-2, clip=3.0)
    assert sigmas.shape == (4, 6)
    np.testing.assert_allclose(sigmas[:2], [[1e-4] * 3 + [3e-2] * 3] * 2)  # the median edge keeps the fixed sigmas
    np.testing.assert_allclose(sigmas[2], [3e-4] * 3 + [9e-2] * 3)  # 100x less information: clipped at 3x
    np.testing.assert_allclose(sigmas[3], [1e-4 / 3] * 3 + [1e-2] * 3)  # far more: clipped at 1/3


def test_chosen_loops_are_the_verified_ones_under_the_threshold():
    distances = [0.10, 0.19, 0.21, 0.05, 0.20]
    verified = [True, True, True, False, True]
    assert chosen_loops(distances, verified, 0.2) == [0, 1]
    assert chosen_loops(distances, verified, 0.0) == []
    assert chosen_loops([], [], 0.2) == []


def test_the_drift_gate_allows_more_the_further_the_car_drove_between_the_scans():
    gate = DriftGate(max_disagreement=3.0, drift_share=0.02, max_separation=10.0)
    assert gate.allowed(0.0) == 3.0
    assert gate.allowed(500.0) == pytest.approx(13.0)
    assert not gate.too_far_to_verify(12.9, 0.0) and gate.too_far_to_verify(13.1, 0.0)
    assert not gate.too_far_to_verify(22.9, 500.0) and gate.too_far_to_verify(23.1, 500.0)
