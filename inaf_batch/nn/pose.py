"""Pose maths in torch, batched over leading dimensions and differentiable.

Mirrors :mod:`inaf_batch.geometry.se3` and :mod:`inaf_batch.geometry.dual_quaternion` (the numpy
references) for use inside networks and losses: every branch is written with ``torch.where`` on
safe values or on masked subsets, so no gradient is NaN, including at the zero rotation.

A network pose correction is the 6-vector ``xi = (t, phi)``: translation first, then the
rotation vector. :func:`se3_from_vector` maps it to ``[[exp(phi), t], [0, 1]]`` with ``t`` used
directly, *not* through the SE(3) exponential's ``V(phi)`` matrix: the loss compares
translation and rotation separately, so the translation the network outputs should be the
translation of the matrix, independent of the rotation it predicts alongside.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "apply_correction",
    "dual_quaternion_from_matrix",
    "hat",
    "matrix_from_dual_quaternion",
    "matrix_from_quaternion",
    "normalize_dual_quaternion",
    "quaternion_from_matrix",
    "quaternion_multiply",
    "rotation_angle",
    "se3_from_vector",
    "so3_exp",
    "so3_log",
    "vector_from_se3",
]

# theta^2 below which Taylor series replace sin(theta)/theta and friends (theta < 1e-2: the
# truncation error, ~theta^6/5040, is below float64 epsilon).
_SMALL_SQ = 1e-4


def hat(w: Tensor) -> Tensor:
    """Skew-symmetric matrices ``(..., 3, 3)`` with ``hat(w) @ p == cross(w, p)``."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(w.shape[:-1] + (3, 3))


def _vee_antisym(R: Tensor) -> Tensor:
    """``vee((R - R^T) / 2)``: ``sin(theta) * axis`` for a rotation."""
    return 0.5 * torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], dim=-1
    )


def so3_exp(phi: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (Rodrigues).

    Uses ``(1 - cos t) / t^2 = 2 sin^2(t/2) / t^2`` (no cancellation in float32) and Taylor series
    below theta = 1e-2, so both the value and the gradient are exact at ``phi = 0``;
    ``so3_exp(0)`` is the identity exactly.
    """
    th2 = (phi * phi).sum(-1)
    small = th2 < _SMALL_SQ
    th = torch.where(small, torch.ones_like(th2), th2).sqrt()
    a = torch.where(small, 1.0 - th2 / 6.0 + th2 * th2 / 120.0, torch.sin(th) / th)
    half = torch.sin(0.5 * th) / th
    b = torch.where(small, 0.5 - th2 / 24.0 + th2 * th2 / 720.0, 2.0 * half * half)
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: Tensor) -> Tensor:
    """Rotation vectors ``(..., 3)`` of rotations ``(..., 3, 3)``, angle in ``[0, pi]``.

    The angle is ``atan2(sin, cos)`` (accurate everywhere). Near 0, ``theta / sin(theta)`` is a
    series in ``sin^2`` (so the gradient at the identity is finite). Above pi/2 the axis is the
    largest column of ``(R + R^T)/2 - cos(theta) I = (1 - cos theta) k k^T``, signed by the
    antisymmetric part: its error ~eps/(1 - cos) beats the antisymmetric part's ~eps/sin there,
    which matters in float32 near pi (at exactly pi either sign is a valid log).
    """
    batch = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    s_vec = _vee_antisym(M)
    c = 0.5 * (M[:, 0, 0] + M[:, 1, 1] + M[:, 2, 2] - 1.0)
    s2 = (s_vec * s_vec).sum(-1)
    tiny = s2 < _SMALL_SQ
    s = torch.where(tiny, torch.ones_like(s2), s2).sqrt()
    theta = torch.atan2(s, c)
    # asin(s)/s = 1 + s^2/6 + 3 s^4/40 + ..., valid near theta = 0 (c > 0).
    scale = torch.where(tiny & (c > 0), 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0, theta / s)
    w = scale[:, None] * s_vec

    near_pi = c < 0  # theta > pi/2
    if bool(near_pi.any()):
        Rn, cn, sv = M[near_pi], c[near_pi], s_vec[near_pi]
        thn = torch.atan2(torch.linalg.vector_norm(sv, dim=-1), cn)  # norm's gradient at 0 is 0
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        B = 0.5 * (Rn + Rn.transpose(-1, -2)) - cn[:, None, None] * eye
        j = torch.diagonal(B, dim1=-2, dim2=-1).argmax(-1)
        col = B[torch.arange(len(j), device=R.device), :, j]
        axis = col / torch.linalg.vector_norm(col, dim=-1, keepdim=True)
        sign = torch.where((axis * sv).sum(-1) < 0, -1.0, 1.0).to(R.dtype)
        w = w.clone()
        w[near_pi] = (sign * thn)[:, None] * axis
    return w.reshape(batch + (3,))


def rotation_angle(R: Tensor) -> Tensor:
    """Rotation angles ``(...)`` in ``[0, pi]`` of rotations ``(..., 3, 3)``, by atan2."""
    s = torch.linalg.vector_norm(_vee_antisym(R), dim=-1)
    c = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    return torch.atan2(s, c)


def se3_from_vector(xi: Tensor) -> Tensor:
    """Poses ``(..., 4, 4)`` of ``xi = (t, phi)`` ``(..., 6)``: ``[[so3_exp(phi), t], [0, 1]]``.

    The translation is ``t`` itself (no ``V(phi)`` factor, see the module docstring).
    """
    R = so3_exp(xi[..., 3:])
    top = torch.cat([R, xi[..., :3, None]], dim=-1)
    bottom = torch.zeros(xi.shape[:-1] + (1, 4), dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def vector_from_se3(T: Tensor) -> Tensor:
    """Inverse of :func:`se3_from_vector`: ``(t, so3_log(R))`` ``(..., 6)``."""
    return torch.cat([T[..., :3, 3], so3_log(T[..., :3, :3])], dim=-1)


def apply_correction(base: Tensor, correction: Tensor) -> Tensor:
    """``base @ se3_from_vector(correction)``: a right-multiplied correction of a base motion.

    A zero correction multiplies by the exact identity, so it returns ``base`` exactly (which is
    what lets an untrained, zero-output head fall back to the ICP transform).
    """
    return base @ se3_from_vector(correction.to(base.dtype))


# --------------------------------------------------------------------------- quaternions


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton product of ``(..., 4)`` quaternions in ``(w, x, y, z)`` order."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        dim=-1,
    )


def _conj(q: Tensor) -> Tensor:
    return torch.cat([q[..., :1], -q[..., 1:]], dim=-1)


def _canonical_sign(q: Tensor) -> Tensor:
    """+1/-1 per quaternion so that ``sign * q`` has w > 0, or the first non-zero of x, y, z > 0."""
    sign = torch.ones(q.shape[:-1], dtype=q.dtype, device=q.device)
    decided = torch.zeros(q.shape[:-1], dtype=torch.bool, device=q.device)
    for k in range(4):
        comp = q[..., k].detach()
        sign = torch.where(~decided & (comp < 0), -torch.ones_like(sign), sign)
        decided = decided | (comp != 0)
    return sign


def quaternion_from_matrix(R: Tensor) -> Tensor:
    """Unit quaternions ``(..., 4)`` (canonical sign) of rotations ``(..., 3, 3)``, by Shepperd.

    All four pivots are computed and the one with the largest ``4 q_k^2`` is gathered, so the
    square root and the division never act on a small number. The chosen pivot's radicand is
    at least 1, so clamping the others keeps every branch (and its gradient) finite.
    """
    r00, r11, r22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    r01, r02, r10, r12, r20, r21 = R[..., 0, 1], R[..., 0, 2], R[..., 1, 0], R[..., 1, 2], R[..., 2, 0], R[..., 2, 1]
    rad = torch.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    s = 2.0 * rad.clamp_min(1e-3).sqrt()
    s0, s1, s2, s3 = s.unbind(-1)
    cands = torch.stack(
        [
            torch.stack([0.25 * s0, (r21 - r12) / s0, (r02 - r20) / s0, (r10 - r01) / s0], -1),
            torch.stack([(r21 - r12) / s1, 0.25 * s1, (r01 + r10) / s1, (r02 + r20) / s1], -1),
            torch.stack([(r02 - r20) / s2, (r01 + r10) / s2, 0.25 * s2, (r12 + r21) / s2], -1),
            torch.stack([(r10 - r01) / s3, (r02 + r20) / s3, (r12 + r21) / s3, 0.25 * s3], -1),
        ],
        dim=-2,
    )  # (..., pivot, 4)
    pivot = rad.detach().argmax(-1)
    idx = pivot[..., None, None].expand(pivot.shape + (1, 4))
    q = cands.gather(-2, idx).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return q * _canonical_sign(q)[..., None]


def matrix_from_quaternion(q: Tensor) -> Tensor:
    """Rotation matrices ``(..., 3, 3)`` of ``(w, x, y, z)`` quaternions (normalised first)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(torch.finfo(q.dtype).tiny)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def dual_quaternion_from_matrix(T: Tensor) -> Tensor:
    """Unit dual quaternions ``(..., 8)`` of poses ``(..., 4, 4)``: ``r`` then ``0.5 (0, t) r``.

    Same layout and canonical sign (real ``w >= 0``) as
    :func:`inaf_batch.geometry.dual_quaternion.from_pose`.
    """
    r = quaternion_from_matrix(T[..., :3, :3])
    t = torch.cat([torch.zeros_like(T[..., :1, 3]), T[..., :3, 3]], dim=-1)
    return torch.cat([r, 0.5 * quaternion_multiply(t, r)], dim=-1)


def normalize_dual_quaternion(dq: Tensor) -> Tensor:
    """Project ``(..., 8)`` onto unit dual quaternions with the canonical sign.

    Divides both parts by the real part's norm, then removes the dual part's component along the
    real part (the unit condition ``r . d = 0``). A zero real part is clamped rather than raised
    on (a network output may pass through it), giving the identity rotation.
    """
    r, d = dq[..., :4], dq[..., 4:]
    n = torch.linalg.vector_norm(r, dim=-1, keepdim=True).clamp_min(torch.finfo(dq.dtype).tiny)
    r, d = r / n, d / n
    d = d - (r * d).sum(-1, keepdim=True) * r
    sign = _canonical_sign(r)[..., None]
    return torch.cat([r * sign, d * sign], dim=-1)


def matrix_from_dual_quaternion(dq: Tensor) -> Tensor:
    """Poses ``(..., 4, 4)`` of dual quaternions ``(..., 8)``, normalised first; ``t = 2 d r*``."""
    dq = normalize_dual_quaternion(dq)
    r, d = dq[..., :4], dq[..., 4:]
    t = 2.0 * quaternion_multiply(d, _conj(r))[..., 1:]
    top = torch.cat([matrix_from_quaternion(r), t[..., None]], dim=-1)
    bottom = torch.zeros(dq.shape[:-1] + (1, 4), dtype=dq.dtype, device=dq.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)
