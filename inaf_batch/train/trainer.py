"""A generic, deterministic, resumable training loop for the learned parts.

The loop knows nothing about the model or the data: it gets a ``torch.nn.Module``, a map-style
``Dataset`` and a ``loss_fn(model, batch) -> Tensor`` where ``batch`` is what the default collate
makes of the dataset's items (typically a dict of tensors).

What lands in ``out_dir``:

- ``split.json``: the 80/20 shuffled split, made once (train and val indices, n, seed), or the
  split the caller gave (``given``: whole drives held out for validation).
- ``last.pt``: everything needed to resume (model, optimiser, scheduler, epoch, step, best so far,
  bad-epoch count, history, RNG states); readable with ``torch.load(weights_only=True)``.
- ``best.pt``: the model at the best validation loss (a plain state dict, or whatever
  ``save_best`` writes).
- ``history.json`` and ``loss_curve.png``: rewritten after every epoch.

Every file is written to a temporary file in ``out_dir`` and moved into place with ``os.replace``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import pickle
import random
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Subset

from inaf_batch.errors import ConfigError, InafError
from inaf_batch.io import atomic
from inaf_batch.io.atomic import atomic_path

SPLIT_FILE = "split.json"
LAST_FILE = "last.pt"
BEST_FILE = "best.pt"
HISTORY_FILE = "history.json"
CURVE_FILE = "loss_curve.png"

_CHECKPOINT_FORMAT = 1

# Fields that may change between a run and its resumption; all others must match last.pt.
_RESUMABLE_CHANGES = frozenset({"max_epochs", "patience"})


class TrainingError(InafError):
    """Training could not go on (a checkpoint that does not fit, no usable result)."""


class TrainingDiverged(TrainingError):
    """The training loss became NaN or infinite."""


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 16
    learning_rate: float = 1e-3
    decay_rate: float = 0.9  # learning rate x decay_rate ...
    decay_steps: int = 10_000  # ... every decay_steps optimiser steps (staircase)
    max_epochs: int = 200
    patience: int = 15  # early stopping: epochs without validation improvement
    val_fraction: float = 0.2  # shuffled split, fixed once
    seed: int = 0
    weight_decay: float = 0.0
    grad_clip: float | None = 10.0  # max gradient norm; None: no clipping

    def __post_init__(self) -> None:
        problems = []
        if self.batch_size < 1:
            problems.append(f"batch_size must be >= 1, got {self.batch_size}")
        if not (self.learning_rate >= 0 and math.isfinite(self.learning_rate)):
            problems.append(f"learning_rate must be finite and >= 0, got {self.learning_rate}")
        if not (0 < self.decay_rate <= 1):
            problems.append(f"decay_rate must be in (0, 1], got {self.decay_rate}")
        if self.decay_steps < 1:
            problems.append(f"decay_steps must be >= 1, got {self.decay_steps}")
        if self.max_epochs < 1:
            problems.append(f"max_epochs must be >= 1, got {self.max_epochs}")
        if self.patience < 1:
            problems.append(f"patience must be >= 1, got {self.patience}")
        if not (0 < self.val_fraction < 1):
            problems.append(f"val_fraction must be in (0, 1), got {self.val_fraction}")
        if self.weight_decay < 0:
            problems.append(f"weight_decay must be >= 0, got {self.weight_decay}")
        if self.grad_clip is not None and not self.grad_clip > 0:
            problems.append(f"grad_clip must be > 0 or None, got {self.grad_clip}")
        if problems:
            raise ConfigError("train config", "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ConfigError("train config", f"unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
        values: dict[str, Any] = {}
        for name, value in data.items():
            try:
                if name in ("batch_size", "decay_steps", "max_epochs", "patience", "seed"):
                    if isinstance(value, bool) or float(value) != int(value):
                        raise ValueError
                    values[name] = int(value)
                elif name == "grad_clip" and value is None:
                    values[name] = None
                else:
                    if isinstance(value, bool):
                        raise ValueError
                    values[name] = float(value)
            except (TypeError, ValueError):
                raise ConfigError("train config", f"{name}: not a valid value: {value!r}") from None
        return cls(**values)


@dataclass
class TrainResult:
    best_epoch: int  # 1-based; 0 when no epoch ran
    best_val_loss: float
    epochs_run: int  # total epochs in the history, resumed ones included
    stopped_early: bool
    history: list[dict[str, Any]] = field(default_factory=list)
    checkpoint: Path = Path(BEST_FILE)  # out_dir / "best.pt"


# --------------------------------------------------------------------------------------------
# split


def split_indices(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A shuffled train/validation split of ``range(n)``: disjoint, each part sorted.

    The validation part has ``round(n * val_fraction)`` samples, clamped so that both parts hold at
    least one sample when ``n >= 2``. The same arguments always give the same split.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not (0 <= val_fraction <= 1):
        raise ValueError(f"val_fraction must be in [0, 1], got {val_fraction}")
    n_val = round(n * val_fraction)
    if n >= 2:
        n_val = min(max(n_val, 1), n - 1)
    else:
        n_val = 0
    perm = np.random.default_rng(seed).permutation(n)
    val = np.sort(perm[:n_val]).astype(np.int64)
    train = np.sort(perm[n_val:]).astype(np.int64)
    return train, val


def _load_or_make_split(out_dir: Path, n: int, config: TrainConfig, reuse: bool,
                        given: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    path = out_dir / SPLIT_FILE
    if given is not None:
        return _given_split(path, n, given)
    if reuse and path.exists():
        try:
            data = json.loads(path.read_text())
            saved_n = int(data["n"])
            train = np.asarray(data["train"], dtype=np.int64)
            val = np.asarray(data["val"], dtype=np.int64)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise ConfigError(path, f"unreadable split file ({exc}); delete it or train with resume=False") from None
        if saved_n != n:
            raise ConfigError(
                path,
                f"the split was made for {saved_n} samples but the dataset now has {n}; "
                "use a new output folder or train with resume=False",
            )
        problem = _split_problem(train, val, n)
        if problem:
            raise ConfigError(path, f"the split {problem}")
        return train, val
    train, val = split_indices(n, config.val_fraction, config.seed)
    payload = {
        "n": n,
        "seed": config.seed,
        "val_fraction": config.val_fraction,
        "train": train.tolist(),
        "val": val.tolist(),
    }
    atomic.write_text(path, json.dumps(payload) + "\n", durable=True)
    return train, val


def _split_problem(train: np.ndarray, val: np.ndarray, n: int) -> str | None:
    """What is wrong with a (train, validation) split of ``range(n)``, or None."""
    both = np.concatenate([train, val])
    if len(np.unique(both)) != len(both) or len(both) != n or (n and (both.min() < 0 or both.max() >= n)):
        return "is not a partition of the dataset's indices"
    if len(train) == 0 or len(val) == 0:
        return "has an empty train or validation part"
    return None


def _given_split(path: Path, n: int, given: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """A split the caller chose (whole drives held out for validation), checked and written."""
    train, val = (np.sort(np.asarray(part, dtype=np.int64)) for part in given)
    problem = _split_problem(train, val, n)
    if problem:
        raise ValueError(f"the given split {problem} ({n} samples)")
    atomic.write_text(path, json.dumps({"n": n, "given": True, "train": train.tolist(), "val": val.tolist()}) + "\n", durable=True)
    return train, val


# --------------------------------------------------------------------------------------------
# atomic writes


def _atomic_torch_save(obj: Any, path: Path) -> None:
    with atomic_path(path, durable=True) as tmp:
        torch.save(obj, tmp)


# --------------------------------------------------------------------------------------------
# RNG states, stored as tensors / plain numbers so that torch.load(weights_only=True) reads them


def _rng_state(loader_gen: torch.Generator) -> dict[str, Any]:
    _, keys, pos, has_gauss, cached = np.random.get_state(legacy=True)
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "loader": loader_gen.get_state(),
        "numpy": {
            "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {
            "version": int(version),
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss_next": gauss_next,
        },
    }


def _set_rng_state(state: dict[str, Any], loader_gen: torch.Generator) -> None:
    torch.set_rng_state(state["torch"])
    loader_gen.set_state(state["loader"])
    npst = state["numpy"]
    np.random.set_state(
        ("MT19937", npst["keys"].numpy().astype(np.uint32), npst["pos"], npst["has_gauss"], npst["cached_gaussian"])
    )
    py = state["python"]
    random.setstate((py["version"], tuple(int(v) for v in py["internal"].tolist()), py["gauss_next"]))


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# --------------------------------------------------------------------------------------------
# optimiser


def staircase_lr(learning_rate: float, decay_rate: float, decay_steps: int, step: int) -> float:
    """The learning rate used at optimiser step ``step`` (0-based)."""
    return learning_rate * decay_rate ** (step // decay_steps)


def make_optimizer(
    model: torch.nn.Module, config: TrainConfig
) -> tuple[torch.optim.Adam, torch.optim.lr_scheduler.LambdaLR]:
    """Adam and a staircase decay, the scheduler to be stepped once per optimiser step."""
    params = [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise TrainingError("the model has no trainable parameters")
    optimizer = torch.optim.Adam(params, lr=config.learning_rate, weight_decay=config.weight_decay)
    rate, steps = config.decay_rate, config.decay_steps
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda step: rate ** (step // steps))
    return optimizer, scheduler


# --------------------------------------------------------------------------------------------
# loop


def _batch_len(batch: Any) -> int:
    """The number of samples in a collated batch: the first dimension of its first tensor."""
    if isinstance(batch, torch.Tensor):
        return int(batch.shape[0]) if batch.ndim else 1
    if isinstance(batch, dict):
        for value in batch.values():
            n = _batch_len(value)
            if n:
                return n
        return 0
    if isinstance(batch, (list, tuple)):
        for value in batch:
            n = _batch_len(value)
            if n:
                return n
        return 0
    return 0


def _as_loss(value: Any) -> torch.Tensor:
    if not isinstance(value, torch.Tensor) or value.numel() != 1:
        raise TrainingError(f"loss_fn must return a scalar tensor, got {type(value).__name__}")
    return value.reshape(())


def _to_device(batch: Any, device: str) -> Any:
    if device == "cpu":
        return batch
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: _to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, (list, tuple)):
        return type(batch)(_to_device(v, device) for v in batch)
    return batch


def _run_validation(model: torch.nn.Module, loader: DataLoader, loss_fn: Callable, device: str = "cpu") -> float:
    model.eval()
    total, count = 0.0, 0
    with torch.no_grad():
        for batch in loader:
            batch = _to_device(batch, device)
            loss = float(_as_loss(loss_fn(model, batch)))
            n = _batch_len(batch) or 1
            total += loss * n
            count += n
    return total / count if count else float("nan")


def train(
    model: torch.nn.Module,
    dataset: Dataset,
    loss_fn: Callable[[torch.nn.Module, Any], torch.Tensor],
    config: TrainConfig,
    out_dir: Path,
    *,
    resume: bool = True,
    progress: bool = True,
    epoch_callback: Callable[[int, float], None] | None = None,
    describe: dict[str, Any] | None = None,
    save_best: Callable[[Path], None] | None = None,
    device: str = "cpu",
    split: tuple[np.ndarray, np.ndarray] | None = None,
) -> TrainResult:
    """Train ``model`` on ``dataset`` with ``loss_fn``; see the module docstring for the files.

    ``resume``: continue from ``out_dir/last.pt`` when it exists (results identical to a run that
    was never interrupted); otherwise start over, making a new split. ``epoch_callback(epoch,
    val_loss)`` runs after each epoch (1-based) once its files are written; what it raises
    propagates. ``save_best(path)``, when given, writes the best model to ``path`` (a temporary
    ``.pt`` file in ``out_dir`` that is then renamed to ``best.pt``); by default the model's state
    dict is saved. The model is left with the weights of the last epoch run, on the CPU.
    ``device``: where the model and the batches go while training ("cuda" on a GPU); files are
    written from CPU copies, so they load anywhere. ``split``: the (train, validation) indices to
    use instead of a shuffled split (a resumed run checks that its checkpoint used the same).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    n = len(dataset)  # type: ignore[arg-type]
    if n < 2:
        raise ConfigError(out_dir, f"the dataset has {n} sample(s); training needs at least 2 (train and validation)")

    last_path = out_dir / LAST_FILE
    best_path = out_dir / BEST_FILE
    resuming = resume and last_path.exists()
    if not resume:
        for stale in (last_path, best_path):
            with contextlib.suppress(FileNotFoundError):
                stale.unlink()

    train_idx, val_idx = _load_or_make_split(out_dir, n, config, reuse=resume, given=split)
    train_loader, loader_gen = _loader(dataset, train_idx, config, shuffle=True)
    val_loader, _ = _loader(dataset, val_idx, config, shuffle=False)

    model.to(device)
    optimizer, scheduler = make_optimizer(model, config)
    run = _Run()
    if resuming:
        run = _restore(_load_last(last_path, config, train_idx, val_idx), model, optimizer, scheduler, loader_gen)
    else:
        _seed_everything(config.seed)

    run.stopped_early = run.bad_epochs >= config.patience
    bar = None
    try:
        with _deterministic():
            if progress and not run.stopped_early and run.epoch <= config.max_epochs:
                bar = _progress_bar(config, run.epoch, describe)
            while not run.stopped_early and run.epoch <= config.max_epochs:
                started = time.perf_counter()
                train_loss, lr = _train_epoch(model, train_loader, loss_fn, optimizer, scheduler, config, device, run, out_dir,
                                              bar, len(train_idx))
                val_loss = _run_validation(model, val_loader, loss_fn, device)
                if val_loss < run.best_val:
                    run.best_val, run.best_epoch, run.bad_epochs = val_loss, run.epoch, 0
                    _save_best_model(model, best_path, save_best)
                else:
                    run.bad_epochs += 1
                run.history.append({"epoch": run.epoch, "train_loss": train_loss, "val_loss": val_loss, "lr": lr, "step": run.step,
                                    "seconds": time.perf_counter() - started})
                run.stopped_early = run.bad_epochs >= config.patience
                _save_last(last_path, config, model, optimizer, scheduler, run, train_idx, val_idx, loader_gen)
                _write_history(out_dir, config, describe, run.history, run.best_epoch, run.best_val, run.stopped_early)
                _write_curve(out_dir / CURVE_FILE, run.history, run.best_epoch, describe)
                if bar is not None:
                    bar.set_postfix(train=f"{train_loss:.4g}", val=f"{val_loss:.4g}", lr=f"{lr:.3g}", refresh=False)
                    bar.update(1)
                if epoch_callback is not None:
                    epoch_callback(run.epoch, val_loss)
                run.epoch += 1
    finally:
        model.to("cpu")
        if bar is not None:
            bar.close()

    return TrainResult(best_epoch=run.best_epoch, best_val_loss=run.best_val, epochs_run=len(run.history),
                       stopped_early=run.stopped_early, history=run.history, checkpoint=best_path)


@dataclass
class _Run:
    """Where a training run stands: what a resumed run restores from ``last.pt``."""

    epoch: int = 1  # the next epoch to run, 1-based
    step: int = 0
    best_val: float = math.inf
    best_epoch: int = 0
    bad_epochs: int = 0
    stopped_early: bool = False
    history: list[dict[str, Any]] = field(default_factory=list)


def _loader(dataset: Dataset, indices: np.ndarray, config: TrainConfig, shuffle: bool) -> tuple[DataLoader, torch.Generator]:
    generator = torch.Generator()
    generator.manual_seed(config.seed)
    return DataLoader(Subset(dataset, indices.tolist()), batch_size=config.batch_size, shuffle=shuffle,
                      generator=generator, num_workers=0), generator


def _restore(state: dict[str, Any], model: torch.nn.Module, optimizer: Any, scheduler: Any, loader_gen: torch.Generator) -> _Run:
    model.load_state_dict(state["model"])
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    run = _Run(epoch=int(state["epoch"]) + 1, step=int(state["step"]), best_val=float(state["best_val_loss"]),
               best_epoch=int(state["best_epoch"]), bad_epochs=int(state["bad_epochs"]), history=[dict(h) for h in state["history"]])
    _set_rng_state(state["rng"], loader_gen)
    return run


@contextlib.contextmanager
def _deterministic() -> Iterator[None]:
    """torch's deterministic algorithms (warning where none exists), as they were afterwards."""
    before, warn_only_before = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(before, warn_only=warn_only_before)


def _progress_bar(config: TrainConfig, first_epoch: int, describe: dict[str, Any] | None) -> Any:
    from tqdm import tqdm

    return tqdm(total=config.max_epochs, initial=first_epoch - 1, desc=describe.get("title", "train") if describe else "train",
                unit="epoch", file=sys.stderr, dynamic_ncols=True)


def _train_epoch(model: torch.nn.Module, loader: DataLoader, loss_fn: Callable[[torch.nn.Module, Any], torch.Tensor],
                 optimizer: Any, scheduler: Any, config: TrainConfig, device: str, run: _Run, out_dir: Path, bar: Any,
                 samples: int) -> tuple[float, float]:
    """One pass over the training batches: (mean training loss, the learning rate of its last step)."""
    model.train()
    total, count, lr = 0.0, 0, optimizer.param_groups[0]["lr"]
    for batch in loader:
        batch = _to_device(batch, device)
        optimizer.zero_grad(set_to_none=True)
        loss = _as_loss(loss_fn(model, batch))
        value = float(loss.detach())
        if not math.isfinite(value):
            raise TrainingDiverged(f"{out_dir}: the training loss is {value} at epoch {run.epoch}, step {run.step}")
        loss.backward()
        if config.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
        lr = optimizer.param_groups[0]["lr"]
        optimizer.step()
        scheduler.step()
        run.step += 1
        size = _batch_len(batch) or 1
        total += value * size
        count += size
        if bar is not None:  # an epoch can take minutes: show where it is
            bar.set_postfix_str(f"{count}/{samples} samples, loss {total / count:.4g}")
    return (total / count if count else float("nan")), lr


def _save_last(path: Path, config: TrainConfig, model: torch.nn.Module, optimizer: Any, scheduler: Any, run: _Run,
               train_idx: np.ndarray, val_idx: np.ndarray, loader_gen: torch.Generator) -> None:
    _atomic_torch_save(
        {
            "format": _CHECKPOINT_FORMAT,
            "config": config.to_dict(),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "epoch": run.epoch,
            "step": run.step,
            "best_val_loss": run.best_val,
            "best_epoch": run.best_epoch,
            "bad_epochs": run.bad_epochs,
            "history": run.history,
            "split": {"train": torch.from_numpy(train_idx), "val": torch.from_numpy(val_idx)},
            "rng": _rng_state(loader_gen),
        },
        path,
    )


def _load_last(path: Path, config: TrainConfig, train_idx: np.ndarray, val_idx: np.ndarray) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, EOFError, OSError, ValueError, pickle.UnpicklingError) as exc:  # truncated or foreign
        raise TrainingError(f"{path}: cannot read the checkpoint ({exc}); delete it or train with resume=False") from None
    if not isinstance(state, dict) or state.get("format") != _CHECKPOINT_FORMAT:
        raise TrainingError(f"{path}: not a checkpoint written by this trainer")
    saved = state["config"]
    current = config.to_dict()
    changed = sorted(k for k in current if k not in _RESUMABLE_CHANGES and saved.get(k) != current[k])
    if changed:
        detail = ", ".join(f"{k}: {saved.get(k)!r} -> {current[k]!r}" for k in changed)
        raise ConfigError(path, f"cannot resume with a changed config ({detail}); use a new output folder or resume=False")
    split = state["split"]
    if not (np.array_equal(split["train"].numpy(), train_idx) and np.array_equal(split["val"].numpy(), val_idx)):
        raise ConfigError(path, f"the checkpoint was trained on a different split than {path.parent / SPLIT_FILE}")
    return state


def _save_best_model(model: torch.nn.Module, best_path: Path, save_best: Callable[[Path], None] | None) -> None:
    with atomic_path(best_path, durable=True) as tmp:  # an absent file after save_best is an error
        if save_best is None:
            torch.save(model.state_dict(), tmp)
        else:
            save_best(tmp)


def _write_history(
    out_dir: Path,
    config: TrainConfig,
    describe: dict[str, Any] | None,
    history: list[dict[str, Any]],
    best_epoch: int,
    best_val: float,
    stopped_early: bool,
) -> None:
    payload = {
        "config": config.to_dict(),
        "describe": describe or {},
        "best_epoch": best_epoch,
        "best_val_loss": best_val if math.isfinite(best_val) else None,
        "stopped_early": stopped_early,
        "history": history,
    }
    atomic.write_text(out_dir / HISTORY_FILE, json.dumps(payload, indent=1, default=str) + "\n", durable=True)


def _title(describe: dict[str, Any] | None) -> str:
    if not describe:
        return "loss"
    if "title" in describe:
        return str(describe["title"])
    return ", ".join(f"{k}={v}" for k, v in describe.items())


def _write_curve(path: Path, history: list[dict[str, Any]], best_epoch: int, describe: dict[str, Any] | None) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    epochs = [h["epoch"] for h in history]
    train_l = [h["train_loss"] for h in history]
    val_l = [h["val_loss"] for h in history]
    fig = Figure(figsize=(6.4, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(epochs, train_l, marker=".", label="train")
    ax.plot(epochs, val_l, marker=".", label="validation")
    for h in history:
        if h["epoch"] == best_epoch:
            ax.axvline(best_epoch, color="0.6", linestyle="--", linewidth=0.8)
            ax.plot([best_epoch], [h["val_loss"]], marker="*", markersize=12, color="C3", linestyle="none",
                    label=f"best (epoch {best_epoch}, {h['val_loss']:.4g})")
    finite = [v for v in train_l + val_l if math.isfinite(v)]
    if finite and min(finite) > 0:
        ax.set_yscale("log")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_title(_title(describe), fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
