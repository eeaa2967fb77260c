"""Fusion of the branch features into one vector ``z`` for the odometry head.

Every fusion is a module with ``forward(theta_icp, theta_dl) -> FusionOutput(z, weights)``, so
the model and the training loop treat them alike. ``weights`` holds per-branch weights for the
fusions that compute them (attention-style) and is ``None`` for the ones that do not.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from inaf_batch.nn.encoders import make_activation, mlp

__all__ = ["DirectFusion", "Fusion", "FusionOutput", "SingleBranch"]


class FusionOutput(NamedTuple):
    """``z``: fused features ``(..., out_dim)``; ``weights``: ``(..., branches)`` or None."""

    z: Tensor
    weights: Tensor | None


class Fusion(nn.Module):
    """Common interface of the fusions; ``out_dim`` is the size of ``z``."""

    out_dim: int

    def forward(self, theta_icp: Tensor | None, theta_dl: Tensor | None) -> FusionOutput:  # pragma: no cover
        raise NotImplementedError


class DirectFusion(Fusion):
    """Concatenate both features and pass them through an MLP (``depth`` hidden layers)."""

    def __init__(self, icp_dim: int, dl_dim: int, out_dim: int = 128, hidden: int = 128, depth: int = 1,
                 activation: str = "relu") -> None:
        super().__init__()
        self.icp_dim, self.dl_dim, self.out_dim = icp_dim, dl_dim, out_dim
        self.net = mlp(icp_dim + dl_dim, hidden, out_dim, depth, activation, out_activation=True)

    def forward(self, theta_icp: Tensor | None, theta_dl: Tensor | None) -> FusionOutput:
        if theta_icp is None or theta_dl is None:
            raise ValueError("DirectFusion needs both theta_icp and theta_dl")
        return FusionOutput(self.net(torch.cat([theta_icp, theta_dl], dim=-1)), None)


class SingleBranch(Fusion):
    """The "fusion" of a one-branch pipeline: ``activation(Linear(theta))`` of the branch given.

    Exactly one of ``theta_icp`` / ``theta_dl`` must be passed (the other None), so a model
    without one branch keeps the same call shape as a fused one.
    """

    def __init__(self, dim: int, out_dim: int = 128, activation: str = "relu") -> None:
        super().__init__()
        self.dim, self.out_dim = dim, out_dim
        self.net = nn.Sequential(nn.Linear(dim, out_dim), make_activation(activation))

    def forward(self, theta_icp: Tensor | None, theta_dl: Tensor | None) -> FusionOutput:
        if (theta_icp is None) == (theta_dl is None):
            raise ValueError("SingleBranch needs exactly one of theta_icp and theta_dl")
        theta = theta_icp if theta_icp is not None else theta_dl
        assert theta is not None
        return FusionOutput(self.net(theta), None)
