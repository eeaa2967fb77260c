"""SE(3)/SO(3) helpers and dual quaternions: round trips, edge angles, batching."""

from __future__ import annotations

import numpy as np
import pytest

from inaf_batch.geometry import dual_quaternion as dq
from inaf_batch.geometry import se3

RNG_SEED = 1234


def random_rotvecs(rng: np.random.Generator, n: int, max_angle: float = np.pi - 1e-3) -> np.ndarray:
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    return axes * rng.uniform(0.0, max_angle, size=(n, 1))


def random_poses(rng: np.random.Generator, n: int) -> np.ndarray:
    return se3.make_pose(se3.so3_exp(random_rotvecs(rng, n)), rng.normal(scale=50.0, size=(n, 3)))


def rot_axis(axis: str, angle: float) -> np.ndarray:
    v = {"x": [1.0, 0, 0], "y": [0, 1.0, 0], "z": [0, 0, 1.0]}[axis]
    return se3.so3_exp(np.array(v) * angle)


def assert_rotation(R: np.ndarray, atol: float = 1e-12) -> None:
    np.testing.assert_allclose(np.swapaxes(R, -1, -2) @ R, np.broadcast_to(np.eye(3), R.shape), atol=atol)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=atol)


# --------------------------------------------------------------------------- SO(3)


def test_hat_is_cross_product_and_vee_inverts_it():
    rng = np.random.default_rng(RNG_SEED)
    w, p = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", se3.hat(w), p), np.cross(w, p), atol=1e-14)
    np.testing.assert_array_equal(se3.vee(se3.hat(w)), w)


def test_so3_exp_matches_rodrigues_about_z():
    R = se3.so3_exp(np.array([0.0, 0.0, 0.3]))
    c, s = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(R, [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-15)


def test_so3_round_trip_random_batched():
    w = random_rotvecs(np.random.default_rng(RNG_SEED), 500)
    R = se3.so3_exp(w)
    assert_rotation(R)
    np.testing.assert_allclose(se3.so3_log(R), w, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-15, 1e-10, 1e-6, 9.9e-5, 1.01e-4])
def test_so3_round_trip_tiny_angles(angle):
    w = np.array([0.6, -0.8, 0.0]) * angle
    R = se3.so3_exp(w)
    assert_rotation(R)
    np.testing.assert_allclose(se3.so3_log(R), w, rtol=1e-9, atol=1e-300)


def test_so3_log_of_identity_is_exactly_zero():
    np.testing.assert_array_equal(se3.so3_log(np.eye(3)), np.zeros(3))


@pytest.mark.parametrize("gap", [1e-2 + 1e-6, 1e-2 - 1e-6, 1e-4, 1e-7, 1e-10])
def test_so3_round_trip_near_pi(gap):
    axis = np.array([1.0, 2.0, -2.0]) / 3.0
    w = axis * (np.pi - gap)
    R = se3.so3_exp(w)
    np.testing.assert_allclose(se3.so3_log(R), w, atol=1e-9)
    np.testing.assert_allclose(se3.so3_exp(se3.so3_log(R)), R, atol=1e-14)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
def test_so3_log_at_exactly_pi(axis):
    R = np.diag([1.0, -1.0, -1.0]) if axis == "x" else np.diag([-1.0, 1.0, -1.0]) if axis == "y" else np.diag([-1.0, -1.0, 1.0])
    w = se3.so3_log(R)
    np.testing.assert_allclose(np.linalg.norm(w), np.pi, atol=1e-15)
    np.testing.assert_allclose(se3.so3_exp(w), R, atol=1e-15)
    # Off-axis 180-degree rotation: the axis comes from the symmetric part.
    k = np.array([1.0, 1.0, 1.0]) / np.sqrt(3.0)
    R2 = 2.0 * np.outer(k, k) - np.eye(3)
    np.testing.assert_allclose(se3.so3_exp(se3.so3_log(R2)), R2, atol=1e-14)


def test_so3_log_scalar_input_near_pi_keeps_shape():
    w = np.array([0.0, 0.0, np.pi - 1e-5])
    out = se3.so3_log(se3.so3_exp(w))
    assert out.shape == (3,)
    np.testing.assert_allclose(out, w, atol=1e-12)


def test_rotation_angle_matches_devkit_and_clips():
    w = random_rotvecs(np.random.default_rng(RNG_SEED), 50)
    np.testing.assert_allclose(se3.rotation_angle(se3.so3_exp(w)), np.linalg.norm(w, axis=1), atol=1e-7)
    # A trace slightly above 3 (rounding) must give 0, not NaN.
    assert se3.rotation_angle(np.eye(3) * (1.0 + 1e-12)) == 0.0
    assert se3.rotation_angle(-np.eye(3) * (1.0 + 1e-12) + 2 * np.diag([1.0, 0, 0])) == pytest.approx(np.pi)


def test_geodesic_angle_is_accurate_for_tiny_angles_where_acos_is_not():
    R = se3.so3_exp(np.array([1e-9, 0.0, 0.0]))
    assert se3.geodesic_angle(R) == pytest.approx(1e-9, rel=1e-9)
    # acos of a trace this close to 3 cannot resolve 1e-9 rad.
    assert abs(se3.rotation_angle(R) - 1e-9) > 1e-10


# --------------------------------------------------------------------------- SE(3)


def test_se3_round_trip_random_batched():
    rng = np.random.default_rng(RNG_SEED)
    xi = np.concatenate([random_rotvecs(rng, 300), rng.normal(scale=10.0, size=(300, 3))], axis=1)
    T = se3.se3_exp(xi)
    assert T.shape == (300, 4, 4)
    np.testing.assert_array_equal(T[:, 3], np.broadcast_to([0.0, 0, 0, 1], (300, 4)))
    np.testing.assert_allclose(se3.se3_log(T), xi, atol=1e-10)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 5e-5, 2e-4, 1.0, np.pi - 1e-3, np.pi - 1e-8])
def test_se3_round_trip_edge_angles(angle):
    axis = np.array([0.0, 0.6, 0.8])
    xi = np.concatenate([axis * angle, [3.0, -40.0, 7.0]])
    T = se3.se3_exp(xi)
    np.testing.assert_allclose(se3.se3_log(T), xi, atol=1e-8)
    np.testing.assert_allclose(se3.se3_exp(se3.se3_log(T)), T, atol=1e-12)


def test_se3_exp_rotation_first_order():
    # A pure translation twist: (omega, v) = (0, v) gives translation v exactly.
    T = se3.se3_exp(np.array([0.0, 0.0, 0.0, 1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))
    np.testing.assert_array_equal(T[:3, 3], [1.0, 2.0, 3.0])
    # A pure rotation twist leaves the origin in place.
    T = se3.se3_exp(np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0]))
    np.testing.assert_array_equal(T[:3, 3], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(T[:3, :3], rot_axis("z", 0.5), atol=1e-15)


def test_se3_exp_screw_motion_known_value():
    # Rotation pi/2 about z with v = (0, 0, 1): a screw that translates by exactly (0, 0, 1)
    # (v parallel to the axis); with v = (1, 0, 0) the origin moves along a quarter circle arc.
    T = se3.se3_exp(np.array([0.0, 0.0, np.pi / 2, 0.0, 0.0, 1.0]))
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 1.0], atol=1e-15)
    T = se3.se3_exp(np.array([0.0, 0.0, np.pi / 2, 1.0, 0.0, 0.0]))
    np.testing.assert_allclose(T[:3, 3], [2 / np.pi, 2 / np.pi, 0.0], atol=1e-15)


def test_inverse_single_and_batched():
    T = random_poses(np.random.default_rng(RNG_SEED), 20)
    inv = se3.inverse(T)
    np.testing.assert_allclose(inv @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
    np.testing.assert_allclose(se3.inverse(T[3]), inv[3], atol=0)
    np.testing.assert_allclose(inv, np.linalg.inv(T), atol=1e-12)


def test_make_pose_broadcasts():
    T = se3.make_pose(np.eye(3), np.arange(6.0).reshape(2, 3))
    assert T.shape == (2, 4, 4)
    np.testing.assert_array_equal(T[1, :3, 3], [3.0, 4.0, 5.0])
    np.testing.assert_array_equal(T[:, 3], [[0, 0, 0, 1.0]] * 2)


def test_relative_poses_and_integrate_round_trip():
    P = random_poses(np.random.default_rng(RNG_SEED), 40)
    rel = se3.relative_poses(P)
    assert rel.shape == P.shape
    np.testing.assert_array_equal(rel[0], np.eye(4))
    np.testing.assert_allclose(P[4] @ rel[5], P[5], atol=1e-10)
    np.testing.assert_allclose(se3.integrate(rel, start=P[0]), P, atol=1e-9)
    # Without a start the trajectory begins at the identity.
    out = se3.integrate(rel)
    np.testing.assert_allclose(out[0], np.eye(4), atol=0)
    np.testing.assert_allclose(out, se3.inverse(P[0]) @ P, atol=1e-9)


def test_kitti_lines_round_trip_and_layout():
    lines = np.arange(24.0).reshape(2, 12)
    P = se3.kitti_lines_to_poses(lines)
    np.testing.assert_array_equal(P[0, 0], [0.0, 1.0, 2.0, 3.0])  # row-major 3x4
    np.testing.assert_array_equal(P[1, 2], [20.0, 21.0, 22.0, 23.0])
    np.testing.assert_array_equal(P[:, 3], [[0, 0, 0, 1.0]] * 2)
    np.testing.assert_array_equal(se3.poses_to_kitti_lines(P), lines)
    with pytest.raises(ValueError):
        se3.kitti_lines_to_poses(np.zeros((3, 11)))


def test_change_frame_is_conjugation_and_keeps_relative_structure():
    rng = np.random.default_rng(RNG_SEED)
    P = random_poses(rng, 10)
    Tr = random_poses(rng, 1)[0]
    Q = se3.change_frame(P, Tr)
    np.testing.assert_allclose(Q[7], np.linalg.inv(Tr) @ P[7] @ Tr, atol=1e-9)
    np.testing.assert_allclose(se3.change_frame(P, Tr[:3]), Q, atol=0)  # 3x4 accepted
    # Motions are conjugated too, so their angles are preserved.
    np.testing.assert_allclose(
        se3.rotation_angle(se3.relative_poses(Q)[:, :3, :3]),
        se3.rotation_angle(se3.relative_poses(P)[:, :3, :3]),
        atol=1e-7,
    )
    assert se3.change_frame(np.eye(4)[None], Tr)[0] == pytest.approx(np.eye(4), abs=1e-12)


def test_orthonormalize():
    rng = np.random.default_rng(RNG_SEED)
    R = se3.so3_exp(random_rotvecs(rng, 20))
    noisy = R + rng.normal(scale=1e-4, size=R.shape)
    fixed = se3.orthonormalize(noisy)
    assert_rotation(fixed, atol=1e-13)
    assert np.max(np.abs(fixed - R)) < 1e-3
    np.testing.assert_allclose(se3.orthonormalize(R), R, atol=1e-13)
    # A reflection is turned into a proper rotation (det +1), not kept.
    assert np.linalg.det(se3.orthonormalize(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


# --------------------------------------------------------------------------- quaternions


@pytest.mark.parametrize(
    "R",
    [
        np.eye(3),  # trace pivot
        rot_axis("x", np.pi - 1e-3),  # x pivot
        rot_axis("y", np.pi),  # y pivot, w == 0
        rot_axis("z", -np.pi + 1e-6),  # z pivot
        se3.so3_exp(np.array([1.0, 1.0, 1.0]) / np.sqrt(3) * np.pi),  # w == 0, off axis
    ],
)
def test_quaternion_matrix_round_trip_all_shepperd_branches(R):
    q = dq.quaternion_from_matrix(R)
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    assert q[0] >= 0.0
    np.testing.assert_allclose(dq.matrix_from_quaternion(q), R, atol=1e-14)


def test_quaternion_from_matrix_known_value_and_batch():
    q = dq.quaternion_from_matrix(rot_axis("z", np.pi / 2))
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)], atol=1e-15)
    R = se3.so3_exp(random_rotvecs(np.random.default_rng(RNG_SEED), 200, max_angle=np.pi))
    qs = dq.quaternion_from_matrix(R)
    assert qs.shape == (200, 4)
    np.testing.assert_allclose(dq.matrix_from_quaternion(qs), R, atol=1e-14)
    np.testing.assert_array_equal(qs[17], dq.quaternion_from_matrix(R[17]))


def test_matrix_from_quaternion_normalises_and_rejects_zero():
    q = np.array([1.0, 2.0, 3.0, 4.0])
    np.testing.assert_allclose(dq.matrix_from_quaternion(3.0 * q), dq.matrix_from_quaternion(q), atol=1e-15)
    assert_rotation(dq.matrix_from_quaternion(q))
    with pytest.raises(ValueError):
        dq.matrix_from_quaternion(np.zeros(4))


# --------------------------------------------------------------------------- dual quaternions


def test_dual_quaternion_round_trip_single_and_batched():
    T = random_poses(np.random.default_rng(RNG_SEED), 100)
    d = dq.from_pose(T)
    assert d.shape == (100, 8)
    np.testing.assert_allclose(dq.to_pose(d), T, atol=1e-12)
    np.testing.assert_allclose(dq.from_pose(T[42]), d[42], atol=0)
    np.testing.assert_allclose(dq.to_pose(d[42]), T[42], atol=1e-12)


def test_dual_quaternion_of_pure_translation():
    d = dq.from_pose(se3.make_pose(np.eye(3), [2.0, -4.0, 6.0]))
    np.testing.assert_allclose(d, [1.0, 0, 0, 0, 0.0, 1.0, -2.0, 3.0], atol=1e-15)


def test_dual_quaternion_is_unit():
    d = dq.from_pose(random_poses(np.random.default_rng(RNG_SEED), 50))
    np.testing.assert_allclose(np.linalg.norm(d[:, :4], axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.sum(d[:, :4] * d[:, 4:], axis=1), 0.0, atol=1e-12)


def test_normalize_restores_unit_conditions_and_pose():
    rng = np.random.default_rng(RNG_SEED)
    T = random_poses(rng, 30)
    d = dq.from_pose(T)
    bad = 2.5 * d
    bad[:, 4:] += 0.3 * bad[:, :4]  # a component of the dual part along the real part
    n = dq.normalize(bad)
    np.testing.assert_allclose(np.linalg.norm(n[:, :4], axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(np.sum(n[:, :4] * n[:, 4:], axis=1), 0.0, atol=1e-12)
    np.testing.assert_allclose(n, d, atol=1e-12)
    np.testing.assert_allclose(dq.to_pose(bad), T, atol=1e-10)
    with pytest.raises(ValueError):
        dq.normalize(np.zeros(8))


def test_sign_canonicalisation():
    T = random_poses(np.random.default_rng(RNG_SEED), 30)
    d = dq.from_pose(T)
    assert np.all(d[:, 0] >= 0.0)
    np.testing.assert_allclose(dq.to_pose(-d), T, atol=1e-12)  # -q is the same pose
    np.testing.assert_array_equal(dq.canonicalize(-d), d)
    np.testing.assert_array_equal(dq.normalize(-d)[:, 0] >= 0, True)
    # Tie at w == 0 (180 degrees): the first non-zero vector component becomes positive.
    flip = np.array([0.0, 0.0, -1.0, 0.0, 0.0, 0.5, 0.0, 0.0])
    np.testing.assert_array_equal(dq.canonicalize(flip), -flip)


def test_multiply_composes_poses_and_conjugate_inverts():
    rng = np.random.default_rng(RNG_SEED)
    A, B = random_poses(rng, 10), random_poses(rng, 10)
    ab = dq.multiply(dq.from_pose(A), dq.from_pose(B))
    np.testing.assert_allclose(dq.to_pose(ab), A @ B, atol=1e-10)
    np.testing.assert_allclose(dq.to_pose(dq.conjugate(dq.from_pose(A))), se3.inverse(A), atol=1e-10)
