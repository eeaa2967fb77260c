"""dl_pe: theta_DL of every scan pair from the DL-PE range-image CNN of a trained checkpoint.
Its key holds the digest of the encoder's tensors, so new weights recompute it."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pyarrow as pa

from inaf_batch.engine.dag import Stage, StageContext
from inaf_batch.errors import ConfigError
from inaf_batch.engine.schemas import load_schema
from inaf_batch.engine.readers import iter_images
from inaf_batch.engine.tables import optional_list_column


@dataclass(frozen=True)
class DlPeConfig:
    weights: str = "dl_pe"  # a shipped checkpoint's name or a .pt path
    batch_size: int = 4  # image pairs per CNN call: as fast as 16 a call on 2 cores, and its activations take 48 MiB, not 169

    def __post_init__(self) -> None:
        if self.batch_size < 1:
            raise ValueError("batch_size must be at least 1")


@lru_cache(maxsize=8)
def _load(path: Path, mtime_ns: int):  # noqa: ANN202 - a LearnedOdometry, imported lazily with torch
    from inaf_batch.nn.bundle import load_learned

    return load_learned(path)


def load_model(weights: str):  # noqa: ANN201
    """The checkpoint a config names, loaded once per process (and again when the file changes)."""
    from inaf_batch.weights import resolve

    path = resolve(weights).resolve()
    return _load(path, path.stat().st_mtime_ns)


def checkpoint_digests(weights: str) -> dict:
    """``{"sha256", "encoder_digest"}`` of the checkpoint a config names: a shipped one's from
    weights/digests.json (no torch), any other's from loading (and so checking) it."""
    from inaf_batch.weights import resolve, shipped_digests

    known = shipped_digests(resolve(weights))
    if known is not None:
        return known
    model = load_model(weights)
    return {"sha256": model.sha256, "encoder_digest": model.encoder_digest}


def encoder_key(config: DlPeConfig) -> str:
    digest = checkpoint_digests(config.weights)["encoder_digest"]
    if digest is None:
        raise ConfigError(f"weights '{config.weights}'", "this checkpoint has no DL-PE range-image encoder")
    return str(digest)


def check_images(model, meta: dict, weights: str) -> tuple[int, int, int]:  # noqa: ANN001
    """The cached images' shape, refused when they are not the images the encoder was trained on."""
    import dataclasses

    made, trained = meta.get("range_image"), dataclasses.asdict(model.range_image)
    if made != trained:
        raise ConfigError(f"weights '{weights}'", f"trained on range images {trained}, but the range_image stage made {made}; "
                                                  "set [range_image] to the checkpoint's values")
    return tuple(meta["shape"])  # type: ignore[return-value]


def compute(ctx: StageContext) -> None:
    import torch

    from inaf_batch.geometry.range_image import stack_pair
    from inaf_batch.nn.range_flow import RangeFlowEncoder
    from inaf_batch.nn.threads import one_torch_thread

    model = load_model(ctx.config.weights)
    images = ctx.inputs["range_image"]
    shape = check_images(model, images.meta, ctx.config.weights)
    flow = isinstance(model.encoder, RangeFlowEncoder)
    frames: list[int] = []
    stamps: list[float] = []
    thetas: list[np.ndarray | None] = []
    pending: list[np.ndarray] = []  # images whose pairs are not yet computed, after the last one computed

    def flush() -> None:
        """theta of the pairs among ``pending``, keeping the last image for the next pair; the flow
        encoder describes each image once a call."""
        if len(pending) < 2:
            return
        with torch.inference_mode(), one_torch_thread():  # beside ICP's thread, and the same bits on any machine (nn.threads)
            if flow:
                out = model.encoder.sequence(torch.from_numpy(np.stack(pending)))
                theta = out.theta
            else:
                pairs = [stack_pair(a, b) for a, b in zip(pending[:-1], pending[1:])]
                theta = model.encoder(torch.from_numpy(np.stack(pairs)).float())
        thetas.extend(theta.numpy().astype(np.float32))
        del pending[:-1]

    for frame, stamp, image in ctx.progress(iter_images(images, shape), images.rows, "dl_pe"):
        frames.append(frame)
        stamps.append(stamp)
        if not pending and not thetas:
            thetas.append(None)
        pending.append(image)
        if len(pending) == ctx.config.batch_size + 1:
            flush()
    flush()
    ctx.output.write_table(
        pa.table(
            {
                "frame": pa.array(frames, type=pa.int32()),
                "stamp": pa.array(stamps, type=pa.float64()),
                "theta": optional_list_column(thetas, pa.float32()),
            },
            schema=load_schema("dl_features").arrow,
        )
    )
    ctx.output.meta.update({"encoder_digest": model.encoder_digest, "weights_sha256": model.sha256, "dim": model.config.dl_dim})


STAGE = Stage(
    name="dl_pe",
    version=1,
    inputs=("range_image",),
    config_type=DlPeConfig,
    schema="dl_features",
    compute=compute,
    key_extra=encoder_key,
    doc="theta_DL of every scan pair from the DL-PE range-image CNN",
)
