"""Pose loss and error measures for training and reporting, and the alignment error of a pose
as a differentiable function of it (what the online adaptation lowers)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor

from inaf_batch.nn.pose import rotation_angle, so3_log

if TYPE_CHECKING:
    from inaf_batch.registration.alignment import Correspondences

__all__ = ["alignment_energy_torch", "alignment_errors_torch", "pose_errors", "pose_loss"]


def pose_loss(pred: Tensor, target: Tensor, alpha: float = 0.8, lam: float = 10.0) -> Tensor:
    """Combined MAE/MSE loss on translation and rotation vector of poses ``(..., 4, 4)``.

    With ``p`` the translation and ``r = so3_log(R)`` the rotation vector of each pose::

        MSE  = mean ||p_hat - p||_2^2 + lam^2 * mean ||r_hat - r||_2^2
        MAE  = mean ||p_hat - p||_1   + lam   * mean ||r_hat - r||_1
        loss = (1 - alpha) * MAE + alpha * MSE

    (the paper's ``||p_hat - p||^2 + lambda^2 ||r_hat - r||^2`` in its combined form, alpha 0.8;
    ``lam`` weighs radians against metres). Norms are per sample, means over all leading dims.
    Rotation vectors are compared directly (simple and differentiable); that is sound for the
    frame-to-frame motions it is used on, far from the wrap-around at pi.
    """
    dp = pred[..., :3, 3] - target[..., :3, 3]
    dr = so3_log(pred[..., :3, :3]) - so3_log(target[..., :3, :3])
    mse = (dp * dp).sum(-1).mean() + lam * lam * (dr * dr).sum(-1).mean()
    mae = dp.abs().sum(-1).mean() + lam * dr.abs().sum(-1).mean()
    return (1.0 - alpha) * mae + alpha * mse


def pose_errors(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Per-pose errors ``(...)``: translation distance ``||p_hat - p||`` and the rotation angle
    (rad) of ``R_hat^T R``, the geodesic distance between the rotations."""
    dt = (pred[..., :3, 3] - target[..., :3, 3]).norm(dim=-1)
    angle = rotation_angle(pred[..., :3, :3].transpose(-1, -2) @ target[..., :3, :3])
    return dt, angle


def alignment_errors_torch(pose: torch.Tensor, c: Correspondences) -> torch.Tensor:
    """Differentiable :func:`inaf_batch.registration.alignment.alignment_errors`: a (3,) tensor in
    ``pose``'s dtype, gradients flowing to ``pose``; the correspondences held fixed."""

    def as_t(a: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(a, dtype=pose.dtype, device=pose.device)

    R, t = pose[:3, :3], pose[:3, 3]
    p, q, n_q, n_p = as_t(c.source), as_t(c.target), as_t(c.target_normals), as_t(c.source_normals)
    r = p @ R.T + t - q
    point = (r * r).sum(dim=1)
    plane = (r * n_q).sum(dim=1) ** 2
    dn = n_p @ R.T - n_q
    orient = (dn * dn).sum(dim=1)
    return torch.stack([point.mean(), plane.mean(), orient.mean()])


def alignment_energy_torch(errors: Tensor, weights: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> Tensor:
    """:func:`inaf_batch.registration.alignment.alignment_energy` of a tensor of errors, as a tensor."""
    return (errors * torch.as_tensor(weights, dtype=errors.dtype, device=errors.device)).sum()
