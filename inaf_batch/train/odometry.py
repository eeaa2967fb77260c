"""Training the learned pipelines on drives with ground truth (the simulator's KITTI sequences).

Per drive, the `features` pipeline caches ICP-QE registrations and range images through the
stage cache; the targets are the ground-truth motions in the LiDAR frame. Samples are
non-overlapping windows of consecutive scan pairs (so the 80/20 split shares no pair between
training and validation), trained with the paper's loss.

The three recipes:

- ``icp_qe``: ICP-QE encoder -> LSTM head correcting ICP's motion.
- ``dl_pe``: the flow range encoder (learned matches and a Gauss-Newton solve,
  :mod:`inaf_batch.train.range_flow`), trained on its own with the matches supervised cell by
  cell; the LSTM head corrects the motion it solves (``base = "dl"``) and starts at zero. Given
  a trained ``dl_pe`` checkpoint (``encoder_from``), its encoder is kept frozen and only the head
  is trained, on the solve's theta_DL over time (what the drive did before, which one pair's
  solve does not see).
- ``direct``: ICP-QE encoder and theta_DL of a trained DL-PE encoder (frozen: its features are
  computed once), fused by concatenation, LSTM head correcting ICP's motion. Freezing the CNN is
  what makes fusion training minutes instead of hours on two cores.
- ``attention`` and ``inaf``: as ``direct`` with the attention fusion, or with INAF's gate on
  the alignment errors of the ICP estimate (the alignment stage's)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from inaf_batch.engine import dag
from inaf_batch.errors import ConfigError, InputError
from inaf_batch.geometry import se3
from inaf_batch.geometry.range_image import RangeImageConfig, stack_pair
from inaf_batch.nn.bundle import LearnedOdometry, load_learned
from inaf_batch.nn.features import ICP_FEATURES
from inaf_batch.nn.losses import pose_errors, pose_loss
from inaf_batch.nn.model import ModelConfig, NetOutput
from inaf_batch.nn.pose import vector_from_se3
from inaf_batch.nn.range_flow import THETA_DIM
from inaf_batch.train.range_flow import FlowLossConfig, FlowTrainable, flow_loss
from inaf_batch.train.trainer import TrainConfig, TrainResult, train

RECIPES = ("icp_qe", "dl_pe", "direct", "attention", "inaf")
FUSED = ("direct", "attention", "inaf")  # both branches, the DL-PE encoder frozen


def trains_encoder(recipe: str, encoder_from: LearnedOdometry | None) -> bool:
    """Whether a recipe trains the range encoder: ``dl_pe`` from nothing. Given a trained one, it
    stays frozen (a fusion's, or ``dl_pe``'s own when only its head is trained)."""
    return recipe == "dl_pe" and encoder_from is None


def frozen_encoder(recipe: str, encoder_from: LearnedOdometry | None) -> bool:
    """Whether a recipe feeds theta_DL of a trained encoder it does not change."""
    return recipe in FUSED or (recipe == "dl_pe" and not trains_encoder(recipe, encoder_from))


@dataclass(frozen=True)
class RecipeConfig:
    """What the loss and the samples look like (the model's size is in ModelConfig)."""

    window: int = 16  # consecutive scan pairs per sample
    alpha: float = 0.8  # (1 - alpha) MAE + alpha MSE
    rotation_weight: float = 20.0  # lambda: metres per radian in the loss
    chained_weight: float = 1.0  # weight of the same loss on the motions chained along the window
    # INAF's motion gate: weight of the same losses on the mix of ICP's and DL-PE's motions before
    # the head's correction. Trained through the head alone, the gate need not choose (the head
    # makes up for a share left on a stalled ICP); so supervised, the gate itself takes each axis
    # from the branch that reads it, and the head corrects what remains.
    base_weight: float = 0.0


@dataclass
class Drive:
    """One drive's training material, a row per scan (row t: the pair t-1, t; row 0 unused)."""

    name: str
    icp_features: np.ndarray  # (N, 18) float32
    icp_relative: np.ndarray  # (N, 4, 4)
    target: np.ndarray  # (N, 4, 4) ground-truth motion in the LiDAR frame
    images: np.ndarray | None = None  # (N, 8, H, W) float16
    errors: np.ndarray | None = None  # (N, 3) alignment errors at the ICP estimate


def parse_sequences(text: str, option: str = "--train") -> list[str]:
    """'00-08', '09,10' or '00-02,05' -> two-digit sequence names (``option``: what an error names)."""
    out: list[str] = []
    for part in (p.strip() for p in text.split(",") if p.strip()):
        low, _, high = part.partition("-")
        try:
            a, b = int(low), int(high or low)
        except ValueError:
            raise ConfigError(option, f"'{text}' is not a list of sequences like 00-08 or 09,10") from None
        out.extend(f"{i:02d}" for i in range(a, b + 1))
    if not out:
        raise ConfigError(option, "no sequences given")
    return out


def lidar_motions(gt_poses: np.ndarray, sensor_to_gt: np.ndarray) -> np.ndarray:
    """Ground-truth motions T_{t-1,t} of the sensor (row 0 identity) from poses in the GT frame."""
    lidar = np.linalg.inv(sensor_to_gt) @ gt_poses @ sensor_to_gt
    return se3.relative_poses(lidar)


def load_drive(root: Path, sequence: str, cache_dir: Path | None, with_images: bool, frames: str | None = None,
               progress: dag.ProgressFn = dag.no_progress, with_errors: bool = False) -> Drive:
    """A drive's features through the stage cache (computed once, then read back)."""
    from inaf_batch.api import plan_run
    from inaf_batch.engine.readers import iter_images, registration_inputs
    from inaf_batch.engine.tables import poses_column

    planned, source, store, _ = plan_run(root, sequence=sequence, pipeline="features", cache_dir=cache_dir, frames=frames)
    until = "alignment" if with_errors else "range_image" if with_images else "icp_qe"  # the features pipeline's order
    _, entries = dag.run(planned, source, store, dag.Selection(until=until), progress=progress)
    scans = entries["ingest"]
    gt = scans.read_table(columns=["gt_pose"])
    if gt.column("gt_pose").null_count:
        raise InputError(f"{root} sequence {sequence}", "training needs ground truth for every scan")
    target = lidar_motions(poses_column(gt, "gt_pose"), np.asarray(scans.meta["sensor_to_gt"]).reshape(4, 4))
    _, _, relative, features = registration_inputs(entries["icp_qe"])
    images = None
    if with_images:
        shape = tuple(entries["range_image"].meta["shape"])
        images = np.stack([image for _, _, image in iter_images(entries["range_image"], shape)])
    errors = None
    if with_errors:
        from inaf_batch.engine.tables import fixed_values

        errors = np.array(fixed_values(entries["alignment"].read_table(columns=["errors"]), "errors", 3), dtype=np.float32)
    return Drive(sequence, np.array(features), np.array(relative), target, images, errors)


def range_image_settings() -> RangeImageConfig:
    """The range images the features pipeline makes (what a DL-PE model is trained on)."""
    from inaf_batch.engine.config import build_section, load_pipeline

    pipeline = load_pipeline("features")
    return build_section("range_image", RangeImageConfig, pipeline.sections.get("range_image", {}), {})


class WindowDataset(Dataset):
    """Non-overlapping windows of ``window`` consecutive pairs of each drive (a drive's tail
    shorter than a window is left out)."""

    def __init__(self, drives: Sequence[Drive], window: int, dl_features: Sequence[np.ndarray] | None = None,
                 with_images: bool = False) -> None:
        self.drives, self.window, self.dl, self.with_images = list(drives), window, dl_features, with_images
        self.index = [(d, start) for d, drive in enumerate(self.drives) for start in range(1, len(drive.target) - window + 1, window)]

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        d, start = self.index[i]
        drive, rows = self.drives[d], slice(start, start + self.window)
        item = {
            "icp": torch.from_numpy(drive.icp_features[rows]),
            "base": torch.from_numpy(drive.icp_relative[rows]),
            "target": torch.from_numpy(drive.target[rows]),
        }
        if self.dl is not None:
            item["dl"] = torch.from_numpy(self.dl[d][rows])
        if drive.errors is not None:
            item["errors"] = torch.from_numpy(drive.errors[rows])
        if self.with_images:
            assert drive.images is not None
            item["images"] = torch.from_numpy(drive.images[start - 1 : start + self.window])  # one more: the first pair's previous
        return item


class Trainable(torch.nn.Module):
    """The modules a recipe trains, as one module for the training loop."""

    def __init__(self, model: LearnedOdometry, train_encoder: bool) -> None:
        super().__init__()
        self.model = model
        self.net = model.net
        self.encoder = model.encoder if train_encoder else None

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.outputs(batch).relative.to(batch["target"].dtype)

    def outputs(self, batch: dict[str, torch.Tensor]) -> NetOutput:
        config = self.model.config
        dl = batch.get("dl")
        if self.encoder is not None:
            images = batch["images"].float()  # (B, T+1, 8, H, W)
            pairs = torch.cat([images[:, :-1], images[:, 1:]], dim=2)  # (B, T, 16, H, W), previous first
            b, t = pairs.shape[:2]
            dl = self.encoder(pairs.flatten(0, 1)).view(b, t, -1)
        base = batch["base"] if config.base == "icp" else None
        return self.net(batch["icp"], dl, base, errors=batch.get("errors"))


def _stats(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return values.mean(axis=0), values.std(axis=0)


def image_channel_stats(drives: Sequence[Drive], samples: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """Mean and deviation of each of the 8 channels over valid pixels of a few images, repeated
    for the stacked pair (16 channels)."""
    rng = np.random.default_rng(0)
    picks = [(d, int(i)) for d, drive in enumerate(drives) for i in rng.choice(len(drive.target), min(samples, len(drive.target)), replace=False)]
    values = np.concatenate([drives[d].images[i].reshape(8, -1).T for d, i in picks]).astype(np.float64)  # type: ignore[index]
    values = values[values[:, 7] > 0]
    mean, std = values.mean(axis=0), values.std(axis=0)
    return np.concatenate([mean, mean]), np.concatenate([std, std])


def motion_vectors(drives: Sequence[Drive], base: str) -> np.ndarray:
    """(t, phi) of what the head must output on the training pairs: the ground-truth motion
    (base identity) or ICP's residual inv(ICP) GT (base icp)."""
    target = np.concatenate([d.target[1:] for d in drives])
    if base == "icp":
        target = se3.inverse(np.concatenate([d.icp_relative[1:] for d in drives])) @ target
    return vector_from_se3(torch.from_numpy(target)).numpy()


def model_config(recipe: str, params: dict[str, Any] | None = None) -> ModelConfig:
    """The architecture of a recipe, with a search's depth and activation when given."""
    params = params or {}
    depth, activation = int(params.get("depth", 2)), str(params.get("activation", "relu"))
    common = dict(icp_in_dim=ICP_FEATURES, icp_depth=depth, fusion_depth=max(1, depth - 1), activation=activation,
                  range_width=16, range_blocks=3, dl_dim=64, lstm_hidden=128)
    if recipe == "icp_qe":
        return ModelConfig(branches=("icp",), fusion="single", base="icp", **common)
    if recipe == "dl_pe":
        common.update(range_encoder="flow", dl_dim=THETA_DIM, range_width=16, range_blocks=1)
        return ModelConfig(branches=("dl",), fusion="single", base="dl", **common)
    if recipe in FUSED:
        return ModelConfig(branches=("icp", "dl"), fusion=recipe, base="icp", **common)
    raise ConfigError("--pipeline", f"no training recipe for '{recipe}' (recipes: {', '.join(RECIPES)})")


def build_model(recipe: str, drives: Sequence[Drive], params: dict[str, Any] | None = None,
                encoder_from: LearnedOdometry | None = None, dl_features: Sequence[np.ndarray] | None = None) -> LearnedOdometry:
    """A fresh model for a recipe, its input normalisation set from the training drives."""
    config = model_config(recipe, params)
    image = range_image_settings() if "dl" in config.branches else None
    if encoder_from is not None and encoder_from.range_image is not None:
        image = encoder_from.range_image
        kind = encoder_from.config  # the fused encoder's own architecture
        config = dataclasses.replace(config, range_encoder=kind.range_encoder, dl_dim=kind.dl_dim,
                                     range_width=kind.range_width, range_blocks=kind.range_blocks,
                                     # INAF mixes ICP's and DL-PE's motions per axis where the encoder solves for one
                                     motion_gate=recipe == "inaf" and kind.range_encoder == "flow")
    model = LearnedOdometry.create(config, image)
    if model.net.icp_encoder is not None:
        mean, std = _stats(np.concatenate([d.icp_features[1:] for d in drives]))
        model.net.icp_encoder.set_input_stats(torch.from_numpy(mean), torch.from_numpy(std))
    # base "dl": the solve's errors are not known before it is trained; a tenth of the motion's spread
    outputs = motion_vectors(drives, "identity" if config.base == "dl" else config.base)
    scale = outputs.std(axis=0) * (0.1 if config.base == "dl" else 1.0)
    model.net.head.set_output_scale(torch.from_numpy(np.maximum(scale, 1e-6)).float())
    if trains_encoder(recipe, encoder_from):
        assert model.encoder is not None
        mean, std = image_channel_stats(drives)
        model.encoder.set_input_stats(torch.from_numpy(mean).float(), torch.from_numpy(std).float())
    if frozen_encoder(recipe, encoder_from):
        if encoder_from is None or encoder_from.encoder is None:
            raise ConfigError("--encoder", f"{recipe} needs a trained DL-PE checkpoint for its image encoder")
        assert model.encoder is not None
        model.encoder.load_state_dict(encoder_from.encoder.state_dict())
        model.encoder.requires_grad_(False)
        if config.range_encoder == "flow":  # the frozen encoder's theta_DL, as prepare() computed it
            set_dl_stats(model, dl_features if dl_features is not None else encoder_features(model, drives))
    return model


def set_dl_stats(model: LearnedOdometry, features: Sequence[np.ndarray]) -> None:
    """Normalisation of the flow encoder's theta_DL inside the net, from its values on the drives."""
    values = np.concatenate([f[1:] for f in features]).astype(np.float64)
    model.net.dl_mean.copy_(torch.from_numpy(values.mean(axis=0)).float())
    model.net.dl_std.copy_(torch.from_numpy(np.maximum(values.std(axis=0), 1e-6)).float())


def encoder_features(model: LearnedOdometry, drives: Sequence[Drive], batch: int = 32) -> list[np.ndarray]:
    """theta_DL of every pair of every drive (row 0 zeros), with the model's frozen encoder."""
    from inaf_batch.nn.range_flow import RangeFlowEncoder

    assert model.encoder is not None
    model.encoder.eval()
    out = []
    for drive in drives:
        assert drive.images is not None
        theta = np.zeros((len(drive.images), model.config.dl_dim), dtype=np.float32)
        with torch.inference_mode():
            for start in range(1, len(drive.images), batch):
                stop = min(start + batch, len(drive.images))
                if isinstance(model.encoder, RangeFlowEncoder):  # each image described once
                    theta[start:stop] = model.encoder.sequence(torch.from_numpy(drive.images[start - 1 : stop])).theta.numpy()
                    continue
                pairs = np.stack([stack_pair(drive.images[i - 1], drive.images[i]) for i in range(start, stop)])
                theta[start:stop] = model.encoder(torch.from_numpy(pairs).float()).numpy()
        out.append(theta)
    return out


def chain(motions: torch.Tensor) -> torch.Tensor:
    """(B, T, 4, 4) motions -> the poses they reach from the window's start, (B, T, 4, 4)."""
    poses = [motions[:, 0]]
    for t in range(1, motions.shape[1]):
        poses.append(poses[-1] @ motions[:, t])
    return torch.stack(poses, dim=1)


def make_loss(recipe: RecipeConfig) -> Callable[[torch.nn.Module, dict[str, torch.Tensor]], torch.Tensor]:
    """The paper's loss on each pair's motion, plus (``chained_weight``) the same loss on the
    motions chained along the window. The per-pair loss alone barely sees a small constant bias
    (0.004 degrees of yaw a pair is lost in 0.02 degrees of noise), yet a bias is what integrates
    into drift; chained, it grows along the window while the noise averages out. With
    ``base_weight``, the same again on the base the head corrects (INAF's mix of the branches)."""

    def motion_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        loss = pose_loss(pred, target, alpha=recipe.alpha, lam=recipe.rotation_weight)
        if recipe.chained_weight:
            loss = loss + recipe.chained_weight * pose_loss(chain(pred), chain(target), alpha=recipe.alpha, lam=recipe.rotation_weight)
        return loss

    def loss_fn(module: torch.nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        target = batch["target"]
        if not recipe.base_weight:
            return motion_loss(module(batch), target)
        out = module.outputs(batch)
        base = out.base.to(target.dtype)
        return motion_loss(out.relative.to(target.dtype), target) + recipe.base_weight * motion_loss(base, target)

    return loss_fn


def make_flow_loss(recipe: RecipeConfig) -> Callable[[torch.nn.Module, dict[str, torch.Tensor]], torch.Tensor]:
    """The flow encoder's loss (:func:`~inaf_batch.train.range_flow.flow_loss`) on every pair of the windows."""
    config = FlowLossConfig(rotation_weight=recipe.rotation_weight)

    def loss_fn(module: torch.nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return flow_loss(module(batch), batch["target"].flatten(0, 1), config)

    return loss_fn


@dataclass(frozen=True)
class TrainedPipeline:
    checkpoint: Path
    result: TrainResult
    validation: dict[str, float]  # per-pair errors of the best model on the validation windows


def prepare(recipe: str, data: Path, sequences: Iterable[str], cache_dir: Path | None, frames: str | None,
            window: int, encoder_from: LearnedOdometry | None,
            progress: dag.ProgressFn = dag.no_progress) -> tuple[list[Drive], WindowDataset]:
    with_images = recipe == "dl_pe" or recipe in FUSED
    drives = [load_drive(data, s, cache_dir, with_images, frames, progress, with_errors=recipe == "inaf") for s in sequences]
    dl = None
    if frozen_encoder(recipe, encoder_from):
        assert encoder_from is not None
        dl = encoder_features(encoder_from, drives)
    return drives, WindowDataset(drives, window, dl, with_images=trains_encoder(recipe, encoder_from))


def held_out_split(dataset: WindowDataset, training_drives: int) -> tuple[np.ndarray, np.ndarray]:
    """The windows of the first ``training_drives`` drives to train on, those of the rest to
    validate on: drives of their own, so the best epoch is the one that carries over to new
    drives (windows of the training drives are too like those beside them to tell)."""
    drive_of = np.array([d for d, _ in dataset.index], dtype=np.int64)
    indices = np.arange(len(drive_of))
    return indices[drive_of < training_drives], indices[drive_of >= training_drives]


def train_pipeline(recipe: str, data: Path, sequences: Sequence[str], out: Path, *, cache_dir: Path | None = None,
                   frames: str | None = None, train_config: TrainConfig = TrainConfig(),
                   recipe_config: RecipeConfig = RecipeConfig(), encoder: Path | None = None, params: dict[str, Any] | None = None,
                   resume: bool = True, progress: bool = True, stage_progress: dag.ProgressFn = dag.no_progress,
                   device: str = "cpu", val_sequences: Sequence[str] = ()) -> TrainedPipeline:
    """Train one recipe into ``out`` (``out/NAME.pt`` is the best checkpoint, in the format the
    stages load); resumable after an interruption. ``val_sequences``: drives to validate on
    (the best epoch is chosen by them; the model's statistics come from ``sequences`` only)
    instead of a fifth of the training drives' windows."""
    if recipe_config.base_weight < 0 or (recipe_config.base_weight and recipe != "inaf"):
        raise ConfigError("--base-weight", "a weight of 0 or more, and only for inaf, whose motion gate mixes the branches")
    out.mkdir(parents=True, exist_ok=True)
    overlap = sorted(set(sequences) & set(val_sequences))
    if overlap:
        raise ConfigError("--val", f"sequence(s) {', '.join(overlap)} are both trained and validated on")
    encoder_from = _encoder_source(recipe, encoder)
    drives, dataset = prepare(recipe, data, [*sequences, *val_sequences], cache_dir, frames, recipe_config.window, encoder_from, stage_progress)
    split = held_out_split(dataset, len(sequences)) if val_sequences else None
    if len(dataset) < 2 or (split is not None and not (len(split[0]) and len(split[1]))):
        raise InputError(data, f"too few frames for training: {len(dataset)} windows of {recipe_config.window} pairs")
    trained_drives = drives[: len(sequences)]
    torch.manual_seed(train_config.seed)  # the net's initial weights too: torch's own seed differs from run to run
    model = build_model(recipe, trained_drives, params, encoder_from, None if dataset.dl is None else dataset.dl[: len(sequences)])
    if recipe_config.base_weight and not model.config.motion_gate:
        raise ConfigError("--base-weight", "only inaf on the flow DL-PE has a motion gate whose mix it can train")
    train_encoder = trains_encoder(recipe, encoder_from)
    flow = train_encoder and model.config.range_encoder == "flow"
    trainable: torch.nn.Module = FlowTrainable(model.encoder) if flow else Trainable(model, train_encoder=train_encoder)
    checkpoint = out / f"{recipe}.pt"
    meta = {
        "pipeline": recipe,
        "train_sequences": list(sequences),
        "val_sequences": list(val_sequences),
        "frames": frames,
        "windows": len(dataset),
        "train": train_config.to_dict(),
        "recipe": dataclasses.asdict(recipe_config),
        "encoder_from": None if encoder_from is None else encoder_from.sha256,
    }

    def save_best(path: Path) -> None:
        model.save(path, meta)

    loss = make_flow_loss(recipe_config) if flow else make_loss(recipe_config)
    result = train(trainable, dataset, loss, train_config, out, resume=resume, progress=progress,
                   describe={"title": f"{recipe}: {', '.join(sequences)}"}, save_best=save_best, device=device, split=split)
    shutil.copyfile(result.checkpoint, checkpoint)
    best = load_learned(checkpoint)
    if flow:  # the net normalises theta_DL with the trained encoder's statistics
        set_dl_stats(best, encoder_features(best, trained_drives))
        best.save(checkpoint, meta)
        best = load_learned(checkpoint)
    validation = validation_errors(best, dataset, out)
    (out / "validation.json").write_text(json.dumps(validation, indent=2))
    return TrainedPipeline(checkpoint, result, validation)


def _encoder_source(recipe: str, encoder: Path | None) -> LearnedOdometry | None:
    """The checkpoint whose DL-PE encoder a recipe keeps frozen, refused in one line where it has
    none or where the recipe has no image branch."""
    if encoder is None:
        return None
    if recipe == "icp_qe":
        raise ConfigError("--encoder", "icp_qe has no image branch: leave --encoder out")
    source = load_learned(encoder)
    if source.encoder is None:
        raise ConfigError("--encoder", f"{encoder} has no DL-PE image encoder (dl_pe, direct, attention and inaf checkpoints have one)")
    return source


def validation_errors(model: LearnedOdometry, dataset: WindowDataset, out: Path) -> dict[str, float]:
    """Per-pair translation (m) and rotation (deg) errors of the model and of ICP alone on the
    validation windows (the split the training wrote)."""
    split = json.loads((out / "split.json").read_text())
    module = Trainable(model, train_encoder=dataset.with_images).eval()
    errors_model, errors_icp = [], []
    with torch.inference_mode():
        for i in split["val"]:
            item = {k: v.unsqueeze(0) for k, v in dataset[int(i)].items()}
            errors_model.append([e.numpy().ravel() for e in pose_errors(module(item), item["target"])])
            errors_icp.append([e.numpy().ravel() for e in pose_errors(item["base"], item["target"])])

    def mean(errors: list, k: int, scale: float = 1.0) -> float:
        return float(np.mean(np.concatenate([e[k] for e in errors])) * scale)

    return {
        "pairs": int(sum(len(e[0]) for e in errors_model)),
        "model_translation_m": mean(errors_model, 0),
        "model_rotation_deg": mean(errors_model, 1, 180 / np.pi),
        "icp_translation_m": mean(errors_icp, 0),
        "icp_rotation_deg": mean(errors_icp, 1, 180 / np.pi),
    }


def tune_pipeline(recipe: str, data: Path, sequences: str, out: Path, *, cache_dir: Path | None = None, frames: str | None = None,
                  recipe_config: RecipeConfig = RecipeConfig(), encoder: Path | None = None, trials: int = 12, epochs: int = 27,
                  seed: int = 0, stage_progress: dag.ProgressFn = dag.no_progress) -> Any:
    """Hyperband over batch size, learning rate, depth and activation for one recipe."""
    from inaf_batch.train.tune import SearchSpace, tune

    encoder_from = _encoder_source(recipe, encoder)
    drives, dataset = prepare(recipe, data, parse_sequences(sequences), cache_dir, frames, recipe_config.window, encoder_from, stage_progress)

    def build(params: dict[str, Any]) -> tuple[torch.nn.Module, Callable]:
        model = build_model(recipe, drives, params, encoder_from, dataset.dl)
        return Trainable(model, train_encoder=trains_encoder(recipe, encoder_from)), make_loss(recipe_config)

    out.mkdir(parents=True, exist_ok=True)
    return tune(build, dataset, SearchSpace(), TrainConfig(seed=seed), out, trials=trials, max_epochs=epochs, seed=seed)
