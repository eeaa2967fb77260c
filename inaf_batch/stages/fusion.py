"""fusion: the learned model over the drive, pair after pair: branch encoders, fusion, the LSTM
head's correction of the base motion (ICP's, or none for the image-only model). Its table keeps
the fused features, the fusion weights and the predicted motions. Its key holds the checkpoint's
digest, so new weights recompute it (and only it, and what follows)."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from inaf_batch.cache import CacheEntry
from inaf_batch.dag import Stage, StageContext, register
from inaf_batch.errors import ConfigError
from inaf_batch.schemas import load_schema
from inaf_batch.stages.dl_pe import load_model
from inaf_batch.stages.tables import fixed_column, fixed_values, optional_list_column, poses_column

if TYPE_CHECKING:  # the module imports torch: loaded only when the stage runs
    from inaf_batch.registration.alignment import Correspondences

FEEDBACK_BATCH = 32  # scans of correspondences read at once (about 0.8 MB)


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
    return load_model(config.weights).sha256


def registration_inputs(entry: CacheEntry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """frames, stamps, ICP relative motions (N, 4, 4) and the ICP-QE feature vectors (N, 18)."""
    from inaf_batch.nn.features import icp_features

    table = entry.read_table()
    features = icp_features(
        fixed_values(table, "dual_quaternion", 8),
        table.column("fitness").to_numpy(),
        table.column("inlier_rmse").to_numpy(),
        table.column("correspondences").to_numpy(),
        fixed_values(table, "eigenvalues", 6),
        table.column("iterations").to_numpy(),
    )
    return table.column("frame").to_numpy(), table.column("stamp").to_numpy(), poses_column(table, "relative"), features


def dl_inputs(entry: CacheEntry, dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """frames, stamps and theta_DL (N, dim); the first scan's row (no previous scan) is zeros."""
    table = entry.read_table()
    theta = table.column("theta").combine_chunks()
    values = np.zeros((table.num_rows, dim), dtype=np.float32)
    valid = ~np.asarray(theta.is_null().to_numpy(zero_copy_only=False))
    values[valid] = theta.drop_null().flatten().to_numpy().reshape(-1, dim)
    return table.column("frame").to_numpy(), table.column("stamp").to_numpy(), values


def alignment_errors(entry: CacheEntry, frames: np.ndarray) -> np.ndarray:
    """The alignment errors (N, 3), refused when the alignment covers other frames than ``frames``."""
    table = entry.read_table(columns=["frame", "errors"])  # small fixed columns: read whole
    if not np.array_equal(table.column("frame").to_numpy(), frames):
        raise ConfigError("pipeline", "alignment and icp_qe cover different frames")
    return fixed_values(table, "errors", 3).astype(np.float32)


def iter_feedback(entry: CacheEntry, batch_size: int = FEEDBACK_BATCH) -> Iterator[tuple[float, Correspondences | None]]:
    """Per scan, (overlap, correspondences or None), read ``batch_size`` scans at a time: a drive's
    correspondences (24 kB a scan, 48 kB as float64) never sit in memory together."""
    from inaf_batch.registration.alignment import Correspondences

    for batch in entry.iter_batches(columns=["overlap", "pairs"], batch_size=batch_size):
        pairs = batch.column("pairs")
        # .offsets point into .values (the whole child array, for a sliced batch too); no Python lists: 6,000 floats a scan
        offsets, values = pairs.offsets.to_numpy(), pairs.values.to_numpy(zero_copy_only=False)
        present = ~np.asarray(pairs.is_null().to_numpy(zero_copy_only=False))
        for row, overlap in enumerate(batch.column("overlap").to_numpy()):
            c = None
            if present[row]:
                rows = values[offsets[row] : offsets[row + 1]].astype(np.float64).reshape(-1, 12)
                c = Correspondences(rows[:, 0:3], rows[:, 3:6], rows[:, 6:9], rows[:, 9:12], float(overlap))
            yield float(overlap), c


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


STAGE = register(
    Stage(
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
)
