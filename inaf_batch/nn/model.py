"""The odometry network: branch encoders, fusion and the LSTM head, from one config.

The DL-PE range-image CNN is *not* part of :class:`OdometryNet`: it is the expensive step, so the
pipeline runs :func:`build_range_encoder`'s module separately and caches theta_DL; the net takes
those features. End-to-end training runs the encoder first and passes its output in.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import torch
from torch import Tensor, nn

from inaf_batch.nn.encoders import ACTIVATIONS, IcpQeEncoder, RangeImageEncoder
from inaf_batch.nn.features import ICP_FEATURES, ICP_QUALITY
from inaf_batch.nn.fusion import AttentionFusion, DirectFusion, Fusion, FusionOutput, InafFusion, SingleBranch
from inaf_batch.nn.head import LstmHead, LstmState
from inaf_batch.nn.pose import apply_correction, se3_from_vector, vector_from_se3
from inaf_batch.nn.range_flow import THETA_DIM, RangeFlowEncoder

__all__ = ["BRANCHES", "FUSIONS", "ModelConfig", "NetOutput", "OdometryNet", "build_range_encoder", "count_parameters", "mixed_motion"]

BRANCHES = ("icp", "dl")
FUSIONS = ("direct", "single", "attention", "inaf")
BASES = ("icp", "identity", "dl")
RANGE_ENCODERS = ("cnn", "flow")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture of :class:`OdometryNet` (and of the range encoder whose output it takes).

    ``branches``: which of "icp" / "dl" feed the fusion; ``fusion``: "direct", "attention" or
    "inaf" for both, "single" for one. "attention" uses ``token_dim`` and ``attention_heads``;
    "inaf" uses ``gate_hidden`` and ``error_dim`` (the alignment errors it is fed); both use
    ``fusion_hidden`` / ``fusion_depth`` for their output MLP. ``base``: what the head's correction is applied to, the ICP relative transform
    ("icp") or the identity ("identity", a pure learned odometry). ``icp_in_dim`` defaults to the
    ICP-QE stage's columns: dual quaternion (8), fitness, inlier_rmse, correspondences,
    eigenvalues (6), iterations. ``range_encoder``: the DL-PE branch, "cnn" (a ResNet regressing
    theta_DL) or "flow" (learned correspondences and a Gauss-Newton solve, whose theta_DL starts
    with the motion it found; ``dl_dim`` must then be its :data:`THETA_DIM`). ``base = "dl"``
    corrects that motion. ``motion_gate`` (INAF with the flow encoder): the base is ICP's and
    DL-PE's motions mixed per axis by INAF's motion gate (see :class:`InafFusion`).
    """

    branches: tuple[str, ...] = ("icp", "dl")
    icp_in_dim: int = 18
    icp_dim: int = 64
    icp_hidden: int = 128
    icp_depth: int = 2
    dl_dim: int = 64
    range_channels: int = 16
    range_width: int = 32
    range_blocks: int = 3
    fusion: str = "direct"
    fusion_dim: int = 128
    fusion_hidden: int = 128
    fusion_depth: int = 1
    activation: str = "relu"
    lstm_hidden: int = 128
    lstm_layers: int = 1
    base: str = "icp"
    attention_heads: int = 4
    token_dim: int = 64
    gate_hidden: int = 32
    error_dim: int = 3
    range_encoder: str = "cnn"
    motion_gate: bool = False  # INAF only: mix ICP's and DL-PE's motions per axis (see InafFusion)

    def __post_init__(self) -> None:
        object.__setattr__(self, "branches", tuple(self.branches))
        b = self.branches
        if not b or len(set(b)) != len(b) or any(x not in BRANCHES for x in b):
            raise ValueError(f"branches must be distinct names from {BRANCHES}, got {list(b)}")
        if self.fusion not in FUSIONS:
            raise ValueError(f"unknown fusion {self.fusion!r}; expected one of {', '.join(FUSIONS)}")
        if (self.fusion == "single") != (len(b) == 1):
            raise ValueError(f"fusion {self.fusion!r} does not fit branches {list(b)}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; expected one of {', '.join(ACTIVATIONS)}")
        if self.base not in BASES:
            raise ValueError(f"unknown base {self.base!r}; expected one of {', '.join(BASES)}")
        if self.range_encoder not in RANGE_ENCODERS:
            raise ValueError(f"unknown range_encoder {self.range_encoder!r}; expected one of {', '.join(RANGE_ENCODERS)}")
        if self.range_encoder == "flow" and self.dl_dim != THETA_DIM:
            raise ValueError(f"the flow range encoder gives {THETA_DIM} values; dl_dim is {self.dl_dim}")
        if self.base == "dl" and not ("dl" in b and self.range_encoder == "flow"):
            raise ValueError("base 'dl' needs the dl branch with the flow range encoder")
        if not isinstance(self.motion_gate, bool):
            raise ValueError(f"motion_gate must be true or false, got {self.motion_gate!r}")  # noqa: TRY004 - one error type for configs
        if self.motion_gate and not (self.fusion == "inaf" and self.range_encoder == "flow" and self.base == "icp"
                                     and self.icp_in_dim == ICP_FEATURES):
            raise ValueError("motion_gate needs the inaf fusion, the flow range encoder (whose theta_DL starts with its motion), "
                             f"base 'icp' and the {ICP_FEATURES} ICP-QE features")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("branches", "fusion", "activation", "base", "range_encoder", "motion_gate"):
                continue
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"{f.name} must be an integer, got {v!r}")  # noqa: TRY004 - one error type for configs
            if v < (0 if f.name.endswith(("_depth", "_blocks")) else 1):
                raise ValueError(f"{f.name} out of range: {v}")
        if self.fusion == "attention" and self.token_dim % self.attention_heads != 0:
            raise ValueError(f"token_dim ({self.token_dim}) must be a multiple of attention_heads "
                             f"({self.attention_heads})")

    def to_dict(self) -> dict[str, Any]:
        """A JSON-safe dict (``branches`` as a list)."""
        d = dataclasses.asdict(self)
        d["branches"] = list(self.branches)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; missing keys take the defaults, unknown keys are refused."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"unknown model config keys: {', '.join(unknown)}")
        d = dict(d)
        if "branches" in d:
            if isinstance(d["branches"], str) or not all(isinstance(x, str) for x in d["branches"]):
                raise ValueError(f"branches must be a list of names, got {d['branches']!r}")
            d["branches"] = tuple(d["branches"])
        return cls(**d)


class NetOutput(NamedTuple):
    """``relative``: ``base @ exp(correction)`` ``(B, T, 4, 4)``; ``correction`` ``(B, T, 6)``;
    ``z``: fused features; ``weights``: fusion weights or None; ``state``: the LSTM state;
    ``base``: the motion the correction was applied to (under INAF's motion gate, the mix)."""

    relative: Tensor
    correction: Tensor
    z: Tensor
    weights: Tensor | None
    state: LstmState
    base: Tensor | None = None


def build_range_encoder(config: ModelConfig) -> RangeImageEncoder | RangeFlowEncoder:
    """The DL-PE range-image encoder whose theta_DL (``config.dl_dim``) the net consumes."""
    if config.range_encoder == "flow":
        return RangeFlowEncoder(config.range_channels, config.dl_dim, config.range_width, config.range_blocks, config.activation)
    return RangeImageEncoder(config.range_channels, config.dl_dim, config.range_width, config.range_blocks,
                             config.activation)


class OdometryNet(nn.Module):
    """ICP-QE encoder (if "icp" is a branch), fusion, LSTM head, correction of a base motion.

    ``forward(icp_features (B,T,F) | None, dl_features (B,T,D) | None, base (B,T,4,4) | None,
    state, errors (B,T,error_dim) | None)``: features of the configured branches are required
    (others are ignored); ``base`` is required for ``base="icp"`` and defaults to the identity for
    ``base="identity"``; ``errors`` (the alignment errors of the current pose estimate) are
    required by the "inaf" fusion and ignored by the others.
    """

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.icp_encoder: IcpQeEncoder | None = None
        if "icp" in c.branches:
            self.icp_encoder = IcpQeEncoder(c.icp_in_dim, c.icp_dim, c.icp_hidden, c.icp_depth, c.activation)
        self.fusion: Fusion
        if c.fusion == "direct":
            self.fusion = DirectFusion(c.icp_dim, c.dl_dim, c.fusion_dim, c.fusion_hidden, c.fusion_depth, c.activation)
        elif c.fusion == "attention":
            self.fusion = AttentionFusion(c.icp_dim, c.dl_dim, c.fusion_dim, c.token_dim, c.attention_heads,
                                          c.activation, hidden=c.fusion_hidden, depth=c.fusion_depth)
        elif c.fusion == "inaf":
            quality = (ICP_QUALITY.stop - ICP_QUALITY.start) + (c.dl_dim - 6) if c.motion_gate else 0
            self.fusion = InafFusion(c.icp_dim, c.dl_dim, c.error_dim, c.fusion_dim, c.gate_hidden, c.activation,
                                     hidden=c.fusion_hidden, depth=c.fusion_depth, motion_inputs=quality)
        else:
            dim = c.icp_dim if c.branches == ("icp",) else c.dl_dim
            self.fusion = SingleBranch(dim, c.fusion_dim, c.activation)
        self.head = LstmHead(c.fusion_dim, c.lstm_hidden, c.lstm_layers)
        if c.range_encoder == "flow" and "dl" in c.branches:
            # theta_DL of the flow encoder is geometric (metres, radians, log weights): normalised here
            self.register_buffer("dl_mean", torch.zeros(c.dl_dim))
            self.register_buffer("dl_std", torch.ones(c.dl_dim))

    def forward(self, icp_features: Tensor | None, dl_features: Tensor | None, base: Tensor | None = None,
                state: LstmState | None = None, errors: Tensor | None = None) -> NetOutput:
        theta_icp, theta_dl = self.branch_features(icp_features, dl_features)
        if self.config.base == "dl":
            assert dl_features is not None
            base = se3_from_vector(dl_features[..., :6].double())
        if isinstance(self.fusion, InafFusion):
            quality = self.quality(icp_features, theta_dl) if self.config.motion_gate else None
            fused = self.fusion(theta_icp, theta_dl, errors, quality)
        else:
            fused = self.fusion(theta_icp, theta_dl)
        if fused.motion is not None:
            base = self.motion_base(base, dl_features, fused.motion)
        return self.head_output(fused, base, state)

    def branch_features(self, icp_features: Tensor | None, dl_features: Tensor | None) -> tuple[Tensor | None, Tensor | None]:
        """theta_ICP and theta_DL of the configured branches (None for the others): the fusion's input."""
        c = self.config
        theta_icp = theta_dl = None
        if "icp" in c.branches:
            if icp_features is None:
                raise ValueError("this model needs icp_features")
            assert self.icp_encoder is not None
            theta_icp = self.icp_encoder(icp_features)
        if "dl" in c.branches:
            if dl_features is None:
                raise ValueError("this model needs dl_features")
            if dl_features.shape[-1] != c.dl_dim:
                raise ValueError(f"dl_features have {dl_features.shape[-1]} values, expected {c.dl_dim}")
            theta_dl = dl_features
            if c.range_encoder == "flow":
                theta_dl = (dl_features - self.dl_mean.to(dl_features.dtype)) / self.dl_std.to(dl_features.dtype)
        return theta_icp, theta_dl

    def quality(self, icp_features: Tensor, theta_dl: Tensor) -> Tensor:
        """What INAF's motion gate reads: ICP's quality features (fitness, inlier RMSE,
        correspondences, the eigenvalues of its normal matrix) and DL-PE's (the information of its
        solve per axis, its match weights and entropy, the share matched), both normalised, without
        either motion."""
        assert self.icp_encoder is not None
        return torch.cat([self.icp_encoder.normalized(icp_features)[..., ICP_QUALITY], theta_dl[..., 6:]], dim=-1)

    @staticmethod
    def motion_base(base: Tensor | None, dl_features: Tensor | None, motion: Tensor) -> Tensor:
        """What the head corrects under INAF's motion gate: ICP's ``base`` and DL-PE's motion
        (``dl_features``' first six) mixed by the gate's ``motion`` shares."""
        if base is None or dl_features is None:
            raise ValueError("the motion gate mixes ICP's base and DL-PE's motion: both are needed")
        return mixed_motion(base, dl_features[..., :6], motion)

    def head_output(self, fused: FusionOutput, base: Tensor | None, state: LstmState | None) -> NetOutput:
        """The LSTM head on the fused features, its correction applied to ``base`` (see :meth:`forward`)."""
        correction, new_state = self.head(fused.z, state)
        if base is None:
            if self.config.base == "icp":
                raise ValueError("base is required when config.base is 'icp'")
            base = torch.eye(4, dtype=correction.dtype, device=correction.device).expand(correction.shape[:-1] + (4, 4))
        elif base.shape != correction.shape[:-1] + (4, 4):
            raise ValueError(f"base has shape {tuple(base.shape)}, expected {tuple(correction.shape[:-1]) + (4, 4)}")
        return NetOutput(apply_correction(base, correction), correction, fused.z, fused.weights, new_state, base)


def mixed_motion(icp: Tensor, dl_motion: Tensor, share: Tensor) -> Tensor:
    """``se3(share xi_ICP + (1 - share) xi_DL)`` ``(..., 4, 4)`` float64: ICP's motion ``(..., 4, 4)``
    and DL-PE's ``(t, phi)`` ``(..., 6)`` mixed per axis by ICP's ``share`` ``(..., 6)``."""
    share = share.double()
    return se3_from_vector(share * vector_from_se3(icp.double()) + (1.0 - share) * dl_motion.double())


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter values of ``module`` (optionally only those with ``requires_grad``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
