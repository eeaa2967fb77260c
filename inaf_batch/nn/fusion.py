"""Fusion of the branch features into one vector ``z`` for the odometry head.

Every fusion is a module with ``forward(theta_icp, theta_dl) -> FusionOutput(z, weights)``, so
the model and the training loop treat them alike. ``weights`` holds per-branch weights for the
fusions that compute them (attention-style) and is ``None`` for the ones that do not.
:class:`InafFusion` also takes the alignment errors of the current pose estimate,
``forward(theta_icp, theta_dl, errors)``, and refuses to run without them.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor, nn

from inaf_batch.nn.encoders import make_activation, mlp

__all__ = ["AttentionFusion", "DirectFusion", "Fusion", "FusionOutput", "InafFusion", "SingleBranch"]


class FusionOutput(NamedTuple):
    """``z``: fused features ``(..., out_dim)``; ``weights``: ``(..., branches)`` or None (INAF
    with a motion gate appends ``motion``'s six); ``motion``: INAF's motion gate ``(..., 6)``, the
    share of ICP's motion per axis ``(t, phi)`` in the base the head corrects, or None."""

    z: Tensor
    weights: Tensor | None
    motion: Tensor | None = None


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


def _check_pair(name: str, theta_icp: Tensor | None, theta_dl: Tensor | None, icp_dim: int, dl_dim: int) -> None:
    if theta_icp is None or theta_dl is None:
        raise ValueError(f"{name} needs both theta_icp and theta_dl")
    if theta_icp.shape[-1] != icp_dim or theta_dl.shape[-1] != dl_dim:
        raise ValueError(f"{name} expects features of sizes ({icp_dim}, {dl_dim}), "
                         f"got ({theta_icp.shape[-1]}, {theta_dl.shape[-1]})")
    if theta_icp.shape[:-1] != theta_dl.shape[:-1]:
        raise ValueError(f"{name}: theta_icp {tuple(theta_icp.shape)} and theta_dl {tuple(theta_dl.shape)} "
                         "differ in their leading dimensions")


class AttentionFusion(Fusion):
    """Attention-based fusion: multi-head self-attention over one token per branch.

    Each branch feature is projected to a token (``Linear(., token_dim)``) and a learned
    branch-type embedding is added, so the attention can tell ICP from DL. The two tokens go
    through ``nn.MultiheadAttention(token_dim, heads, batch_first=True)`` with a residual
    connection and a LayerNorm; the tokens are then concatenated and an MLP (``depth`` hidden
    layers of width ``hidden``, activation on the output like :class:`DirectFusion`) maps them to
    ``z`` (``out_dim``).

    ``weights`` is the mean attention each branch *receives*, ``(..., 2)`` as (ICP, DL): the
    attention matrix averaged over the heads, then over the two queries. Each query row is a
    distribution over the keys, so the two weights sum to 1 per sample. Inputs may have any
    leading dimensions, e.g. ``(B, T, D)`` or ``(B, D)``.
    """

    def __init__(self, icp_dim: int, dl_dim: int, out_dim: int = 128, token_dim: int = 64, heads: int = 4,
                 activation: str = "relu", hidden: int = 128, depth: int = 1) -> None:
        super().__init__()
        if heads < 1 or token_dim % heads != 0:
            raise ValueError(f"token_dim ({token_dim}) must be a multiple of heads ({heads})")
        self.icp_dim, self.dl_dim, self.out_dim = icp_dim, dl_dim, out_dim
        self.token_dim, self.heads = token_dim, heads
        self.icp_token = nn.Linear(icp_dim, token_dim)
        self.dl_token = nn.Linear(dl_dim, token_dim)
        self.branch_embedding = nn.Parameter(torch.randn(2, token_dim) * 0.02)
        self.attention = nn.MultiheadAttention(token_dim, heads, batch_first=True)
        self.norm = nn.LayerNorm(token_dim)
        self.net = mlp(2 * token_dim, hidden, out_dim, depth, activation, out_activation=True)

    def forward(self, theta_icp: Tensor | None, theta_dl: Tensor | None) -> FusionOutput:
        _check_pair("AttentionFusion", theta_icp, theta_dl, self.icp_dim, self.dl_dim)
        assert theta_icp is not None and theta_dl is not None
        lead = theta_icp.shape[:-1]
        tokens = torch.stack([self.icp_token(theta_icp.reshape(-1, self.icp_dim)),
                              self.dl_token(theta_dl.reshape(-1, self.dl_dim))], dim=1)  # (N, 2, token_dim)
        tokens = tokens + self.branch_embedding
        attended, attn = self.attention(tokens, tokens, tokens, need_weights=True, average_attn_weights=True)
        tokens = self.norm(tokens + attended)
        z = self.net(tokens.reshape(-1, 2 * self.token_dim))
        received = attn.mean(dim=1)  # (N, 2): mean over the queries of the attention on each key
        return FusionOutput(z.reshape(*lead, self.out_dim), received.reshape(*lead, 2))


# Floor added to the alignment errors before the log: they are non-negative, and an exact 0 (a
# perfect alignment) would otherwise be -inf.
_ERROR_FLOOR = 1e-9
# The normalised log-errors are clipped to +-_ERROR_CLIP standard deviations, so an outlier (or an
# infinite error) reaches the gate as a large but finite input.
_ERROR_CLIP = 10.0
# Variance added before the square root, as in BatchNorm.
_VAR_EPS = 1e-5
# The gate is squashed into [_GATE_EPS, 1 - _GATE_EPS]: a float32 sigmoid rounds to exactly 0 or 1
# for large logits; this keeps every weight strictly inside (0, 1) without stopping gradients.
_GATE_EPS = 1e-6


class InafFusion(Fusion):
    """Inferred Attention Fusion: branch features gated elementwise by the alignment errors.

    ``errors`` ``(..., error_dim)`` are the alignment errors of the current pose estimate
    (point-to-point, point-to-plane, plane-to-plane by default). They span orders of magnitude,
    so they are log-transformed first, ``log(max(e, 0) + 1e-9)``, then normalised by running
    statistics: ``e' = (log_e - error_mean) / sqrt(error_var + 1e-5)``, clipped to +-10. A gating
    network ``f`` (``error_dim -> gate_hidden -> icp_dim + dl_dim``) gives
    ``w = sigmoid(f(e'))`` (squashed by 1e-6 so it stays strictly in (0, 1)); ``w`` splits into
    ``w_icp`` (``icp_dim``) and ``w_dl`` (``dl_dim``), which multiply ``theta_icp`` and ``theta_dl``
    elementwise; the gated features are concatenated and an MLP (as in :class:`DirectFusion`)
    maps them to ``z``.

    Running statistics: the buffers ``error_mean`` / ``error_var`` (of the log-errors) and
    ``error_count`` (number of updates) change only in training mode, like BatchNorm with
    ``momentum``: ``stat <- (1 - m) stat + m batch_stat``, with the unbiased batch variance. To
    avoid the long drift from the (0, 1) initial values, the first updates use
    ``m = max(momentum, 1 / (count + 1))``: the first batch sets the statistics and the first
    ``1 / momentum`` batches average them. A batch with a single error vector updates the mean
    only. The (updated) running statistics normalise in both modes, so training and evaluation
    see the same transform; in eval mode they are frozen. Non-finite errors are refused in
    training mode, where they would poison the statistics.

    Gate initialisation: the last layer of ``f`` starts with bias ``gate_init`` (3: sigmoid(3) is
    about 0.95) and its default weights, so an untrained gate passes both branches almost
    unchanged and the fusion starts close to :class:`DirectFusion`; learning has to close a gate
    rather than open it. The price is a smaller sigmoid slope (0.045 instead of 0.25 at 0), so
    the gate moves more slowly at first; ``gate_init=0`` starts at w = 0.5 instead.

    ``weights`` is ``(..., 2)``: the mean of ``w_icp`` and of ``w_dl`` per sample. The full gate
    of the last forward, ``(..., icp_dim + dl_dim)`` and detached, is kept in :attr:`last_gate`
    for plotting; :meth:`gate` computes it for given errors without touching the statistics.
    :meth:`gate_parameters` are the parameters of ``f`` only, those the online adaptation updates.

    Motion gate (``motion_inputs > 0``, the number of quality values it reads): a second gating
    network ``g`` (``error_dim + motion_inputs -> gate_hidden -> 6``) on ``e'`` and the branches'
    quality values (:meth:`OdometryNet.quality`: ICP's fitness, RMSE, correspondences and
    normal-matrix eigenvalues, DL-PE's information and match statistics; not the motions, so that
    it judges how well each branch is determined rather than what it reads) gives ``m = sigmoid(g)``,
    ICP's share of the motion per axis ``(t, phi)`` of the sensor frame: the net's base motion is
    ``m xi_ICP + (1 - m) xi_DL`` (:meth:`OdometryNet.motion_base`), which the head then corrects.
    Where ICP is degenerate (a tunnel's axis, seen in its normal matrix's eigenvalues and in
    DL-PE's own information) the gate can turn to DL-PE along that axis alone and keep ICP's
    rotation and lateral motion. It starts at ``sigmoid(gate_init)`` (ICP's motion, nearly) and
    is not adapted online: the alignment error cannot see along a degenerate axis, and ICP's own
    motion minimises it, so adapting it would only pull it back to ICP.
    """

    error_mean: Tensor
    error_var: Tensor
    error_count: Tensor

    def __init__(self, icp_dim: int, dl_dim: int, error_dim: int = 3, out_dim: int = 128, gate_hidden: int = 32,
                 activation: str = "relu", momentum: float = 0.01, hidden: int = 128, depth: int = 1,
                 gate_init: float = 3.0, motion_inputs: int = 0) -> None:
        super().__init__()
        if not 0.0 < momentum <= 1.0:
            raise ValueError(f"momentum must be in (0, 1], got {momentum}")
        self.icp_dim, self.dl_dim, self.error_dim, self.out_dim = icp_dim, dl_dim, error_dim, out_dim
        self.momentum = float(momentum)
        self.register_buffer("error_mean", torch.zeros(error_dim))
        self.register_buffer("error_var", torch.ones(error_dim))
        self.register_buffer("error_count", torch.zeros((), dtype=torch.long))
        self.gate_net = mlp(error_dim, gate_hidden, icp_dim + dl_dim, 1, activation, out_activation=False)
        last = self.gate_net[-1]
        assert isinstance(last, nn.Linear)
        with torch.no_grad():
            last.bias.fill_(gate_init)
        self.net = mlp(icp_dim + dl_dim, hidden, out_dim, depth, activation, out_activation=True)
        self.motion_net: nn.Sequential | None = None
        if motion_inputs:
            self.motion_net = mlp(error_dim + motion_inputs, gate_hidden, 6, 1, activation, out_activation=False)
            last = self.motion_net[-1]
            assert isinstance(last, nn.Linear)
            with torch.no_grad():
                last.bias.fill_(gate_init)
        self.last_gate: Tensor | None = None

    def gate_parameters(self) -> list[nn.Parameter]:
        """The parameters of the gating network ``f`` (and nothing else)."""
        return list(self.gate_net.parameters())

    def _log_errors(self, errors: Tensor) -> Tensor:
        if errors.shape[-1] != self.error_dim:
            raise ValueError(f"InafFusion expects {self.error_dim} error values, got {errors.shape[-1]}")
        return torch.log(errors.clamp_min(0.0) + _ERROR_FLOOR)

    @torch.no_grad()
    def _update_stats(self, log_e: Tensor) -> None:
        flat = log_e.detach().reshape(-1, self.error_dim).to(self.error_mean.dtype)
        n = flat.shape[0]
        if n == 0:
            return
        m = max(self.momentum, 1.0 / (int(self.error_count) + 1))
        self.error_mean.mul_(1.0 - m).add_(flat.mean(dim=0), alpha=m)
        if n > 1:
            self.error_var.mul_(1.0 - m).add_(flat.var(dim=0, unbiased=True), alpha=m)
        self.error_count.add_(1)

    def normalize_errors(self, errors: Tensor) -> Tensor:
        """``e'``: log-errors normalised by the stored statistics and clipped (no update)."""
        log_e = self._log_errors(errors)
        mean, var = self.error_mean.to(log_e.dtype), self.error_var.to(log_e.dtype)
        return ((log_e - mean) / torch.sqrt(var + _VAR_EPS)).clamp(-_ERROR_CLIP, _ERROR_CLIP)

    def gate(self, errors: Tensor) -> Tensor:
        """``w`` ``(..., icp_dim + dl_dim)`` for ``errors``, from the stored statistics (no update)."""
        return self._gate_of_normalized(self.normalize_errors(errors))

    def _gate_of_normalized(self, normalized: Tensor) -> Tensor:
        return _squash(torch.sigmoid(self.gate_net(normalized)))

    def forward(self, theta_icp: Tensor | None, theta_dl: Tensor | None,
                errors: Tensor | None = None, quality: Tensor | None = None) -> FusionOutput:
        normalized = self.prepare_errors(theta_icp, theta_dl, errors)
        assert theta_icp is not None and theta_dl is not None
        return self.fuse(theta_icp, theta_dl, normalized, self.motion_share(normalized, quality))

    def motion_share(self, normalized: Tensor, quality: Tensor | None) -> Tensor | None:
        """The motion gate ``m`` ``(..., 6)`` from ``e'`` and the branches' ``quality`` values (None
        without a motion gate). It does not depend on the feature gate, so an adaptation's
        evaluations share it."""
        if self.motion_net is None:
            return None
        if quality is None:
            raise ValueError("INAF's motion gate needs the branches' quality values (quality=...)")
        return _squash(torch.sigmoid(self.motion_net(torch.cat([normalized, quality.to(normalized.dtype)], dim=-1))))

    def prepare_errors(self, theta_icp: Tensor | None, theta_dl: Tensor | None, errors: Tensor | None) -> Tensor:
        """The forward before the gate: the inputs checked, the statistics updated (in training
        mode) and ``e'`` returned, for :meth:`fuse`."""
        _check_pair("InafFusion", theta_icp, theta_dl, self.icp_dim, self.dl_dim)
        assert theta_icp is not None and theta_dl is not None
        if errors is None:
            raise ValueError("InafFusion needs the alignment errors (errors=...) of the current pose estimate")
        if errors.shape[:-1] != theta_icp.shape[:-1]:
            raise ValueError(f"errors {tuple(errors.shape)} do not match the features' leading dimensions "
                             f"{tuple(theta_icp.shape[:-1])}")
        if self.training:
            log_e = self._log_errors(errors)
            if not bool(torch.isfinite(log_e).all()):
                raise ValueError("InafFusion got non-finite alignment errors in training mode")
            self._update_stats(log_e)
        return self.normalize_errors(errors)

    def fused_features_of_gates(self, theta_icp: Tensor, theta_dl: Tensor, normalized: Tensor,
                                gates: list[list[Tensor]]) -> Tensor:
        """:meth:`fuse`'s ``z`` for one sample (``(1, 1, dim)`` inputs) under each of several values
        of the gate's parameters (each a list in :meth:`gate_parameters`' order), stacked ``(G, 1,
        out_dim)``: one batched forward for an adaptation's line search instead of one a try."""
        stacked = [torch.stack(values) for values in zip(*gates, strict=True)]
        x = normalized.reshape(1, 1, -1).expand(len(gates), 1, -1)
        return self._gated_features(_squash(torch.sigmoid(_forward_stacked(self.gate_net, stacked, x))), theta_icp, theta_dl)

    def _gated_features(self, w: Tensor, theta_icp: Tensor, theta_dl: Tensor) -> Tensor:
        """``z``: the branches' features weighted by the gate ``w`` (broadcast), then the net."""
        w_icp, w_dl = w.split([self.icp_dim, self.dl_dim], dim=-1)
        return self.net(torch.cat([w_icp * theta_icp, w_dl * theta_dl], dim=-1))

    def fuse(self, theta_icp: Tensor, theta_dl: Tensor, normalized: Tensor, motion: Tensor | None = None) -> FusionOutput:
        """The forward from :meth:`prepare_errors`' ``e'`` (and :meth:`motion_share`'s ``motion``)
        on: the gate and what follows it. The online adaptation re-runs only this part, since
        nothing before it depends on the gate."""
        w = self._gate_of_normalized(normalized)
        self.last_gate = w.detach()
        z = self._gated_features(w, theta_icp, theta_dl)
        w_icp, w_dl = w.split([self.icp_dim, self.dl_dim], dim=-1)
        weights = torch.cat([w_icp.mean(dim=-1, keepdim=True), w_dl.mean(dim=-1, keepdim=True)], dim=-1)
        if motion is not None:
            weights = torch.cat([weights, motion], dim=-1)
        return FusionOutput(z, weights, motion)


def _forward_stacked(net: nn.Sequential, stacked: list[Tensor], x: Tensor) -> Tensor:
    """``net`` (Linear layers with biases, and parameter-free activations) on ``x`` ``(G, N, in)`` with the
    g-th of ``stacked`` parameter values (``(G, ...)`` each, in ``net.parameters()`` order) for
    the g-th batch."""
    values = iter(stacked)
    for layer in net:
        if isinstance(layer, nn.Linear):
            weight, bias = next(values), next(values)
            x = torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))
        else:
            x = layer(x)
    return x


def _squash(w: Tensor) -> Tensor:
    """A sigmoid's output kept strictly inside (0, 1)."""
    return _GATE_EPS + (1.0 - 2.0 * _GATE_EPS) * w
