"""Branch encoders: ICP-QE (an MLP on the ICP dual quaternion and quality features) and DL-PE
(a ResNet-style CNN on two stacked range images).

Both normalise their input with fixed statistics held in registered buffers, so the statistics
of the training set travel with the state dict and inference needs nothing else.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "ACTIVATIONS",
    "CircularConv2d",
    "IcpQeEncoder",
    "RangeImageEncoder",
    "ResidualBlock",
    "make_activation",
    "mlp",
]

ACTIVATIONS = ("relu", "elu", "gelu", "tanh")

# Smallest std accepted by set_input_stats; a constant feature gets std 1 instead of a blow-up.
_MIN_STD = 1e-8


def make_activation(name: str) -> nn.Module:
    """A fresh activation module by name (one of :data:`ACTIVATIONS`)."""
    table = {"relu": nn.ReLU, "elu": nn.ELU, "gelu": nn.GELU, "tanh": nn.Tanh}
    if name not in table:
        raise ValueError(f"unknown activation {name!r}; expected one of {', '.join(ACTIVATIONS)}")
    return table[name]()


def mlp(in_dim: int, hidden: int, out_dim: int, depth: int, activation: str, out_activation: bool) -> nn.Sequential:
    """``depth`` hidden ``Linear + activation`` layers, then ``Linear(out_dim)`` (+ activation)."""
    if depth < 0:
        raise ValueError(f"depth must be >= 0, got {depth}")
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(depth):
        layers += [nn.Linear(d, hidden), make_activation(activation)]
        d = hidden
    layers.append(nn.Linear(d, out_dim))
    if out_activation:
        layers.append(make_activation(activation))
    return nn.Sequential(*layers)


def _stats(value: Sequence[float] | Tensor, n: int, what: str) -> Tensor:
    t = torch.as_tensor(value, dtype=torch.float32).detach().clone().reshape(-1)
    if t.numel() != n:
        raise ValueError(f"{what} has {t.numel()} values, expected {n}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{what} has non-finite values")
    return t


class _Normalized(nn.Module):
    """Holds ``input_mean`` / ``input_std`` buffers of ``n`` features (identity by default)."""

    input_mean: Tensor
    input_std: Tensor

    def _init_stats(self, n: int) -> None:
        self.register_buffer("input_mean", torch.zeros(n))
        self.register_buffer("input_std", torch.ones(n))

    def set_input_stats(self, mean: Sequence[float] | Tensor, std: Sequence[float] | Tensor) -> None:
        """Fix the per-feature normalisation ``(x - mean) / std``; near-zero stds become 1."""
        n = self.input_mean.numel()
        m, s = _stats(mean, n, "mean"), _stats(std, n, "std")
        s = torch.where(s.abs() < _MIN_STD, torch.ones_like(s), s.abs())
        self.input_mean.copy_(m)
        self.input_std.copy_(s)


class IcpQeEncoder(_Normalized):
    """ICP-QE branch: MLP from the ICP dual quaternion (8) plus quality features to theta_ICP.

    ``depth`` hidden layers of width ``hidden``; the output layer is linear (the fusion applies
    the next nonlinearity), so the feature is not clipped. Accepts ``(..., in_dim)``.
    """

    def __init__(self, in_dim: int, out_dim: int = 64, hidden: int = 128, depth: int = 2,
                 activation: str = "relu") -> None:
        super().__init__()
        self.in_dim, self.out_dim = in_dim, out_dim
        self._init_stats(in_dim)
        self.net = mlp(in_dim, hidden, out_dim, depth, activation, out_activation=False)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"IcpQeEncoder expects {self.in_dim} features, got {x.shape[-1]}")
        return self.net(self.normalized(x))

    def normalized(self, x: Tensor) -> Tensor:
        """The features as the MLP sees them: ``(x - mean) / std`` of the training set."""
        mean, std = self.input_mean.to(x.dtype), self.input_std.to(x.dtype)
        return (x - mean) / std


class CircularConv2d(nn.Conv2d):
    """Conv2d padded circularly in azimuth (W) and with zeros in elevation (H).

    A range image is a full 360-degree sweep, so its left and right edges are neighbours: wrap
    padding keeps the features rotation-consistent at the seam; the top and bottom rows are
    real borders. Odd square kernels, "same" padding (``k // 2``), any stride.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3,
                 stride: int | tuple[int, int] = 1, bias: bool = False) -> None:
        if kernel_size % 2 != 1:
            raise ValueError("CircularConv2d needs an odd kernel size")
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, bias=bias)
        self.pad = kernel_size // 2

    def forward(self, x: Tensor) -> Tensor:
        p = self.pad
        if p:
            x = F.pad(x, (p, p, 0, 0), mode="circular")
            x = F.pad(x, (0, 0, p, p), mode="constant", value=0.0)
        return super().forward(x)


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "group":
        return nn.GroupNorm(math.gcd(channels, 8), channels)
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    raise ValueError(f"unknown norm {kind!r}; expected 'group' or 'batch'")


class ResidualBlock(nn.Module):
    """Basic ResNet block: two 3x3 circular convs, with a strided 1x1 projection shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, activation: str, norm: str) -> None:
        super().__init__()
        self.conv1 = CircularConv2d(in_ch, out_ch, 3, stride=stride)
        self.norm1 = _norm(norm, out_ch)
        self.act1 = make_activation(activation)
        self.conv2 = CircularConv2d(out_ch, out_ch, 3, stride=1)
        self.norm2 = _norm(norm, out_ch)
        self.shortcut: nn.Module
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=False), _norm(norm, out_ch))
        else:
            self.shortcut = nn.Identity()
        self.act2 = make_activation(activation)

    def forward(self, x: Tensor) -> Tensor:
        y = self.norm2(self.conv2(self.act1(self.norm1(self.conv1(x)))))
        return self.act2(y + self.shortcut(x))


class RangeImageEncoder(_Normalized):
    """DL-PE branch: range images ``(B, in_channels, H, W)`` (two scans stacked) to theta_DL.

    Stem: 3x3 conv with stride (1, 2) (range images are far wider than tall), then ``blocks``
    residual blocks of stride 2, each doubling the channels up to 128, global average pooling
    (any ``H, W``) and a linear layer. GroupNorm by default: independent of the batch size and
    identical in training and inference.
    """

    def __init__(self, in_channels: int = 16, out_dim: int = 64, width: int = 32, blocks: int = 3,
                 activation: str = "relu", norm: str = "group", max_channels: int = 128) -> None:
        super().__init__()
        self.in_channels, self.out_dim = in_channels, out_dim
        self._init_stats(in_channels)
        self.stem = nn.Sequential(
            CircularConv2d(in_channels, width, 3, stride=(1, 2)), _norm(norm, width), make_activation(activation)
        )
        layers: list[nn.Module] = []
        ch = width
        for _ in range(blocks):
            nxt = min(2 * ch, max(max_channels, width))
            layers.append(ResidualBlock(ch, nxt, 2, activation, norm))
            ch = nxt
        self.blocks = nn.Sequential(*layers)
        self.head = nn.Linear(ch, out_dim)

    def forward(self, x: Tensor) -> Tensor:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"RangeImageEncoder expects (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        mean = self.input_mean.to(x.dtype)[None, :, None, None]
        std = self.input_std.to(x.dtype)[None, :, None, None]
        y = self.blocks(self.stem((x - mean) / std))
        return self.head(y.mean(dim=(-2, -1)))
