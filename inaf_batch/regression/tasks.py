"""One sequence of a regression: what a worker is told (SequenceTask) and what it sends back
(SequenceOutcome). Both are plain picklable dataclasses, so a local process pool and Ray carry
them alike. Importing this module imports nothing heavy (not even numpy): a pool worker sets its
thread limits first, and run_sequence imports the library after."""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

# The per-sequence figures kept from metrics.json (the rest of it stays in DIR/NN/).
KEPT_METRICS = ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "segments", "frames", "path_length_m")


@dataclass(frozen=True)
class SequenceTask:
    """Everything a worker needs; paths are absolute, so a worker's own cwd does not matter."""

    kitti_root: Path
    sequence: str
    pipeline: str
    out: Path  # DIR/NN/
    cache_dir: Path  # shared by every task: on a cluster, storage every node mounts at this path
    frames: str | None = None
    overrides: tuple[str, ...] = ()


@dataclass(frozen=True)
class SequenceOutcome:
    """A sequence's figures (or its error) and the poses the driver plots."""

    sequence: str
    error: str | None = None
    metrics: dict[str, Any] = field(default_factory=dict)  # KEPT_METRICS plus per_length
    wall_s: float = 0.0
    fps: float | None = None  # frames / wall seconds of this run (cached stages make it faster)
    pipeline_fps: float | None = None  # metrics.json's: compute time of every stage, cached or not
    cached_stages: int = 0
    stages: int = 0
    host: str = ""
    versions: dict[str, str] = field(default_factory=dict)
    gt_poses: np.ndarray | None = None  # (N, 4, 4) in KITTI's camera frame
    est_poses: np.ndarray | None = None

    @property
    def ok(self) -> bool:
        return self.error is None

    @classmethod
    def failure(cls, task: SequenceTask, error: str, wall_s: float = 0.0) -> SequenceOutcome:
        return cls(sequence=task.sequence, error=error, wall_s=wall_s, host=socket.gethostname())


def run_sequence(task: SequenceTask) -> SequenceOutcome:
    """Run one sequence through the library; never raises, so one bad sequence cannot sink the
    others (Ray's retries still cover a worker that dies)."""
    started = time.perf_counter()
    try:
        return _run(task, started)
    except Exception as exc:  # noqa: BLE001 - reported per sequence, with the exception's own words
        return SequenceOutcome.failure(task, _describe(exc), time.perf_counter() - started)


def _describe(exc: Exception) -> str:
    from inaf_batch.errors import InafError

    # InafError messages already name the file and the problem; others need their type to make sense
    return str(exc) if isinstance(exc, InafError) else f"{type(exc).__name__}: {exc}"


def _run(task: SequenceTask, started: float) -> SequenceOutcome:
    import numpy as np

    from inaf_batch import api
    from inaf_batch.io.trajectories import read_trajectory

    source = api.open_source(task.kitti_root, sequence=task.sequence, frames=task.frames)
    if source.gt_poses is None:
        raise ValueError(f"sequence {task.sequence} has no ground truth (poses/{task.sequence}.txt): nothing to regress on")
    # one lane: the executor already runs a sequence per core (a 1-CPU task on Ray), so stages
    # run one at a time here, save a streamed pair
    result = api.run(task.kitti_root, sequence=task.sequence, pipeline=task.pipeline, out=task.out,
                     cache_dir=task.cache_dir, overrides=task.overrides, frames=task.frames, lanes=1)
    wall = time.perf_counter() - started
    metrics = result.metrics
    if metrics is None:
        raise ValueError(f"pipeline {task.pipeline} wrote no metrics.json: does it end with the metrics stage?")
    kept = {key: metrics.get(key) for key in KEPT_METRICS} | {"per_length": metrics.get("per_length") or {}}
    return SequenceOutcome(
        sequence=task.sequence,
        metrics=kept,
        wall_s=wall,
        fps=round(metrics["frames"] / wall, 3) if wall > 0 else None,
        pipeline_fps=metrics.get("fps"),
        cached_stages=sum(r.cached for r in result.records),
        stages=len(result.records),
        host=socket.gethostname(),
        versions=dict(result.manifest.get("versions", {})),
        gt_poses=np.asarray(source.gt_poses, dtype=np.float64),
        est_poses=read_trajectory(task.out / "trajectory_kitti.txt", "kitti").poses,
    )
