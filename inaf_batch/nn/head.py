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
    """

    def __init__(self, in_dim: int, hidden: int = 128, layers: int = 1) -> None:
        super().__init__()
        self.in_dim, self.hidden, self.layers = in_dim, hidden, layers
        self.lstm = nn.LSTM(in_dim, hidden, num_layers=layers, batch_first=True)
        self.out = nn.Linear(hidden, 6)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    @torch.no_grad()
    def set_output_bias(self, vec6: Sequence[float] | Tensor) -> None:
        """Set the output bias to a 6-vector ``(t, phi)`` prior."""
        v = torch.as_tensor(vec6, dtype=self.out.bias.dtype).reshape(-1)
        if v.numel() != 6 or not bool(torch.isfinite(v).all()):
            raise ValueError("output bias must be 6 finite numbers (t, phi)")
        self.out.bias.copy_(v)

    def forward(self, z: Tensor, state: LstmState | None = None) -> tuple[Tensor, LstmState]:
        if z.ndim != 3:
            raise ValueError(f"LstmHead expects (B, T, D), got {tuple(z.shape)}")
        h, new_state = self.lstm(z, state)
        return self.out(h), new_state
