"""Unit dual quaternions for rigid motions, as 8 float64 numbers.

Layout: real part ``(w, x, y, z)`` then dual part ``(w, x, y, z)``. For a pose ``(R, t)`` the
real part ``r`` is the rotation quaternion and the dual part is ``d = 0.5 * (0, t) * r``. They
give a smooth, 8-number pose representation (for learning and blending) without the gimbal or
wrap-around issues of Euler angles. Quaternions use the Hamilton convention, ``w`` first.

``q`` and ``-q`` encode the same pose; the canonical sign is the one with ``w >= 0`` on the real
part (ties at ``w == 0`` broken by the first non-zero of x, y, z being positive), so equal poses
give equal vectors.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "canonicalize",
    "conjugate",
    "from_pose",
    "matrix_from_quaternion",
    "multiply",
    "normalize",
    "quaternion_from_matrix",
    "quaternion_multiply",
    "to_pose",
]

Array = NDArray[np.float64]


def _f64(x: ArrayLike) -> Array:
    return np.asarray(x, dtype=np.float64)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """Hamilton product of ``(..., 4)`` quaternions in ``(w, x, y, z)`` order."""
    a, b = _f64(a), _f64(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def _quaternion_conjugate(q: Array) -> Array:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _canonical_sign(q: Array) -> Array:
    """+1 or -1 per quaternion so that ``sign * q`` has w > 0, or the first non-zero of x, y, z > 0."""
    sign = np.ones(q.shape[:-1])
    decided = np.zeros(q.shape[:-1], dtype=bool)
    for k in range(4):
        comp = q[..., k]
        sign = np.where(~decided & (comp < 0.0), -1.0, sign)
        decided |= comp != 0.0
    return sign


def quaternion_from_matrix(R: ArrayLike) -> Array:
    """Unit quaternion ``(w, x, y, z)`` of rotations ``(..., 3, 3)`` by Shepperd's method.

    Picks the largest of ``4w^2, 4x^2, 4y^2, 4z^2`` (from the trace and the diagonal) as the
    pivot, so the square root and the division never act on a small number, for every rotation
    including 180-degree ones. The result is normalised and has the canonical sign.
    """
    R = _f64(R)
    batch = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    r00, r11, r22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    trace = r00 + r11 + r22
    pivot = np.argmax(np.stack([trace, r00, r11, r22], axis=-1), axis=-1)
    q = np.empty((len(M), 4))
    for k in range(4):
        m = pivot == k
        A = M[m]
        a00, a11, a22 = A[:, 0, 0], A[:, 1, 1], A[:, 2, 2]
        if k == 0:  # s = 4w
            s = 2.0 * np.sqrt(np.maximum(1.0 + a00 + a11 + a22, 0.0))
            comps = (0.25 * s, (A[:, 2, 1] - A[:, 1, 2]) / s, (A[:, 0, 2] - A[:, 2, 0]) / s,
                     (A[:, 1, 0] - A[:, 0, 1]) / s)
        elif k == 1:  # s = 4x
            s = 2.0 * np.sqrt(np.maximum(1.0 + a00 - a11 - a22, 0.0))
            comps = ((A[:, 2, 1] - A[:, 1, 2]) / s, 0.25 * s, (A[:, 0, 1] + A[:, 1, 0]) / s,
                     (A[:, 0, 2] + A[:, 2, 0]) / s)
        elif k == 2:  # s = 4y
            s = 2.0 * np.sqrt(np.maximum(1.0 - a00 + a11 - a22, 0.0))
            comps = ((A[:, 0, 2] - A[:, 2, 0]) / s, (A[:, 0, 1] + A[:, 1, 0]) / s, 0.25 * s,
                     (A[:, 1, 2] + A[:, 2, 1]) / s)
        else:  # s = 4z
            s = 2.0 * np.sqrt(np.maximum(1.0 - a00 - a11 + a22, 0.0))
            comps = ((A[:, 1, 0] - A[:, 0, 1]) / s, (A[:, 0, 2] + A[:, 2, 0]) / s,
                     (A[:, 1, 2] + A[:, 2, 1]) / s, 0.25 * s)
        q[m] = np.stack(comps, axis=-1)

    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= _canonical_sign(q)[:, None]
    return q.reshape(batch + (4,))


def matrix_from_quaternion(q: ArrayLike) -> Array:
    """Rotation matrices ``(..., 3, 3)`` of ``(w, x, y, z)`` quaternions (normalised first)."""
    q = _f64(q)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm == 0.0) or not np.all(np.isfinite(norm)):
        raise ValueError("quaternion with zero or non-finite norm")
    w, x, y, z = np.moveaxis(q / norm, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    R[..., 0, 1] = 2.0 * (x * y - w * z)
    R[..., 0, 2] = 2.0 * (x * z + w * y)
    R[..., 1, 0] = 2.0 * (x * y + w * z)
    R[..., 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    R[..., 1, 2] = 2.0 * (y * z - w * x)
    R[..., 2, 0] = 2.0 * (x * z - w * y)
    R[..., 2, 1] = 2.0 * (y * z + w * x)
    R[..., 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return R


def canonicalize(dq: ArrayLike) -> Array:
    """Flip ``(..., 8)`` dual quaternions to the canonical sign (real part ``w >= 0``)."""
    dq = _f64(dq)
    return dq * _canonical_sign(dq[..., :4])[..., None]


def normalize(dq: ArrayLike) -> Array:
    """Project ``(..., 8)`` onto unit dual quaternions, with the canonical sign.

    Divides both parts by the real part's norm, then removes the dual part's component along
    the real part (the unit condition ``r . d = 0``), which keeps the translation
    ``2 d r*`` of the input up to the scale.
    """
    dq = _f64(dq)
    r, d = dq[..., :4], dq[..., 4:]
    n = np.linalg.norm(r, axis=-1, keepdims=True)
    if np.any(n == 0.0) or not np.all(np.isfinite(n)):
        raise ValueError("dual quaternion with zero or non-finite real part")
    r, d = r / n, d / n
    d = d - np.sum(r * d, axis=-1, keepdims=True) * r
    return canonicalize(np.concatenate([r, d], axis=-1))


def from_pose(T: ArrayLike) -> Array:
    """Unit dual quaternions ``(..., 8)`` of poses ``(..., 4, 4)``, canonical sign."""
    T = _f64(T)
    r = quaternion_from_matrix(T[..., :3, :3])
    t = np.concatenate([np.zeros(T.shape[:-2] + (1,)), T[..., :3, 3]], axis=-1)
    d = 0.5 * quaternion_multiply(t, r)
    return np.concatenate([r, d], axis=-1)


def to_pose(dq: ArrayLike) -> Array:
    """Poses ``(..., 4, 4)`` of dual quaternions ``(..., 8)`` (normalised first)."""
    dq = normalize(dq)
    r, d = dq[..., :4], dq[..., 4:]
    t = 2.0 * quaternion_multiply(d, _quaternion_conjugate(r))[..., 1:]
    T = np.zeros(dq.shape[:-1] + (4, 4))
    T[..., :3, :3] = matrix_from_quaternion(r)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def conjugate(dq: ArrayLike) -> Array:
    """Quaternion conjugate of both parts: the inverse motion of a unit dual quaternion."""
    dq = _f64(dq)
    return np.concatenate([_quaternion_conjugate(dq[..., :4]), _quaternion_conjugate(dq[..., 4:])], axis=-1)


def multiply(a: ArrayLike, b: ArrayLike) -> Array:
    """Dual-quaternion product: ``to_pose(multiply(a, b)) == to_pose(a) @ to_pose(b)``."""
    a, b = _f64(a), _f64(b)
    ar, ad, br, bd = a[..., :4], a[..., 4:], b[..., :4], b[..., 4:]
    real = quaternion_multiply(ar, br)
    dual = quaternion_multiply(ar, bd) + quaternion_multiply(ad, br)
    return np.concatenate([real, dual], axis=-1)
