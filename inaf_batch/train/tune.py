"""Hyperparameter search: Optuna's TPE sampler with a Hyperband pruner over ``train``.

Each trial samples ``batch_size``, ``learning_rate`` (log scale), ``depth`` and ``activation``,
asks ``build(params)`` for ``(model, loss_fn)`` and trains into ``out_dir/trial-NNN``, reporting
the validation loss after every epoch so that Hyperband can stop weak trials early. The study
lives in memory; with ``n_jobs=1`` and a seeded sampler the search is repeatable.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Dataset

from inaf_batch.errors import ConfigError
from inaf_batch.io import atomic
from inaf_batch.train.trainer import (
    TrainConfig,
    TrainingDiverged,
    TrainingError,
    train,
)

TUNE_JSON = "tune.json"
TUNE_MD = "tune.md"


@dataclass(frozen=True)
class SearchSpace:
    batch_sizes: tuple[int, ...] = (8, 16, 32)
    lr_low: float = 1e-4
    lr_high: float = 3e-3
    depths: tuple[int, ...] = (1, 2, 3)
    activations: tuple[str, ...] = ("relu", "elu", "gelu", "tanh")

    def __post_init__(self) -> None:
        problems = []
        if not self.batch_sizes or any(int(b) < 1 for b in self.batch_sizes):
            problems.append(f"batch_sizes must be non-empty and >= 1, got {self.batch_sizes}")
        if not (0 < self.lr_low <= self.lr_high):
            problems.append(f"need 0 < lr_low <= lr_high, got {self.lr_low}, {self.lr_high}")
        if not self.depths or any(int(d) < 1 for d in self.depths):
            problems.append(f"depths must be non-empty and >= 1, got {self.depths}")
        if not self.activations:
            problems.append("activations must be non-empty")
        if problems:
            raise ConfigError("search space", "; ".join(problems))

    def to_dict(self) -> dict[str, Any]:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass
class TuneResult:
    best_params: dict[str, Any]
    best_val_loss: float
    trials: list[dict[str, Any]] = field(default_factory=list)


def _sample(trial: Any, space: SearchSpace) -> dict[str, Any]:
    return {
        "batch_size": int(trial.suggest_categorical("batch_size", [int(b) for b in space.batch_sizes])),
        "learning_rate": float(trial.suggest_float("learning_rate", space.lr_low, space.lr_high, log=True)),
        "depth": int(trial.suggest_categorical("depth", [int(d) for d in space.depths])),
        "activation": str(trial.suggest_categorical("activation", [str(a) for a in space.activations])),
    }


def _trial_rows(study: Any, out_dir: Path) -> list[dict[str, Any]]:
    rows = []
    for t in study.trials:
        reported = [v for v in t.intermediate_values.values() if math.isfinite(v)]
        rows.append(
            {
                "number": t.number,
                "params": dict(t.params),
                "state": t.state.name,
                "value": t.value if t.value is not None and math.isfinite(t.value) else None,
                "best_reported": min(reported) if reported else None,
                "epochs": len(t.intermediate_values),
                "dir": str(out_dir / f"trial-{t.number:03d}"),
                "error": t.user_attrs.get("error"),
            }
        )
    return rows


def _write_reports(out_dir: Path, rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    atomic.write_text(out_dir / TUNE_JSON, json.dumps({**meta, "trials": rows}, indent=1) + "\n", durable=True)

    def key(row: dict[str, Any]) -> tuple:
        value = row["value"] if row["value"] is not None else row["best_reported"]
        return (row["value"] is None, value if value is not None else math.inf, row["number"])

    lines = [
        "# Hyperparameter search",
        "",
        f"Best: {json.dumps(meta.get('best_params'))} (validation loss {_fmt(meta.get('best_val_loss'))})",
        "",
        "| trial | state | val loss | best reported | epochs | batch size | learning rate | depth | activation |",
        "|---:|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for row in sorted(rows, key=key):
        p = row["params"]
        lr = p.get("learning_rate")
        lines.append(
            f"| {row['number']} | {row['state']} | {_fmt(row['value'])} | {_fmt(row['best_reported'])} | {row['epochs']} "
            f"| {p.get('batch_size', '')} | {'' if lr is None else f'{lr:.3g}'} | {p.get('depth', '')} "
            f"| {p.get('activation', '')} |"
        )
    atomic.write_text(out_dir / TUNE_MD, "\n".join(lines) + "\n", durable=True)


def _fmt(value: float | None) -> str:
    return "" if value is None else f"{value:.6g}"


def tune(
    build: Callable[[dict[str, Any]], tuple[torch.nn.Module, Callable]],
    dataset: Dataset,
    space: SearchSpace,
    base: TrainConfig,
    out_dir: Path,
    trials: int,
    max_epochs: int,
    seed: int = 0,
    progress: bool = True,
) -> TuneResult:
    """Search ``space`` with ``trials`` trials of at most ``max_epochs`` epochs each.

    ``build(params)`` gets ``{"batch_size", "learning_rate", "depth", "activation"}`` and returns
    ``(model, loss_fn)``; batch size and learning rate also go into the trial's ``TrainConfig``
    (``base`` with those and ``max_epochs`` replaced). Torch is seeded with ``base.seed`` before
    each ``build`` so that model initialisation is repeatable. A trial whose loss diverges is
    recorded as failed. Writes ``out_dir/tune.json`` and ``out_dir/tune.md`` after every trial.
    """
    import optuna

    if trials < 1:
        raise ConfigError("tune", f"trials must be >= 1, got {trials}")
    if max_epochs < 1:
        raise ConfigError("tune", f"max_epochs must be >= 1, got {max_epochs}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    meta: dict[str, Any] = {
        "seed": seed,
        "trials_requested": trials,
        "max_epochs": max_epochs,
        "space": space.to_dict(),
        "base": base.to_dict(),
        "best_params": None,
        "best_val_loss": None,
    }

    def objective(trial: Any) -> float:
        params = _sample(trial, space)
        torch.manual_seed(base.seed)
        model, loss_fn = build(dict(params))
        config = dataclasses.replace(
            base, batch_size=params["batch_size"], learning_rate=params["learning_rate"], max_epochs=max_epochs
        )

        def report(epoch: int, val_loss: float) -> None:
            trial.report(val_loss if math.isfinite(val_loss) else math.inf, epoch)
            if trial.should_prune():
                raise optuna.TrialPruned(f"pruned at epoch {epoch}")

        try:
            result = train(
                model,
                dataset,
                loss_fn,
                config,
                out_dir / f"trial-{trial.number:03d}",
                resume=False,
                progress=False,
                epoch_callback=report,
                describe={"title": f"trial {trial.number}: " + ", ".join(f"{k}={_short(v)}" for k, v in params.items())},
            )
        except TrainingDiverged as exc:
            trial.set_user_attr("error", str(exc))
            raise
        return result.best_val_loss

    def after_trial(study: Any, _trial: Any) -> None:
        try:
            best = study.best_trial
            meta["best_params"], meta["best_val_loss"] = dict(best.params), best.value
        except ValueError:  # no completed trial yet
            pass
        _write_reports(out_dir, _trial_rows(study, out_dir), meta)
        if bar is not None:
            if meta["best_val_loss"] is not None:
                bar.set_postfix(best=f"{meta['best_val_loss']:.4g}", refresh=False)
            bar.update(1)

    verbosity = optuna.logging.get_verbosity()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    bar = None
    try:
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=trials, desc="tune", unit="trial", file=sys.stderr, dynamic_ncols=True)
        study = optuna.create_study(
            direction="minimize",
            sampler=optuna.samplers.TPESampler(seed=seed),
            pruner=optuna.pruners.HyperbandPruner(min_resource=1, max_resource=max_epochs, reduction_factor=3),
        )
        study.optimize(objective, n_trials=trials, n_jobs=1, catch=(TrainingDiverged,), callbacks=[after_trial])
    finally:
        if bar is not None:
            bar.close()
        optuna.logging.set_verbosity(verbosity)

    rows = _trial_rows(study, out_dir)
    if meta["best_params"] is None:
        raise TrainingError(f"{out_dir}: no trial completed ({', '.join(r['state'] for r in rows)}); see {out_dir / TUNE_MD}")
    return TuneResult(best_params=dict(meta["best_params"]), best_val_loss=float(meta["best_val_loss"]), trials=rows)


def _short(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, float) else str(value)
