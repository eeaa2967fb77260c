"""Command line: thin click commands over the library. Exit 0 on success, 2 on bad input or usage
(one line on stderr naming the file and the problem), 1 on an internal error."""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from functools import wraps
from pathlib import Path
from typing import Any

import click

from inaf_batch import __version__
from inaf_batch.engine.config import DEFAULT_PIPELINE
from inaf_batch.errors import CacheError, ConfigError, InafError, InputError

EXIT_INTERNAL = 1
EXIT_INPUT = 2


def _fail(message: str, code: int) -> None:
    click.echo(f"inaf-batch: error: {message}", err=True)
    sys.exit(code)


def friendly_errors(command: Callable[..., Any]) -> Callable[..., Any]:
    """One line and the right exit code instead of a traceback (INAF_DEBUG=1 shows it)."""

    @wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except click.exceptions.Exit:
            raise
        except (click.ClickException, click.Abort):
            raise
        except InputError as exc:
            _fail(str(exc), EXIT_INPUT)
        except (CacheError, InafError) as exc:
            _fail(str(exc), EXIT_INTERNAL)
        except KeyboardInterrupt:
            _fail("interrupted; finished stages stay cached", 130)
        except Exception as exc:  # noqa: BLE001 - the last resort keeps the promise of one line
            if os.environ.get("INAF_DEBUG"):
                raise
            _fail(f"internal error: {type(exc).__name__}: {exc} (INAF_DEBUG=1 shows the traceback)", EXIT_INTERNAL)

    return wrapper


def tqdm_progress(items: Iterable[Any], total: int, label: str) -> Iterator[Any]:
    from tqdm import tqdm

    yield from tqdm(items, total=total, desc=f"{label:<9}", unit="scan", file=sys.stderr, leave=False, dynamic_ncols=True, disable=None)


def _print_record(record: Any) -> None:
    state = "cached  " if record.cached else "computed"
    timing = f"{record.seconds:8.2f} s"
    if not record.cached and record.wait_seconds > 0.005:  # streamed: its own work, then the wait
        timing = f"{record.compute_seconds:8.2f} s (+{record.wait_seconds:.2f} s waiting on its streamed partner)"
    click.echo(f"  {record.name:<9} {state} {record.rows:>6} rows {timing}  {record.key[:12]}", err=True)


def print_summary(result: Any) -> None:
    """Where the outputs are and the headline metrics of a run."""
    metrics = result.metrics
    manifest = result.manifest
    if "topic" in manifest:  # what was picked in a ROS log, so a wrong guess is seen at once
        click.echo(f"read {manifest['topic']} of {manifest['source']}; ground truth: {manifest.get('gt_topic') or 'none'}")
    click.echo(f"outputs in {result.out}/")
    if metrics is not None:
        segment = "n/a (path < 100 m)" if metrics["t_err_pct"] is None else f"{metrics['t_err_pct']:.3f} % / {metrics['r_err_deg_per_100m']:.4f} deg/100m"
        click.echo(f"t_err / r_err: {segment}   ATE RMSE: {metrics['ate_rmse_m']:.4f} m   RPE: {metrics['rpe_trans_m']:.4f} m, {metrics['rpe_rot_deg']:.4f} deg   {metrics['frames']} frames, {metrics['path_length_m']:.1f} m, {_speed(metrics)}")


def _speed(metrics: dict[str, Any]) -> str:
    """The stages' speed by the clock; with cached stages, also what computing them all takes."""
    wall = metrics.get("wall_fps")
    if wall is None or metrics.get("cached_stages"):
        return f"{metrics['fps']} frames/s (each stage's compute time summed, cached ones as computed)"
    return f"{wall} frames/s"


def input_options(command: Callable[..., Any]) -> Callable[..., Any]:
    options = [
        click.option("--input", "input_path", required=True, type=click.Path(path_type=Path), help="A KITTI odometry root (with sequences/ and poses/) plus --sequence, one sequence folder, an .mcap file, a ROS 1 .bag (or a folder of them) or a ROS 2 bag folder."),
        click.option("--sequence", help="Sequence of a KITTI root, e.g. 00."),
        click.option("--topic", help="PointCloud2 topic of a ROS log (needed when it has several)."),
        click.option("--gt-topic", help="Ground-truth topic of a ROS log: PoseStamped, Odometry (of its child_frame_id, carried to the clouds' frame through /tf and /tf_static) or /tf (the clouds' frame in its tree's root); guessed when unambiguous; 'none' for no ground truth."),
        click.option("--frames", help="Frames A:B (B exclusive, either side optional), e.g. 0:150."),
        click.option("--pipeline", default=DEFAULT_PIPELINE, show_default=True, help="A shipped pipeline's name (inaf: the paper's method; icp: geometric only, twice as fast) or the path of a pipeline TOML file (ending in .toml or holding a /)."),
        click.option("--cache-dir", type=click.Path(path_type=Path), help="Cache of stage outputs [default: $INAF_CACHE_DIR or ./.inaf-cache]."),
        click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE", help="Override a stage setting, e.g. icp_qe.voxel_size=0.8 (repeatable)."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="inaf-batch")
def main() -> None:
    """LiDAR SLAM batch processor: a DAG of cached stages from a drive (KITTI folder, MCAP, ROS 1
    or ROS 2 bag) to a trajectory and KITTI-format metrics."""


@main.command()
@input_options
@click.option("--out", type=click.Path(path_type=Path), default=Path("inaf-out"), show_default=True, help="Folder for trajectories, metrics, plots and manifest.json.")
@click.option("--only", help="Recompute this stage from the cached stages before it (and refresh what depends on it).")
@click.option("--from", "from_stage", help="Recompute this stage and every stage after it.")
@click.option("--until", help="Stop after this stage.")
@click.option("--force", multiple=True, help="Recompute this stage even when cached (repeatable).")
@click.option("--lanes", type=click.IntRange(min=1), default=None, help="Stages computed side by side, at most (default: one per core). The outputs do not depend on it.")
@friendly_errors
def run(input_path: Path, sequence: str | None, topic: str | None, gt_topic: str | None, frames: str | None, pipeline: str, cache_dir: Path | None, overrides: tuple[str, ...], out: Path, only: str | None, from_stage: str | None, until: str | None, force: tuple[str, ...], lanes: int | None) -> None:
    """Run a pipeline on a drive and write its outputs to --out."""
    from inaf_batch import api

    result = api.run(
        input_path,
        sequence=sequence,
        topic=topic,
        gt_topic=gt_topic,
        pipeline=pipeline,
        out=out,
        cache_dir=cache_dir,
        overrides=overrides,
        frames=frames,
        only=only,
        from_stage=from_stage,
        until=until,
        force=force,
        progress=tqdm_progress,
        on_stage=_print_record,
        lanes=lanes,
    )
    print_summary(result)


@main.command()
@input_options
@friendly_errors
def stages(input_path: Path, sequence: str | None, topic: str | None, gt_topic: str | None, frames: str | None, pipeline: str, cache_dir: Path | None, overrides: tuple[str, ...]) -> None:
    """Show the plan: each stage, its cache key and whether it is cached."""
    from inaf_batch import api

    planned, source, store, resolved = api.plan_run(input_path, sequence=sequence, pipeline=pipeline, cache_dir=cache_dir, overrides=overrides, frames=frames, topic=topic, gt_topic=gt_topic)
    click.echo(f"pipeline {resolved.name} on {source.name} ({len(source.frame_ids)} frames), cache {store.root}")
    for item in planned:
        state = "cached" if item.cached else "to compute"
        click.echo(f"  {item.stage.name:<9} v{item.stage.version}  {item.key}  {state}")


@main.group()
def cache() -> None:
    """Manage the stage cache."""


def _store(cache_dir: Path | None) -> Any:
    from inaf_batch.engine.cache import CacheStore, default_cache_dir

    return CacheStore(cache_dir if cache_dir is not None else default_cache_dir())


cache_dir_option = click.option("--cache-dir", type=click.Path(path_type=Path), help="[default: $INAF_CACHE_DIR or ./.inaf-cache]")


@cache.command("ls")
@cache_dir_option
@friendly_errors
def cache_ls(cache_dir: Path | None) -> None:
    """List the entries: stage, key, rows, size, when made."""
    store = _store(cache_dir)
    total = 0
    for stage, key, path in store.entries():
        try:
            manifest = json.loads((path / "manifest.json").read_text())
            size = sum(f["bytes"] for f in manifest["files"].values())
            total += size
            click.echo(f"{stage:<9} {key}  {manifest['rows']:>6} rows  {size / 1e6:9.2f} MB  {manifest['created']}")
        except (OSError, ValueError, KeyError):
            click.echo(f"{stage:<9} {key}  (broken: run 'inaf-batch cache gc')")
    click.echo(f"{total / 1e6:.2f} MB in {store.root}")


@cache.command("verify")
@cache_dir_option
@friendly_errors
def cache_verify(cache_dir: Path | None) -> None:
    """Check every entry against its manifest's checksums; exit 1 if any is damaged."""
    store = _store(cache_dir)
    bad = 0
    count = 0
    for stage, key, path in store.entries():
        count += 1
        problem = store.verify(path)
        if problem:
            bad += 1
            click.echo(f"damaged  {stage}/{key}: {problem}")
    click.echo(f"{count - bad} of {count} entries intact")
    if bad:
        sys.exit(EXIT_INTERNAL)


@cache.command("gc")
@cache_dir_option
@click.option("--older-than", type=float, metavar="DAYS", help="Also remove entries not used for this many days.")
@click.option("--dry-run", is_flag=True, help="Only list what would be removed.")
@click.option("--checksums/--no-checksums", default=True, show_default=True, help="Read every file to find damaged entries (sizes only with --no-checksums).")
@friendly_errors
def cache_gc(cache_dir: Path | None, older_than: float | None, dry_run: bool, checksums: bool) -> None:
    """Remove leftovers of interrupted runs, damaged entries, and (with --older-than) unused ones."""
    removed = _store(cache_dir).gc(older_than_days=older_than, dry_run=dry_run, checksums=checksums)
    for path in removed:
        click.echo(f"{'would remove' if dry_run else 'removed'} {path}")
    click.echo(f"{len(removed)} removed" if not dry_run else f"{len(removed)} to remove")


@main.command()
@click.option("--trajectory", default="loop", show_default=True, help="kitti:NN (the real KITTI 00-10 ground-truth motion) or a preset: straight, turns, loop, figure-eight, stop-and-go, corridor.")
@click.option("--frames", help="Frames A:B of the trajectory (B exclusive); presets default to 1000 frames.")
@click.option("--format", "fmt", type=click.Choice(["kitti", "mcap", "bag1", "bag2"]), default="kitti", show_default=True, help="KITTI odometry folder, bare MCAP (ROS 2), ROS 1 bag or ROS 2 bag folder.")
@click.option("--scene", type=click.Choice(["urban", "suburban", "corridor", "highway"]), help="The world around the road [default: highway for kitti:01, corridor for the corridor preset, urban otherwise].")
@click.option("--seed", type=int, default=0, show_default=True, help="Same seed, same bytes.")
@click.option("--sequence", help="KITTI sequence number to write (default: NN of kitti:NN, else 00).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="KITTI root to add the sequence to; for mcap and bag1 the file itself when it ends in .mcap / .bag, else the folder the drive's file (or ROS 2 bag folder) goes into.")
@click.option("--overwrite", is_flag=True, help="Replace that sequence, file or bag folder if it exists.")
@click.option("--labels", is_flag=True, help="KITTI only: also write each point's class as SemanticKITTI does (labels/*.label; moving vehicles 252).")
@friendly_errors
def simulate(trajectory: str, frames: str | None, fmt: str, scene: str | None, seed: int, sequence: str | None, out: Path, overwrite: bool,
             labels: bool) -> None:
    """Simulate a Velodyne HDL-64E drive through a procedural scene and write it."""
    from inaf_batch.simulate import simulate as run_simulation

    result = run_simulation(trajectory, out, frames=frames, fmt=fmt, seed=seed, scene=scene, sequence=sequence, overwrite=overwrite,
                            progress=tqdm_progress, labels=labels)
    click.echo(f"{result.frames} scans in {result.seconds:.1f} s -> {result.path}")
    hint = f"--input {result.input_path}" + (f" --sequence {result.sequence}" if result.sequence else "")
    click.echo(f"next: inaf-batch run {hint}")


@main.command()
@click.option("--out", type=click.Path(path_type=Path), default=Path("out/demo"), show_default=True, help="Where the drive and the run's outputs go.")
@click.option("--frames", type=int, default=300, show_default=True, help="Scans in the demo drive.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--cache-dir", type=click.Path(path_type=Path), help="[default: $INAF_CACHE_DIR or ./.inaf-cache]")
@friendly_errors
def demo(out: Path, frames: int, seed: int, cache_dir: Path | None) -> None:
    """Simulate a short drive that comes back to its start, write it as MCAP, run the pipeline on
    it and show the metrics."""
    from inaf_batch.demo import run_demo

    result = run_demo(out, frames=frames, seed=seed, cache_dir=cache_dir, progress=tqdm_progress, on_stage=_print_record, echo=click.echo)
    print_summary(result)


def training_options(command: Callable[..., Any]) -> Callable[..., Any]:
    options = [
        click.option("--data", required=True, type=click.Path(path_type=Path, exists=True, file_okay=False), help="KITTI root with ground truth (e.g. made by `inaf-batch simulate`)."),
        click.option("--train", "sequences", default="00-08", show_default=True, help="Sequences to train on: 00-08, or 00,02,05."),
        click.option("--pipeline", "recipe", required=True, type=click.Choice(["icp_qe", "dl_pe", "direct", "attention", "inaf"]), help="Which learned pipeline's weights to train."),
        click.option("--out", type=click.Path(path_type=Path), required=True, help="Folder for the checkpoint (NAME.pt), split, history and loss curve."),
        click.option("--encoder", type=click.Path(path_type=Path, exists=True, dir_okay=False), help="A trained dl_pe checkpoint whose image encoder the fusions use, frozen [default: the shipped dl_pe]. With --pipeline dl_pe: train only that checkpoint's LSTM head, its encoder frozen."),
        click.option("--frames", help="Frames A:B of every sequence."),
        click.option("--window", type=int, default=16, show_default=True, help="Consecutive scan pairs per sample."),
        click.option("--seed", type=int, default=0, show_default=True),
        click.option("--cache-dir", type=click.Path(path_type=Path), help="Cache of stage outputs [default: $INAF_CACHE_DIR or ./.inaf-cache]."),
    ]
    for option in reversed(options):
        command = option(command)
    return command


def _encoder_path(recipe: str, encoder: Path | None) -> Path | None:
    if recipe in ("icp_qe", "dl_pe") or encoder is not None:
        return encoder
    from inaf_batch.weights import resolve

    return resolve("dl_pe")


@main.command()
@training_options
@click.option("--epochs", type=int, default=200, show_default=True, help="At most this many epochs (early stopping after --patience without improvement).")
@click.option("--patience", type=int, default=15, show_default=True)
@click.option("--batch-size", type=int, default=16, show_default=True)
@click.option("--lr", type=float, default=1e-3, show_default=True, help="Adam's learning rate (x0.9 every 10,000 steps).")
@click.option("--rotation-weight", type=float, default=20.0, show_default=True, help="Lambda of the loss: metres per radian of rotation error.")
@click.option("--chained-weight", type=float, default=1.0, show_default=True, help="Weight of the loss on the motions chained along each window (0: the paper's per-pair loss only).")
@click.option("--base-weight", type=float, default=0.0, show_default=True, help="inaf only: weight of the same loss on the motion gate's mix of ICP's and DL-PE's motions, before the head corrects it, so that the gate itself takes each axis from the branch that reads it.")
@click.option("--restart", is_flag=True, help="Start over instead of resuming what --out holds.")
@click.option("--device", default="cpu", show_default=True, help="Where to train: cpu, or cuda (cuda:N) on a machine with a GPU.")
@click.option("--val", "val_sequences", help="Drives of --data to validate on (the best epoch is chosen by them), e.g. 15-19 [default: a fifth of the training windows].")
@friendly_errors
def train(data: Path, sequences: str, recipe: str, out: Path, encoder: Path | None, frames: str | None, window: int, seed: int,
          cache_dir: Path | None, epochs: int, patience: int, batch_size: int, lr: float, rotation_weight: float, chained_weight: float,
          base_weight: float, restart: bool, device: str, val_sequences: str | None) -> None:
    """Train a learned pipeline's weights on drives with ground truth; resumes when interrupted."""
    import torch

    from inaf_batch.train.odometry import RecipeConfig, parse_sequences, train_pipeline
    from inaf_batch.train.trainer import TrainConfig

    if device != "cpu" and not (device.startswith("cuda") and torch.cuda.is_available()):
        raise ConfigError("--device", f"'{device}' is not available here (torch {torch.__version__}, CUDA "
                                      f"{'available' if torch.cuda.is_available() else 'not available'}); use cpu")

    config = TrainConfig(batch_size=batch_size, learning_rate=lr, max_epochs=epochs, patience=patience, seed=seed)
    trained = train_pipeline(recipe, data, parse_sequences(sequences), out, cache_dir=cache_dir, frames=frames, train_config=config,
                             recipe_config=RecipeConfig(window=window, rotation_weight=rotation_weight, chained_weight=chained_weight,
                                                           base_weight=base_weight),
                             encoder=_encoder_path(recipe, encoder), resume=not restart,
                             progress=True, stage_progress=tqdm_progress, device=device,
                             val_sequences=parse_sequences(val_sequences, "--val") if val_sequences else ())
    v, r = trained.validation, trained.result
    click.echo(f"best epoch {r.best_epoch} of {r.epochs_run} (validation loss {r.best_val_loss:.5f}){' - stopped early' if r.stopped_early else ''}")
    click.echo(f"validation, per pair: model {v['model_translation_m'] * 100:.2f} cm / {v['model_rotation_deg']:.4f} deg; "
               f"ICP {v['icp_translation_m'] * 100:.2f} cm / {v['icp_rotation_deg']:.4f} deg ({v['pairs']} pairs)")
    click.echo(f"checkpoint: {trained.checkpoint}  (use it with --set fusion.weights={trained.checkpoint})")


@main.command()
@training_options
@click.option("--trials", type=int, default=12, show_default=True)
@click.option("--epochs", type=int, default=27, show_default=True, help="Epochs of the longest Hyperband bracket.")
@friendly_errors
def tune(data: Path, sequences: str, recipe: str, out: Path, encoder: Path | None, frames: str | None, window: int, seed: int,
         cache_dir: Path | None, trials: int, epochs: int) -> None:
    """Hyperband search (Optuna) over batch size, learning rate, depth and activation."""
    from inaf_batch.train.odometry import RecipeConfig, tune_pipeline

    result = tune_pipeline(recipe, data, sequences, out, cache_dir=cache_dir, frames=frames, recipe_config=RecipeConfig(window=window),
                           encoder=_encoder_path(recipe, encoder), trials=trials, epochs=epochs, seed=seed, stage_progress=tqdm_progress)
    click.echo(f"best of {len(result.trials)} trials: {result.best_params} (validation loss {result.best_val_loss:.5f}); table in {out / 'tune.md'}")


@main.command()
@click.option("--data", required=True, type=click.Path(path_type=Path, exists=True, file_okay=False), help="KITTI root of drives never trained on, with ground truth.")
@click.option("--test", "sequences", default="09,10", show_default=True, help="Sequences to run.")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Folder for ablation.md, ablation.json and every run's outputs.")
@click.option("--weights", type=click.Path(path_type=Path, exists=True, file_okay=False), help="Folder of NAME.pt checkpoints to use instead of the shipped ones.")
@click.option("--frames", help="Frames A:B of every sequence.")
@click.option("--cache-dir", type=click.Path(path_type=Path), help="Cache of stage outputs [default: $INAF_CACHE_DIR or ./.inaf-cache].")
@friendly_errors
def ablate(data: Path, sequences: str, out: Path, weights: Path | None, frames: str | None, cache_dir: Path | None) -> None:
    """The paper's ablation: ICP, ICP-QE, DL-PE, direct, attention and INAF (with and without
    online adaptation) on the same drives, beside the paper's numbers."""
    from inaf_batch.ablation import ablate as run_ablation
    from inaf_batch.train.odometry import parse_sequences

    report = run_ablation(data, parse_sequences(sequences), out, weights=weights, cache_dir=cache_dir, frames=frames,
                          progress=lambda text: click.echo(text, err=True))
    click.echo((out / "ablation.md").read_text())
    click.echo(f"written: {out / 'ablation.md'}, {out / 'ablation.json'} ({len(report['rows'])} methods)")


@main.command()
@click.option("--kitti-root", required=True, type=click.Path(path_type=Path), help="KITTI odometry root with sequences/ and poses/ (e.g. made by `inaf-batch simulate`).")
@click.option("--sequences", default="00-10", show_default=True, help="Sequences to run: 00-10, 04,06 or 00-02,05.")
@click.option("--pipeline", default=DEFAULT_PIPELINE, show_default=True, help="A shipped pipeline's name (inaf: the paper's method; icp: geometric only, twice as fast) or the path of a pipeline TOML file (ending in .toml or holding a /).")
@click.option("--out", type=click.Path(path_type=Path), required=True, help="Folder for regression.json, regression.md, plots/ and each sequence's run (NN/).")
@click.option("--baseline", type=click.Path(path_type=Path), help="Baseline to gate on: a regression.json (or the file --update-baseline writes).")
@click.option("--tolerance", type=float, default=0.05, show_default=True, help="Relative: t_err_pct, r_err_deg_per_100m or ate_rmse_m above baseline x (1 + tolerance) fails; frames/s is reported, never gated.")
@click.option("--update-baseline", is_flag=True, help="Write this run to --baseline (not when a sequence failed); the gate then only reports.")
@click.option("--frames", help="Frames A:B of every sequence.")
@click.option("--set", "overrides", multiple=True, metavar="SECTION.KEY=VALUE", help="Override a stage setting in every sequence's run (repeatable).")
@click.option("--executor", "executor_kind", type=click.Choice(["local", "ray"]), default="local", show_default=True, help="A process pool here, or one Ray task per sequence.")
@click.option("--address", help="Ray cluster to run on (HEAD:6379, or auto); without it Ray starts locally for the run.")
@click.option("--jobs", type=int, help="Sequences at a time (local) or CPUs of the Ray started for the run [default: all cores].")
@click.option("--cache-dir", type=click.Path(path_type=Path), help="Stage cache shared by every sequence (on a cluster: storage every node mounts at this path) [default: $INAF_CACHE_DIR or ./.inaf-cache].")
@friendly_errors
def regress(kitti_root: Path, sequences: str, pipeline: str, out: Path, baseline: Path | None, tolerance: float, update_baseline: bool,
            frames: str | None, overrides: tuple[str, ...], executor_kind: str, address: str | None, jobs: int | None, cache_dir: Path | None) -> None:
    """Run KITTI sequences through a pipeline, report the metrics and gate them on a baseline.

    Exit 0 when every sequence ran and no gated metric is worse than the baseline by more than
    the tolerance, 1 when one is (or a sequence failed), 2 on bad input."""
    from inaf_batch.regression import RegressionRequest, make_executor, parse_sequences, run_regression

    request = RegressionRequest(kitti_root, parse_sequences(sequences), pipeline, out, frames=frames, overrides=overrides, cache_dir=cache_dir,
                                baseline=baseline, tolerance=tolerance, update_baseline=update_baseline)
    result = run_regression(request, make_executor(executor_kind, address=address, jobs=jobs), progress=lambda line: click.echo(line, err=True))
    click.echo(result.summary)
    sys.exit(result.exit_code)


@main.command("eval")
@click.option("--gt", "gt_path", required=True, type=click.Path(path_type=Path), help="Ground-truth trajectory.")
@click.option("--est", "est_path", required=True, type=click.Path(path_type=Path), help="Estimated trajectory.")
@click.option("--format", "fmt", type=click.Choice(["kitti", "tum"]), default="kitti", show_default=True, help="Format of both files.")
@click.option("--json", "json_path", type=click.Path(path_type=Path), help="Also write the metrics as JSON here.")
@friendly_errors
def evaluate(gt_path: Path, est_path: Path, fmt: str, json_path: Path | None) -> None:
    """KITTI t_err / r_err (100-800 m segments), ATE and RPE of one trajectory against another."""
    from inaf_batch.evaluation.report import compute_metrics, metrics_markdown
    from inaf_batch.io.trajectories import read_trajectory

    gt = read_trajectory(gt_path, fmt)
    est = read_trajectory(est_path, fmt)
    if len(gt.poses) != len(est.poses):
        raise InputError(est_path, f"has {len(est.poses)} poses, the ground truth {gt_path} has {len(gt.poses)}")
    metrics = compute_metrics(gt.poses, est.poses, fps=None)
    click.echo(metrics_markdown(metrics, f"{est_path.name} against {gt_path.name}"))
    if json_path is not None:
        json_path.write_text(json.dumps(metrics, indent=2) + "\n")


if __name__ == "__main__":
    main()
