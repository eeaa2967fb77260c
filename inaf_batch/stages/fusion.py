"""fusion: the learned model over the drive, pair after pair: branch encoders, fusion, the LSTM
head's correction of the base motion (ICP's, or none for the image-only model). Its table keeps
the fused features, the fusion weights and the predicted motions. Its key holds the checkpoint's
digest, so new weights recompute it (and only it, and what follows)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from inaf_batch.engine.cache import CacheEntry
from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.errors import ConfigError
from inaf_batch.engine.schemas import load_schema
from inaf_batch.stages.dl_pe import checkpoint_digests, load_model
from inaf_batch.engine.readers import alignment_errors, dl_inputs, iter_feedback, registration_inputs
from inaf_batch.engine.tables import fixed_column, optional_list_column


@dataclass(frozen=True)
class FusionConfig:
    weights: str = "direct"  # a shipped checkpoint's name or a .pt path
    adapt: bool = True  # INAF only: adapt the gate online from the alignment feedback
    adapt_steps: int = 3  # gradient steps per scan pair
    adapt_step: float = 0.05  # norm of one update over the gate's parameters
    adapt_max_drift: float = 0.5  # how far the gate may move from its trained weights
    adapt_pull: float = 0.01  # cost of reaching max_drift, as a share of the pair's alignment error
    adapt_min_overlap: float = 0.5  # no adaptation on pairs overlapping less
    adapt_halvings: int = 4  # tries of a smaller step before a pair's adaptation gives up


def weights_key(config: FusionConfig) -> str:
    return checkpoint_digests(config.weights)["sha256"]


def _adapt_config(config: FusionConfig):  # noqa: ANN202
    from inaf_batch.nn.adapt import AdaptConfig

    return AdaptConfig(steps=config.adapt_steps, step=config.adapt_step, max_drift=config.adapt_max_drift,
                       pull=config.adapt_pull, min_overlap=config.adapt_min_overlap, halvings=config.adapt_halvings)


def _needed(ctx: StageContext, name: str, why: str) -> CacheEntry:
    entry = ctx.inputs.get(name)
    if entry is None:
        raise ConfigError(f"weights '{ctx.config.weights}'", f"{why}: add the '{name}' stage to the pipeline before 'fusion'")
    return entry


def compute(ctx: StageContext) -> None:
    from inaf_batch.nn.bundle import predict_adapting, predict_sequence
    from inaf_batch.nn.threads import one_torch_thread

    model = load_model(ctx.config.weights)
    config = model.config
    frames = stamps = base = icp = dl = None
    if "icp" in config.branches or config.base == "icp":
        frames, stamps, base, icp = registration_inputs(_needed(ctx, "icp_qe", "this model reads the ICP-QE branch"))
    if "dl" in config.branches:
        entry = _needed(ctx, "dl_pe", "this model reads the DL-PE branch")
        if entry.meta.get("encoder_digest") != model.encoder_digest:
            raise ConfigError(f"weights '{ctx.config.weights}'", "the dl_pe stage ran another encoder than this checkpoint's: "
                                                                "give [dl_pe] and [fusion] the same weights")
        dl_frames, dl_stamps, dl = dl_inputs(entry, config.dl_dim)
        if frames is not None and not np.array_equal(frames, dl_frames):
            raise ConfigError("pipeline", "icp_qe and dl_pe cover different frames")
        frames, stamps = dl_frames, dl_stamps
    assert frames is not None and stamps is not None
    n = len(frames)
    pairs = slice(1, n)  # pair t is (scan t-1, scan t); scan 0 has no motion
    errors = alignment = None
    if config.fusion == "inaf":
        alignment = _needed(ctx, "alignment", "INAF gates on the alignment errors")
        errors = alignment_errors(alignment, frames)
    inputs = (None if icp is None else icp[pairs], None if dl is None else dl[pairs], None if base is None else base[pairs])
    with one_torch_thread():  # one pair's small tensors: a second thread only waits; the same bits on any machine (nn.threads)
        if alignment is not None and ctx.config.adapt:
            # streamed alongside the pairs, a bar over them (and where a Ctrl-C stops the stage)
            feedback = ctx.progress(itertools.islice(iter_feedback(alignment), 1, None), n - 1, "fusion")
            prediction, adaptation = predict_adapting(model, *inputs, errors[pairs], feedback, _adapt_config(ctx.config))
            ctx.output.meta["adaptation"] = adaptation
        else:
            prediction = predict_sequence(model, *inputs, errors=None if errors is None else errors[pairs])
    relative = np.tile(np.eye(4), (n, 1, 1))
    relative[pairs] = prediction.relative
    correction = np.zeros((n, 6))
    correction[pairs] = prediction.correction
    ctx.output.write_table(_table(frames, stamps, prediction, relative, correction))
    ctx.output.meta.update({"weights_sha256": model.sha256, "model": config.to_dict(),
                            "base": config.base, "branches": list(config.branches)})


def _after_first_scan(rows: np.ndarray | None, n: int) -> pa.ListArray:
    """Per-scan float32 lists of the pairs' values, null for scan 0 (no pair) or when absent."""
    if rows is None:
        return pa.nulls(n, type=pa.list_(pa.float32()))
    return optional_list_column([None, *rows], pa.float32())


def _table(frames: np.ndarray, stamps: np.ndarray, prediction, relative: np.ndarray, correction: np.ndarray) -> pa.Table:  # noqa: ANN001
    n = len(frames)
    return pa.table(
        {
            "frame": pa.array(frames, type=pa.int32()),
            "stamp": pa.array(stamps, type=pa.float64()),
            "z": _after_first_scan(prediction.z, n),
            "weights": _after_first_scan(prediction.weights, n),
            "correction": fixed_column(correction, 6),
            "relative": fixed_column(relative, 16),
        },
        schema=load_schema("fusion").arrow,
    )


STAGE = Stage(
    name="fusion",
    version=1,
    inputs=(),
    optional_inputs=("icp_qe", "dl_pe", "alignment"),
    config_type=FusionConfig,
    schema="fusion",
    compute=compute,
    key_extra=weights_key,
    doc="learned odometry: branch encoders, fusion and the LSTM head's correction",
)
