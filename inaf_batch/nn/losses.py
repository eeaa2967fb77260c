"""Pose loss and error measures for training and reporting."""

from __future__ import annotations

from torch import Tensor

from inaf_batch.nn.pose import rotation_angle, so3_log

__all__ = ["pose_errors", "pose_loss"]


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
