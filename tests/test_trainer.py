"""The generic training loop and the Hyperband search, on a tiny synthetic regression problem."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from inaf_batch.errors import ConfigError
from inaf_batch.train import (
    SearchSpace,
    TrainConfig,
    make_optimizer,
    split_indices,
    staircase_lr,
    train,
    tune,
)


class Regression(torch.utils.data.Dataset):
    """y = A x + noise, items as dicts of tensors like the real datasets."""

    def __init__(self, n: int = 64, seed: int = 0) -> None:
        g = np.random.default_rng(seed)
        a = g.normal(size=(2, 4))
        self.x = torch.tensor(g.normal(size=(n, 4)), dtype=torch.float32)
        self.y = torch.tensor(self.x.numpy() @ a.T + 0.01 * g.normal(size=(n, 2)), dtype=torch.float32)

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": self.x[i], "y": self.y[i]}


def mse(model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    return torch.nn.functional.mse_loss(model(batch["x"]), batch["y"])


def make_model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    # dropout makes the test depend on the global torch RNG being restored on resume
    return torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Dropout(0.1), torch.nn.Linear(8, 2))


def cfg(**kw) -> TrainConfig:
    base = {"batch_size": 16, "learning_rate": 1e-2, "max_epochs": 3, "patience": 50, "seed": 0}
    base.update(kw)
    return TrainConfig(**base)


def losses(history: list[dict]) -> list[tuple]:
    return [(h["epoch"], h["train_loss"], h["val_loss"], h["lr"], h["step"]) for h in history]


def same_weights(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_config_round_trip_and_validation() -> None:
    c = TrainConfig(batch_size=8, grad_clip=None)
    assert TrainConfig.from_dict(c.to_dict()) == c
    assert TrainConfig.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    with pytest.raises(ConfigError, match="unknown"):
        TrainConfig.from_dict({"batch": 3})
    with pytest.raises(ConfigError, match="val_fraction"):
        TrainConfig(val_fraction=1.0)


def test_split_disjoint_sorted_fixed() -> None:
    train_idx, val_idx = split_indices(64, 0.2, seed=3)
    assert len(val_idx) == 13 and len(train_idx) == 51
    assert not set(train_idx) & set(val_idx)
    assert sorted(set(train_idx) | set(val_idx)) == list(range(64))
    assert list(train_idx) == sorted(train_idx) and list(val_idx) == sorted(val_idx)
    again = split_indices(64, 0.2, seed=3)
    assert np.array_equal(again[0], train_idx) and np.array_equal(again[1], val_idx)
    assert not np.array_equal(split_indices(64, 0.2, seed=4)[1], val_idx)
    for n in (2, 3):
        t, v = split_indices(n, 0.2, 0)
        assert len(t) >= 1 and len(v) >= 1
        t, v = split_indices(n, 0.99, 0)
        assert len(t) >= 1 and len(v) >= 1


def test_train_writes_files_and_learns(tmp_path: Path) -> None:
    out = tmp_path / "run"
    model = make_model()
    saved: list[Path] = []

    def save_best(path: Path) -> None:
        saved.append(path)
        torch.save({"kind": "custom", "state": model.state_dict()}, path)

    result = train(model, Regression(), mse, cfg(max_epochs=6), out, progress=False,
                   describe={"title": "tiny"}, save_best=save_best)
    vals = [h["val_loss"] for h in result.history]
    assert vals[-1] < 0.5 * vals[0]
    assert result.epochs_run == 6 and not result.stopped_early
    assert result.best_val_loss == min(vals) and vals[result.best_epoch - 1] == result.best_val_loss
    assert result.checkpoint == out / "best.pt"
    assert torch.load(out / "best.pt", weights_only=True)["kind"] == "custom"
    assert saved and all(p.parent == out and p.suffix == ".pt" for p in saved)

    split = json.loads((out / "split.json").read_text())
    assert split["n"] == 64 and split["seed"] == 0
    assert not set(split["train"]) & set(split["val"]) and len(split["train"]) + len(split["val"]) == 64
    history = json.loads((out / "history.json").read_text())
    assert [h["val_loss"] for h in history["history"]] == vals and history["best_epoch"] == result.best_epoch
    png = (out / "loss_curve.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    last = torch.load(out / "last.pt", weights_only=True)
    assert last["epoch"] == 6 and last["step"] == 6 * 4
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files left


def test_a_given_split_is_kept_and_validated_on(tmp_path: Path) -> None:
    train_idx, val_idx = np.arange(48), np.arange(48, 64)
    model = make_model()
    result = train(model, Regression(), mse, cfg(max_epochs=2), tmp_path, progress=False, split=(train_idx, val_idx))
    split = json.loads((tmp_path / "split.json").read_text())
    assert split["given"] and split["train"] == train_idx.tolist() and split["val"] == val_idx.tolist()
    data = Regression()
    with torch.no_grad():
        model.eval()
        held_out = float(torch.nn.functional.mse_loss(model(data.x[48:]), data.y[48:]))
    assert result.history[-1]["val_loss"] == pytest.approx(held_out, rel=1e-5)
    with pytest.raises(ValueError, match="not a partition"):
        train(make_model(), Regression(), mse, cfg(max_epochs=1), tmp_path / "bad", progress=False, split=(train_idx, train_idx))


def test_deterministic(tmp_path: Path) -> None:
    a, b = make_model(), make_model()
    ra = train(a, Regression(), mse, cfg(), tmp_path / "a", progress=False)
    rb = train(b, Regression(), mse, cfg(), tmp_path / "b", progress=False)
    assert losses(ra.history) == losses(rb.history)
    assert same_weights(a, b)


def test_resume_equals_uninterrupted(tmp_path: Path) -> None:
    whole = make_model()
    rw = train(whole, Regression(), mse, cfg(max_epochs=4), tmp_path / "whole", progress=False)

    part = make_model()
    train(part, Regression(), mse, cfg(max_epochs=2), tmp_path / "part", progress=False)
    resumed = make_model(seed=123)  # a fresh instance with other weights: last.pt must override them
    rr = train(resumed, Regression(), mse, cfg(max_epochs=4), tmp_path / "part", progress=False)

    assert losses(rr.history) == losses(rw.history)
    assert same_weights(resumed, whole)
    assert rr.best_epoch == rw.best_epoch and rr.best_val_loss == rw.best_val_loss
    assert torch.equal(
        torch.load(tmp_path / "part" / "best.pt", weights_only=True)["0.weight"],
        torch.load(tmp_path / "whole" / "best.pt", weights_only=True)["0.weight"],
    )


def test_resume_with_other_dataset_size_raises(tmp_path: Path) -> None:
    train(make_model(), Regression(64), mse, cfg(max_epochs=1), tmp_path, progress=False)
    with pytest.raises(ConfigError, match="split.*64 samples.*now has 50"):
        train(make_model(), Regression(50), mse, cfg(max_epochs=2), tmp_path, progress=False)
    with pytest.raises(ConfigError, match="learning_rate"):
        train(make_model(), Regression(64), mse, cfg(max_epochs=2, learning_rate=0.5), tmp_path, progress=False)
    # resume=False starts over with a new split
    r = train(make_model(), Regression(50), mse, cfg(max_epochs=1), tmp_path, resume=False, progress=False)
    assert r.epochs_run == 1 and json.loads((tmp_path / "split.json").read_text())["n"] == 50


def test_early_stopping(tmp_path: Path) -> None:
    r = train(make_model(), Regression(), mse, cfg(learning_rate=0.0, patience=2, max_epochs=20), tmp_path,
              progress=False)
    assert r.stopped_early and r.epochs_run == 3 and r.best_epoch == 1
    # resuming a finished run does nothing more
    again = train(make_model(), Regression(), mse, cfg(learning_rate=0.0, patience=2, max_epochs=20), tmp_path,
                  progress=False)
    assert again.stopped_early and again.epochs_run == 3


def test_staircase_decay(tmp_path: Path) -> None:
    c = cfg(learning_rate=0.1, decay_rate=0.5, decay_steps=3)
    model = make_model()
    opt, sched = make_optimizer(model, c)
    seen = []
    for _ in range(8):
        seen.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert seen == pytest.approx([0.1, 0.1, 0.1, 0.05, 0.05, 0.05, 0.025, 0.025], rel=1e-12)
    assert staircase_lr(0.1, 0.5, 3, 6) == pytest.approx(0.025)

    # through train: 51 training samples, batch 16 -> 4 steps an epoch; "lr" is the last step's
    r = train(make_model(), Regression(), mse, c, tmp_path, progress=False)
    for h in r.history:
        assert h["step"] == 4 * h["epoch"]
        assert h["lr"] == pytest.approx(staircase_lr(0.1, 0.5, 3, h["step"] - 1), rel=1e-12)


def test_epoch_callback_exception_propagates(tmp_path: Path) -> None:
    calls = []

    def cb(epoch: int, val: float) -> None:
        calls.append((epoch, val))
        if epoch == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(make_model(), Regression(), mse, cfg(max_epochs=5), tmp_path, progress=False, epoch_callback=cb)
    assert [e for e, _ in calls] == [1, 2]
    assert torch.load(tmp_path / "last.pt", weights_only=True)["epoch"] == 2


ACTIVATIONS = {"relu": torch.nn.ReLU, "elu": torch.nn.ELU, "gelu": torch.nn.GELU, "tanh": torch.nn.Tanh}


def build(params: dict):
    layers: list[torch.nn.Module] = []
    width = 4
    for _ in range(params["depth"]):
        layers += [torch.nn.Linear(width, 8), ACTIVATIONS[params["activation"]]()]
        width = 8
    layers.append(torch.nn.Linear(width, 2))
    return torch.nn.Sequential(*layers), mse


def test_tune(tmp_path: Path) -> None:
    result = tune(build, Regression(), SearchSpace(), cfg(), tmp_path, trials=3, max_epochs=3, seed=0, progress=False)
    assert set(result.best_params) == {"batch_size", "learning_rate", "depth", "activation"}
    assert math.isfinite(result.best_val_loss) and len(result.trials) == 3
    report = json.loads((tmp_path / "tune.json").read_text())
    assert len(report["trials"]) == 3 and report["best_params"] == result.best_params
    assert all(t["state"] in ("COMPLETE", "PRUNED") for t in report["trials"])
    md = (tmp_path / "tune.md").read_text()
    assert md.count("\n| ") >= 4 and "| trial |" in md
    values = [t["value"] for t in result.trials if t["value"] is not None]
    assert result.best_val_loss == min(values)
    for t in result.trials:
        assert (tmp_path / f"trial-{t['number']:03d}" / "history.json").exists()
