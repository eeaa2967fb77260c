"""LSTM odometry head: fused features over time to per-frame pose corrections ``(t, phi)``."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["LstmHead", "LstmState"]

LstmState = tuple[Tensor, Tensor]


class LstmHead(nn.Module):
    """``z (B, T, D)`` to corrections ``y (B, T, 6)`` (see :mod:`inaf_batch.nn.pose`).

    The output layer starts at zero (weights and bias), so an untrained model predicts the zero
    correction and the pipeline's result is exactly its base motion (the ICP transform); training
    then learns a residual. :meth:`set_output_bias` starts from a prior instead, e.g. the mean
    motion when the base is the identity. ``state`` is the LSTM's ``(h, c)``, so long sequences
    can be run in chunks.

    The output is scaled per component (:meth:`set_output_scale`, e.g. the training targets'
    deviations): ICP's residuals are about 1 cm and 0.02 degrees, far below the step Adam takes
    on a unit-scale output, which would leave a jittering bias that integrates into drift.
    """

    def __init__(self, in_dim: int, hidden: int = 128, layers: int = 1) -> None:
        super().__init__()
        self.in_dim, self.hidden, self.layers = in_dim, hidden, layers
        self.lstm = nn.LSTM(in_dim, hidden, num_layers=layers, batch_first=True)
        self.out = nn.Linear(hidden, 6)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.register_buffer("output_scale", torch.ones(6))

    @torch.no_grad()
    def set_output_scale(self, scale6: Sequence[float] | Tensor) -> None:
        """Per-component scale of the output (t in metres, phi in radians per unit output)."""
        v = torch.as_tensor(scale6, dtype=self.output_scale.dtype).reshape(-1)
        if v.numel() != 6 or not bool(torch.isfinite(v).all()) or bool((v <= 0).any()):
            raise ValueError("output scale must be 6 finite positive numbers")
        self.out.bias.mul_(self.output_scale / v)  # the same output before and after
        self.output_scale.copy_(v)

    @torch.no_grad()
    def set_output_bias(self, vec6: Sequence[float] | Tensor) -> None:
        """Set the output bias to a 6-vector ``(t, phi)`` prior."""
        v = torch.as_tensor(vec6, dtype=self.out.bias.dtype).reshape(-1)
        if v.numel() != 6 or not bool(torch.isfinite(v).all()):
            raise ValueError("output bias must be 6 finite numbers (t, phi)")
        self.out.bias.copy_(v / self.output_scale)

    def forward(self, z: Tensor, state: LstmState | None = None) -> tuple[Tensor, LstmState]:
        if z.ndim != 3:
            raise ValueError(f"LstmHead expects (B, T, D), got {tuple(z.shape)}")
        h, new_state = self.lstm(z, state)
        return self.out(h) * self.output_scale, new_state
