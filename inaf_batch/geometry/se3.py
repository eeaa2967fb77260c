"""SE(3) and SO(3) helpers on float64 numpy arrays.

Poses are 4x4 homogeneous matrices mapping points from the body frame to the world frame, so
composition is plain matrix product and ``P_i = P_{i-1} @ T_{i-1,i}``. Most functions accept
leading batch dimensions (``(..., 4, 4)``, ``(..., 3, 3)``, ``(..., 3)``) because trajectories
are processed whole; the only inherently sequential operation is :func:`integrate`.

Tangent vectors are ``xi = (omega, v)``: rotation first, as gtsam's ``Pose3`` orders them, so
vectors and covariances can be passed to gtsam without permutation.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "change_frame",
    "geodesic_angle",
    "hat",
    "integrate",
    "inverse",
    "kitti_lines_to_poses",
    "make_pose",
    "orthonormalize",
    "poses_to_kitti_lines",
    "relative_poses",
    "rotation_angle",
    "se3_exp",
    "se3_log",
    "so3_exp",
    "so3_log",
    "vee",
]

Array = NDArray[np.float64]

# Below this angle (rad) the closed-form coefficients lose precision and Taylor series are used.
_SMALL_ANGLE = 1e-4
# Above pi minus this margin the antisymmetric part of R is too small to give the axis reliably.
_NEAR_PI = 1e-2


def _f64(x: ArrayLike) -> Array:
    return np.asarray(x, dtype=np.float64)


def hat(w: ArrayLike) -> Array:
    """Skew-symmetric matrix ``[w]x`` of ``(..., 3)`` vectors, so that ``hat(w) @ p == w x p``."""
    w = _f64(w)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def vee(m: ArrayLike) -> Array:
    """Inverse of :func:`hat` for ``(..., 3, 3)``; uses the antisymmetric part only."""
    m = _f64(m)
    return 0.5 * np.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        axis=-1,
    )


def make_pose(R: ArrayLike, t: ArrayLike) -> Array:
    """Homogeneous ``(..., 4, 4)`` pose from rotations ``(..., 3, 3)`` and translations ``(..., 3)``."""
    R, t = _f64(R), _f64(t)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def inverse(T: ArrayLike) -> Array:
    """Rigid inverse ``[R^T, -R^T t]`` of ``(..., 4, 4)`` poses.

    Exact only for orthonormal R; the KITTI metric uses a general inverse instead because the
    published ground truth is rounded to 7 digits and is not exactly orthonormal.
    """
    T = _f64(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    return make_pose(Rt, -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3]))


def rotation_angle(R: ArrayLike) -> Array | float:
    """Rotation angle in rad exactly as the KITTI devkit's ``rotationError``.

    ``acos(clip(0.5 * (trace - 1), -1, 1))``: cheap and what the benchmark reports, but
    ill-conditioned near 0 (an error of e in the trace gives sqrt(e) in the angle); use
    :func:`geodesic_angle` where small angles matter.
    """
    R = _f64(R)
    d = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return np.arccos(np.clip(d, -1.0, 1.0))


def geodesic_angle(R: ArrayLike) -> Array | float:
    """Rotation angle in rad via ``atan2(|vee(R)|, (trace - 1) / 2)``: accurate over [0, pi].

    Unlike ``acos`` it stays exact for tiny angles and ignores small symmetric
    (non-orthonormality) errors, such as ``R^T R`` of a rounded rotation.
    """
    R = _f64(R)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    s = np.linalg.norm(vee(R), axis=-1)
    return np.arctan2(s, c)


def so3_exp(w: ArrayLike) -> Array:
    """Rodrigues' formula for rotation vectors ``(..., 3)`` -> ``(..., 3, 3)``."""
    w = _f64(w)
    theta = np.linalg.norm(w, axis=-1)
    th2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - np.cos(safe)) / (safe * safe))
    K = hat(w)
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: ArrayLike) -> Array:
    """Rotation vector ``(..., 3)`` of rotations ``(..., 3, 3)``, with angle in [0, pi].

    The angle comes from atan2 (accurate everywhere). Away from pi the axis comes from the
    antisymmetric part; near pi, where that part vanishes, from the largest column of the
    symmetric part ``(R + R^T)/2 - cos(theta) I = (1 - cos(theta)) k k^T``, signed by the
    antisymmetric part. At exactly pi the sign is arbitrary (both are valid logs).
    """
    R = _f64(R)
    s_vec = vee(R)  # = sin(theta) * axis
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    s = np.linalg.norm(s_vec, axis=-1)
    theta = np.arctan2(s, c)

    small = theta < _SMALL_ANGLE
    th2 = theta * theta
    safe_s = np.where(s > 0.0, s, 1.0)
    # theta / sin(theta), with its series near 0.
    scale = np.where(small, 1.0 + th2 / 6.0 + 7.0 * th2 * th2 / 360.0, theta / safe_s)
    w = scale[..., None] * s_vec

    near_pi = theta > np.pi - _NEAR_PI
    if np.any(near_pi):
        Rn, cn, thn, sv = R[near_pi], c[near_pi], theta[near_pi], s_vec[near_pi]
        B = 0.5 * (Rn + np.swapaxes(Rn, -1, -2)) - cn[:, None, None] * np.eye(3)
        j = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        col = B[np.arange(len(j)), :, j]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sign = np.where(np.einsum("ni,ni->n", axis, sv) < 0.0, -1.0, 1.0)
        w[near_pi] = (sign * thn)[:, None] * axis
    return w


def _v_coefficients(theta: Array) -> tuple[Array, Array]:
    """``(1 - cos t)/t^2`` and ``(t - sin t)/t^3`` of the SE(3) left Jacobian, series near 0."""
    th2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, (1.0 - np.cos(safe)) / safe**2)
    c = np.where(small, 1.0 / 6.0 - th2 / 120.0 + th2 * th2 / 5040.0, (safe - np.sin(safe)) / safe**3)
    return b, c


def se3_exp(xi: ArrayLike) -> Array:
    """Exponential of twists ``xi = (omega, v)`` ``(..., 6)`` -> poses ``(..., 4, 4)``."""
    xi = _f64(xi)
    w, v = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)
    b, c = _v_coefficients(theta)
    K = hat(w)
    V = np.eye(3) + b[..., None, None] * K + c[..., None, None] * (K @ K)
    return make_pose(so3_exp(w), np.einsum("...ij,...j->...i", V, v))


def se3_log(T: ArrayLike) -> Array:
    """Logarithm of poses ``(..., 4, 4)`` -> twists ``(omega, v)`` ``(..., 6)``.

    Uses the closed-form inverse of the left Jacobian,
    ``V^-1 = I - W/2 + (1/t^2) (1 - t sin t / (2 (1 - cos t))) W^2``, with its series near 0.
    """
    T = _f64(T)
    w = so3_log(T[..., :3, :3])
    theta = np.linalg.norm(w, axis=-1)
    th2 = theta * theta
    small = theta < _SMALL_ANGLE
    safe = np.where(small, 1.0, theta)
    coef = np.where(
        small,
        1.0 / 12.0 + th2 / 720.0 + th2 * th2 / 30240.0,
        (1.0 - safe * np.sin(safe) / (2.0 * (1.0 - np.cos(safe)))) / (safe * safe),
    )
    W = hat(w)
    V_inv = np.eye(3) - 0.5 * W + coef[..., None, None] * (W @ W)
    v = np.einsum("...ij,...j->...i", V_inv, T[..., :3, 3])
    return np.concatenate([w, v], axis=-1)


def relative_poses(poses: ArrayLike) -> Array:
    """Per-frame motions ``T_{i-1,i} = inv(P_{i-1}) @ P_i`` of ``(N, 4, 4)`` poses.

    The result has length N with the identity first, so it lines up with the input frames and
    :func:`integrate` with ``start=poses[0]`` restores the input.
    """
    P = _f64(poses)
    rel = np.empty_like(P)
    rel[0] = np.eye(4)
    if len(P) > 1:
        rel[1:] = inverse(P[:-1]) @ P[1:]
    return rel


def integrate(relatives: ArrayLike, start: ArrayLike | None = None) -> Array:
    """Cumulative product ``P_0 = start @ rel_0``, ``P_i = P_{i-1} @ rel_i`` (start: identity).

    The inverse of :func:`relative_poses`; sequential by nature, so a plain loop. No
    re-orthonormalisation: a relative rotation with scale 1 + e (e.g. from rounded ground truth)
    compounds to (1 + e)^N, which the KITTI metric's acos then reads wrongly; pass rotations
    through :func:`orthonormalize` first when they are not exact.
    """
    rel = _f64(relatives)
    out = np.empty_like(rel)
    current = np.eye(4) if start is None else _f64(start)
    for i in range(len(rel)):
        current = current @ rel[i]
        out[i] = current
    return out


def kitti_lines_to_poses(lines: ArrayLike) -> Array:
    """``(N, 12)`` rows of row-major 3x4 matrices (the KITTI poses format) -> ``(N, 4, 4)``."""
    a = _f64(lines)
    if a.ndim != 2 or a.shape[1] != 12:
        raise ValueError(f"expected an (N, 12) array, got shape {a.shape}")
    T = np.zeros((len(a), 4, 4))
    T[:, :3, :] = a.reshape(-1, 3, 4)
    T[:, 3, 3] = 1.0
    return T


def poses_to_kitti_lines(poses: ArrayLike) -> Array:
    """``(N, 4, 4)`` poses -> ``(N, 12)`` rows (top 3x4 block, row-major), as KITTI stores them."""
    P = _f64(poses)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise ValueError(f"expected an (N, 4, 4) array, got shape {P.shape}")
    return P[:, :3, :].reshape(-1, 12).copy()


def change_frame(poses: ArrayLike, Tr: ArrayLike) -> Array:
    """``inv(Tr) @ P @ Tr`` for each pose: re-express a trajectory in another body frame.

    With KITTI's ``Tr`` (velodyne -> camera, from calib.txt; 3x4 or 4x4) this turns the
    published camera-frame poses into LiDAR-frame poses; the first pose stays the identity.
    """
    Tr = _f64(Tr)
    if Tr.shape == (3, 4):
        Tr = np.vstack([Tr, [0.0, 0.0, 0.0, 1.0]])
    if Tr.shape != (4, 4):
        raise ValueError(f"Tr must be 3x4 or 4x4, got shape {Tr.shape}")
    return np.linalg.inv(Tr) @ _f64(poses) @ Tr


def orthonormalize(R: ArrayLike) -> Array:
    """Nearest rotation (Frobenius norm) to ``(..., 3, 3)`` matrices, via SVD with det fixed to +1.

    Repairs drift from long products and rounding in stored files before taking logs or
    converting to quaternions.
    """
    U, _, Vt = np.linalg.svd(_f64(R))
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0.0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt
