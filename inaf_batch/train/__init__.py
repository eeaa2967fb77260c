"""Training of the learned parts: a generic, resumable training loop and a Hyperband search."""

from inaf_batch.train.trainer import (
    TrainConfig,
    TrainingDiverged,
    TrainingError,
    TrainResult,
    make_optimizer,
    split_indices,
    staircase_lr,
    train,
)
from inaf_batch.train.tune import SearchSpace, TuneResult, tune

__all__ = [
    "SearchSpace",
    "TrainConfig",
    "TrainResult",
    "TrainingDiverged",
    "TrainingError",
    "TuneResult",
    "make_optimizer",
    "split_indices",
    "staircase_lr",
    "train",
    "tune",
]
