"""Neural parts of INAF in PyTorch: pose maths, branch encoders, fusion, LSTM head, model,
losses and checkpoints. CPU-first and deterministic; imported only by the stages that need it."""

from __future__ import annotations

from inaf_batch.nn.checkpoint import Checkpoint, file_sha256, load_checkpoint, save_checkpoint
from inaf_batch.nn.encoders import ACTIVATIONS, CircularConv2d, IcpQeEncoder, RangeImageEncoder, make_activation
from inaf_batch.nn.fusion import DirectFusion, Fusion, FusionOutput, SingleBranch
from inaf_batch.nn.head import LstmHead
from inaf_batch.nn.losses import pose_errors, pose_loss
from inaf_batch.nn.model import ModelConfig, NetOutput, OdometryNet, build_range_encoder, count_parameters
from inaf_batch.nn.pose import (
    apply_correction,
    dual_quaternion_from_matrix,
    matrix_from_dual_quaternion,
    se3_from_vector,
    so3_exp,
    so3_log,
    vector_from_se3,
)

__all__ = [
    "ACTIVATIONS",
    "Checkpoint",
    "CircularConv2d",
    "DirectFusion",
    "Fusion",
    "FusionOutput",
    "IcpQeEncoder",
    "LstmHead",
    "ModelConfig",
    "NetOutput",
    "OdometryNet",
    "RangeImageEncoder",
    "SingleBranch",
    "apply_correction",
    "build_range_encoder",
    "count_parameters",
    "dual_quaternion_from_matrix",
    "file_sha256",
    "load_checkpoint",
    "make_activation",
    "matrix_from_dual_quaternion",
    "pose_errors",
    "pose_loss",
    "save_checkpoint",
    "se3_from_vector",
    "so3_exp",
    "so3_log",
    "vector_from_se3",
]
