"""The regression's plots, drawn by the driver from the poses the workers sent back (so they exist
even when the workers' DIR/NN/ folders are on other machines): per sequence the trajectory
against the ground truth and t_err / r_err against segment length, as the KITTI leaderboard
draws them, plus the overall segment-error curves. The drawing is evaluation.report's."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from inaf_batch.evaluation.report import plot_segment_errors, plot_top_view
from inaf_batch.regression.tasks import SequenceOutcome

PLOTS_DIR = "plots"
KITTI_GROUND_PLANE = ("x", "z")  # KITTI's ground truth is the left camera's: y points down


def write_plots(out: Path, outcomes: Sequence[SequenceOutcome], overall_per_length: Mapping[str, Any]) -> dict[str, list[str]]:
    """Write the PNGs under out/plots/; return, per sequence (and 'all'), their paths relative to out."""
    folder = out / PLOTS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    written: dict[str, list[str]] = {}
    for outcome in outcomes:
        if not outcome.ok or outcome.gt_poses is None or outcome.est_poses is None:
            continue
        trajectory = folder / f"{outcome.sequence}_trajectory.png"
        segments = folder / f"{outcome.sequence}_segment_errors.png"
        plot_top_view(outcome.gt_poses, outcome.est_poses, trajectory, f"Sequence {outcome.sequence}", plane=KITTI_GROUND_PLANE)
        plot_segment_errors(outcome.metrics.get("per_length", {}), segments)
        written[outcome.sequence] = [f"{PLOTS_DIR}/{trajectory.name}", f"{PLOTS_DIR}/{segments.name}"]
    if overall_per_length:
        plot_segment_errors(overall_per_length, folder / "segment_errors.png")
        written["all sequences"] = [f"{PLOTS_DIR}/segment_errors.png"]
    return written
