"""Evaluation results of one trajectory: a JSON-safe metrics dict, a Markdown table, plots.

Plots use matplotlib's object API on an Agg canvas (no pyplot, no global backend switch, no
display), imported lazily so that importing this module stays cheap for stages that only
compute numbers.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from inaf_batch.evaluation.ate_rpe import ate_rmse, rpe_rmse
from inaf_batch.evaluation.kitti_metric import LENGTHS, kitti_errors, trajectory_distances

__all__ = ["SHORT_PATH_NOTE", "compute_metrics", "metrics_markdown", "plot_segment_errors", "plot_top_view"]

SHORT_PATH_NOTE = (
    "the KITTI segment metric needs at least 100 m of ground-truth path; only ATE and RPE are reported"
)
_AXES = {"x": 0, "y": 1, "z": 2}


def _json_float(x: float | None) -> float | None:
    """Python float, or None for NaN/inf/None (JSON has no NaN)."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def compute_metrics(gt_poses: ArrayLike, est_poses: ArrayLike, fps: float | None) -> dict[str, Any]:
    """All figures for one estimate against its ground truth, as a JSON-ready dict.

    Keys: ``t_err_pct``, ``r_err_deg_per_100m`` (KITTI, over all segments), ``segments``,
    ``per_length`` ("100".."800" -> t_err_pct, r_err_deg_per_100m, segments), ``ate_rmse_m``,
    ``rpe_trans_m``, ``rpe_rot_deg`` (RMSE, frame to frame), ``frames``, ``path_length_m``,
    ``fps`` (passed through: processing speed is measured by the caller), and ``note`` only
    when the path is too short for any KITTI segment. Undefined values are None.
    """
    gt = np.asarray(gt_poses, dtype=np.float64)
    est = np.asarray(est_poses, dtype=np.float64)
    kitti = kitti_errors(gt, est)
    rpe_t, rpe_r = rpe_rmse(gt, est, delta=1)
    metrics: dict[str, Any] = {
        "t_err_pct": _json_float(kitti.t_err_pct),
        "r_err_deg_per_100m": _json_float(kitti.r_err_deg_per_100m),
        "segments": kitti.segments,
        "ate_rmse_m": _json_float(ate_rmse(gt, est)),
        "rpe_trans_m": _json_float(rpe_t),
        "rpe_rot_deg": _json_float(rpe_r),
        "frames": int(len(gt)),
        "path_length_m": _json_float(trajectory_distances(gt)[-1]),
        "fps": _json_float(fps),
        "per_length": {
            str(length): {
                "t_err_pct": _json_float(v["t_err_pct"]),
                "r_err_deg_per_100m": _json_float(v["r_err_deg_per_100m"]),
                "segments": int(v["segments"]),
            }
            for length, v in kitti.per_length.items()
        },
    }
    if kitti.segments == 0:
        metrics["note"] = SHORT_PATH_NOTE
    return metrics


def _fmt(value: Any, digits: int = 4) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        return str(int(value))
    value = float(value)
    return f"{value:.{digits}f}" if math.isfinite(value) else "n/a"


def metrics_markdown(metrics: Mapping[str, Any], title: str) -> str:
    """A Markdown section: summary table, per-length table, and the note if there is one."""
    rows = [
        ("KITTI translational error (%)", _fmt(metrics.get("t_err_pct"))),
        ("KITTI rotational error (deg/100 m)", _fmt(metrics.get("r_err_deg_per_100m"))),
        ("KITTI segments", _fmt(metrics.get("segments"))),
        ("ATE RMSE (m)", _fmt(metrics.get("ate_rmse_m"))),
        ("RPE translation RMSE (m/frame)", _fmt(metrics.get("rpe_trans_m"))),
        ("RPE rotation RMSE (deg/frame)", _fmt(metrics.get("rpe_rot_deg"))),
        ("frames", _fmt(metrics.get("frames"))),
        ("ground-truth path length (m)", _fmt(metrics.get("path_length_m"), 1)),
        ("processing speed (frames/s)", _fmt(metrics.get("fps"), 1)),
    ]
    lines = [f"## {title}", "", "| metric | value |", "|---|---:|"]
    lines += [f"| {name} | {value} |" for name, value in rows]
    per_length = metrics.get("per_length") or {}
    if per_length and metrics.get("segments"):  # with no segment the note says why
        lines += ["", "| segment length (m) | segments | t_err (%) | r_err (deg/100 m) |", "|---:|---:|---:|---:|"]
        for length in sorted(per_length, key=lambda k: int(k)):
            v = per_length[length]
            lines.append(
                f"| {int(length)} | {_fmt(v.get('segments'))} | {_fmt(v.get('t_err_pct'))} "
                f"| {_fmt(v.get('r_err_deg_per_100m'))} |"
            )
    if metrics.get("note"):
        lines += ["", f"> Note: {metrics['note']}"]
    return "\n".join(lines) + "\n"


def _new_figure(width: float, height: float) -> Any:
    """A Figure bound to an Agg canvas: headless, independent of pyplot's global state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def plot_top_view(
    gt_poses: ArrayLike,
    est_poses: ArrayLike | None,
    path: str | Path,
    title: str,
    plane: tuple[str, str] = ("x", "z"),
    edges: Sequence[Sequence[int]] | None = None,
) -> None:
    """Bird's-eye PNG of ground truth and estimate, as the devkit's path plots; ``edges``
    (pairs of frame indices, the accepted loop closures) are drawn between estimated poses.

    The default plane ``("x", "z")`` is the ground plane of KITTI's camera frame (y points
    down); use ``("x", "y")`` for LiDAR-frame poses. The start is marked, axes have equal scale.
    """
    try:
        i, j = (_AXES[a] for a in plane)
    except KeyError:
        raise ValueError(f"plane must name two of x, y, z, got {plane!r}") from None
    gt = np.asarray(gt_poses, dtype=np.float64)
    fig = _new_figure(7.0, 7.0)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(gt[:, i, 3], gt[:, j, 3], color="#d62728", linewidth=1.2, label="Ground truth")
    if est_poses is not None:
        est = np.asarray(est_poses, dtype=np.float64)
        ax.plot(est[:, i, 3], est[:, j, 3], color="#1f77b4", linewidth=1.2, label="Estimate")
        for k, (a, b) in enumerate(edges or []):
            ax.plot([est[a, i, 3], est[b, i, 3]], [est[a, j, 3], est[b, j, 3]], color="#2ca02c", linewidth=0.8,
                    label="Loop closures" if k == 0 else None)
    ax.plot([gt[0, i, 3]], [gt[0, j, 3]], linestyle="none", marker="s", markersize=8,
            markerfacecolor="none", markeredgecolor="black", markeredgewidth=2, label="Sequence start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{plane[0]} [m]")
    ax.set_ylabel(f"{plane[1]} [m]")
    ax.set_title(title)
    ax.grid(True, linewidth=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(Path(path), format="png")


def plot_segment_errors(per_length: Mapping[Any, Mapping[str, Any]], path: str | Path) -> None:
    """PNG with t_err (%) and r_err (deg/100 m) against segment length, in two panels.

    Accepts ``KittiErrors.per_length`` (int keys) or the metrics dict's (str keys); lengths
    without segments are left out (the devkit additionally requires 3 segments a length).
    """
    points = sorted(
        (int(k), float(v["t_err_pct"]), float(v["r_err_deg_per_100m"]))
        for k, v in per_length.items()
        if v.get("segments") and _json_float(v.get("t_err_pct")) is not None
        and _json_float(v.get("r_err_deg_per_100m")) is not None
    )
    fig = _new_figure(10.0, 3.6)
    ax_t, ax_r = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    panels = ((ax_t, 1, "Translation Error [%]"), (ax_r, 2, "Rotation Error [deg/100 m]"))
    for ax, col, label in panels:
        if points:
            ax.plot([p[0] for p in points], [p[col] for p in points], color="#0000ff", marker="s",
                    markerfacecolor="none", linewidth=1.2)
        else:
            ax.text(0.5, 0.5, "no segment (path < 100 m)", ha="center", va="center", transform=ax.transAxes)
        ax.set_xlim(0, max(LENGTHS) + 50)
        top = max((p[col] for p in points), default=0.0)
        ax.set_ylim(0.0, top * 1.15 if top > 0.0 else 1.0)  # from 0 like the devkit, headroom on top
        ax.set_xlabel("Path Length [m]")
        ax.set_ylabel(label)
        ax.grid(True, linewidth=0.3)
    fig.tight_layout()
    fig.savefig(Path(path), format="png")


def notable_frames(speed: np.ndarray, yaw_rate: np.ndarray, alignment_error: np.ndarray | None) -> dict[str, int]:
    """The frames the paper's weight figure singles out: straight driving (the fastest frame
    among the 20 % with the smallest yaw rate), turning (the largest yaw rate) and, where the
    alignment errors are known, the worst-aligned pair (where a moving object or clutter would
    show; the drive's content is not known here, so it is named by what was measured)."""
    frames: dict[str, int] = {}
    if len(speed) < 3:
        return frames
    calm = np.abs(yaw_rate) <= np.quantile(np.abs(yaw_rate), 0.2)
    frames["straight driving"] = int(np.flatnonzero(calm)[np.argmax(speed[calm])])
    frames["turning"] = int(np.argmax(np.abs(yaw_rate)))
    if alignment_error is not None and np.isfinite(alignment_error).any():
        frames["largest alignment error"] = int(np.nanargmax(alignment_error))
    return frames


def gate_departures(frames: ArrayLike, share: ArrayLike, threshold: float = 0.5) -> list[tuple[int, int]]:
    """Frame spans ``(first, last)`` (inclusive) where ``share`` (the motion gate's share of ICP in
    one axis) stays under ``threshold``: where the fusion left ICP for DL-PE, in frame numbers."""
    f, below = np.asarray(frames), np.asarray(share, dtype=np.float64) < threshold
    edges = np.flatnonzero(np.diff(np.concatenate([[0], below.astype(np.int8), [0]])))
    return [(int(f[a]), int(f[b - 1])) for a, b in zip(edges[::2], edges[1::2])]


MOTION_AXES = (("forward (x)", 0, "#9467bd"), ("lateral (y)", 1, "#8c564b"), ("yaw", 5, "#e377c2"))


def plot_fusion_weights(frames: ArrayLike, weights: ArrayLike, speed: ArrayLike, yaw_rate: ArrayLike, path: str | Path,
                        title: str, marks: Mapping[str, int] | None = None, labels: tuple[str, str] = ("ICP-QE", "DL-PE")) -> None:
    """The fusion's per-branch weights over the drive, speed and yaw rate under them, with the
    notable frames marked (the paper's mask figure). Weights with 8 columns (INAF with a motion
    gate) get a second panel: ICP's share of the motion along the forward and lateral axes and in
    yaw, the rest being DL-PE's, with the spans where the forward share is under one half shaded."""
    f = np.asarray(frames)
    w = np.asarray(weights, dtype=np.float64)
    gated = w.shape[1] >= 8
    fig = _new_figure(10.0, 9.0 if gated else 7.0)
    rows = 4 if gated else 3
    axes = [fig.add_subplot(rows, 1, k + 1) for k in range(rows)]
    for column, (label, colour) in enumerate(zip(labels, ("#1f77b4", "#d62728"))):
        axes[0].plot(f, w[:, column], color=colour, linewidth=1.0, label=f"w {label} (mean over features)")
    axes[0].set_ylabel("weight")
    axes[0].legend(loc="best")
    axes[0].set_title(title)
    if gated:
        share = w[:, 2:8]
        for label, axis, colour in MOTION_AXES:
            axes[1].plot(f, share[:, axis], color=colour, linewidth=1.0, label=label)
        spans = gate_departures(f, share[:, 0])
        for first, last in spans:
            axes[1].axvspan(first, last, color="#9467bd", alpha=0.12, linewidth=0)
        longest = sorted(spans, key=lambda span: span[0] - span[1])[:4]  # the longest: flickers would crowd the title
        named = ", ".join(f"{a}-{b}" for a, b in sorted(longest)) + (f" and {len(spans) - 4} shorter" if len(spans) > 4 else "")
        axes[1].set_title(f"forward motion from DL-PE (ICP's share under 1/2) in frames {named}" if spans
                          else "ICP's share of the forward motion stays above 1/2", fontsize=9)
        axes[1].set_ylim(-0.02, 1.02)
        axes[1].set_ylabel("ICP's share\nof the motion")
        axes[1].legend(loc="best", fontsize=8)
    axes[-2].plot(f, np.asarray(speed), color="black", linewidth=1.0)
    axes[-2].set_ylabel("speed [m/s]")
    axes[-1].plot(f, np.asarray(yaw_rate), color="#2ca02c", linewidth=1.0)
    axes[-1].set_ylabel("yaw rate [deg/s]")
    axes[-1].set_xlabel("frame")
    for name, index in (marks or {}).items():
        for ax in axes:
            ax.axvline(f[index], color="grey", linestyle="--", linewidth=0.8)
        axes[0].annotate(name, (f[index], 1.0), rotation=90, fontsize=8, va="top", ha="right", xycoords=("data", "axes fraction"))
    for ax in axes:
        ax.grid(True, linewidth=0.3)
    fig.tight_layout()
    fig.savefig(Path(path), format="png")
