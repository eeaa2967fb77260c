"""The files a run leaves in --out, made from the cached entries (so a fully cached run still
writes them): trajectories in the ground truth's frame, the run manifest, metrics and plots.
Each file is written to a temporary name and renamed, so a reader never sees half a file; the
temporary files of a run killed meanwhile are removed by the next export into that folder. A
file that cannot be written (read-only folder, full disk) is an InputError naming it."""

from __future__ import annotations

import contextlib
import json
import platform
import re
import shutil
from collections.abc import Callable
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from inaf_batch.engine.cache import CacheEntry, pid_alive
from inaf_batch.engine.dag import StageRecord, release_free_memory
from inaf_batch.errors import InputError
from inaf_batch.evaluation.report import metrics_markdown, plot_segment_errors, plot_top_view
from inaf_batch.io.atomic import atomic_path
from inaf_batch.io.trajectories import write_kitti, write_tum
from inaf_batch.geometry.frames import sensor_to_reference
from inaf_batch.io.ros_logs import write_result_mcap
from inaf_batch.engine.readers import ground_truth
from inaf_batch.engine.tables import fixed_column, fixed_values, poses_column

TRAJECTORY_STAGES = ("odometry", "backend")  # the last of these in the run gives the exported trajectory
_PACKAGES = ("inaf-batch", "numpy", "pyarrow", "open3d", "scipy", "gtsam", "torch", "click")


def versions() -> dict[str, str]:
    found = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return found


_OUTPUT_STEMS = ("trajectory_kitti", "trajectory_tum", "trajectory", "result", "manifest", "metrics", "segment_errors",
                 "fusion_weights", "map")
# What atomic_path names its temporary files (.STEM.tmp-PID.SUFFIX), and the folder a writer stages
# beside such a name (..STEM.tmp-PID.SUFFIX.XXXXXXXX.partial); nothing else in --out is touched.
_TMP_NAME = re.compile(rf"^\.\.?(?:{'|'.join(_OUTPUT_STEMS)})\.tmp-(\d+)(?:\.\w+)?(?:\.[^.]+\.partial)?$")


def _atomic(path: Path, write: Callable[[Path], None]) -> None:
    try:
        with atomic_path(path) as tmp:
            write(tmp)
    except OSError as exc:
        raise InputError(path, f"cannot be written ({exc.strerror or exc})") from None


def _prepare(out: Path) -> None:
    """--out made, and the temporary files of runs killed while exporting there removed."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(out, f"cannot be made ({exc.strerror or exc})") from None
    with contextlib.suppress(OSError):  # an --out that cannot be cleaned fails on its first write, with a clear message
        for path in out.iterdir():
            found = _TMP_NAME.match(path.name)
            if found and not pid_alive(int(found.group(1))):
                if path.is_dir() and not path.is_symlink():
                    shutil.rmtree(path, ignore_errors=True)
                else:
                    path.unlink()


def _write_text(path: Path, text: str) -> None:
    _atomic(path, lambda tmp: tmp.write_text(text))


def throughput(records: list[StageRecord], frames: int) -> float | None:
    """Frames per second of computing the whole pipeline once (cached stages count what they took
    when they were computed), so the figure does not depend on what the cache held. Stages that
    ran side by side count each its own compute time: the figure is a floor of the real speed."""
    seconds = sum(r.compute_seconds for r in records)
    return round(frames / seconds, 3) if seconds > 0 else None


def wall_throughput(frames: int, wall_seconds: float | None) -> float | None:
    """Frames per second of this run's stages by the clock (cached stages make it faster)."""
    return round(frames / wall_seconds, 3) if wall_seconds else None


def export_run(
    out: Path,
    records: list[StageRecord],
    entries: dict[str, CacheEntry],
    context: dict[str, Any],
) -> dict[str, Any]:
    """Write every output the computed stages allow; return the run manifest."""
    _prepare(out)
    manifest: dict[str, Any] = {
        **context,
        "stages": [
            {"name": r.name, "key": r.key, "cached": r.cached, "seconds": r.seconds, "rows": r.rows,
             "compute_seconds": r.compute_seconds, "wait_seconds": r.wait_seconds, "peak_rss_mib": r.peak_rss_mib}
            for r in records
        ],
        "versions": versions(),
    }
    scans = entries.get("ingest")
    if scans is not None:
        manifest["dropped_nonfinite"] = scans.meta.get("dropped_nonfinite", 0)
        manifest["points"] = scans.meta.get("points")
    trajectory_stage = next((name for name in reversed(TRAJECTORY_STAGES) if name in entries), None)
    if scans is not None and trajectory_stage is not None:
        manifest["trajectory_frame"] = scans.meta.get("gt_frame") or "sensor"
        odometry = entries.get("odometry") if trajectory_stage != "odometry" else None
        _export_trajectory(out, scans, entries[trajectory_stage], odometry, entries.get("map"))
        release_free_memory()  # else the map's Open3D import lands on top of the trajectory's high-water mark
        manifest["outputs"] = ["trajectory_kitti.txt", "trajectory_tum.txt", "trajectory.parquet", "result.mcap"]
    metrics_entry = entries.get("metrics")
    if metrics_entry is not None and metrics_entry.meta.get("metrics") is not None:
        metrics = dict(metrics_entry.meta["metrics"])
        metrics["fps"] = throughput(records, metrics["frames"])
        metrics["wall_fps"] = wall_throughput(metrics["frames"], context.get("stages_wall_s"))
        metrics["cached_stages"] = sum(r.cached for r in records)
        edges = entries["backend"].meta.get("loop_edges") if "backend" in entries else None
        _export_metrics(out, metrics, scans, entries[trajectory_stage], context.get("title", "run"), edges)
        release_free_memory()
        manifest.setdefault("outputs", []).extend(["metrics.json", "metrics.md", "trajectory.png"])
        manifest["metrics"] = {k: metrics[k] for k in ("t_err_pct", "r_err_deg_per_100m", "ate_rmse_m", "fps", "wall_fps")}
    if "map" in entries:
        manifest.setdefault("outputs", []).extend(_export_map(out, entries["map"]))
        manifest["map_frame"] = "sensor frame of the first scan"
    fusion = entries.get("fusion")
    if fusion is not None and trajectory_stage is not None:
        departures = _export_fusion_weights(out, fusion, entries[trajectory_stage], entries.get("alignment"), context.get("title", "run"))
        if departures is not None:
            manifest.setdefault("outputs", []).append("fusion_weights.png")
        if departures:
            manifest["gate_left_icp_forward"] = departures
    _write_text(out / "manifest.json", json.dumps(manifest, indent=2) + "\n")
    return manifest


def _export_fusion_weights(out: Path, fusion: CacheEntry, trajectory: CacheEntry, alignment: CacheEntry | None,
                           title: str) -> list[list[int]] | None:
    """fusion_weights.png when the fusion keeps per-branch weights (attention, INAF); None when it
    keeps none, else the frame spans where INAF's motion gate gave DL-PE most of the forward
    motion (empty without a motion gate)."""
    from inaf_batch.evaluation.report import gate_departures, notable_frames, plot_fusion_weights
    from inaf_batch.geometry.se3 import so3_log

    table = fusion.read_table(columns=["frame", "weights"])
    rows = table.column("weights").to_pylist()
    if all(r is None for r in rows[1:]) or len(rows) < 3:
        return None
    motion = trajectory.read_table(columns=["stamp", "relative"])
    relative = poses_column(motion, "relative")[1:]
    dt = np.maximum(np.diff(motion.column("stamp").to_numpy()), 1e-6)
    speed = np.linalg.norm(relative[:, :3, 3], axis=1) / dt
    yaw_rate = np.degrees(np.array([so3_log(r)[2] for r in relative[:, :3, :3]])) / dt
    weights = np.array(rows[1:], dtype=np.float64)
    error = None
    if alignment is not None:
        error = fixed_values(alignment.read_table(columns=["errors"]), "errors", 3)[1:, 1]  # point-to-plane
    frames = table.column("frame").to_numpy()[1:]
    departures = gate_departures(frames, weights[:, 2]) if weights.shape[1] >= 8 else []
    _atomic(out / "fusion_weights.png", lambda tmp: plot_fusion_weights(frames, weights, speed, yaw_rate, tmp, f"{title}: fusion weights",
                                                                       notable_frames(speed, yaw_rate, error)))
    return [list(span) for span in departures]


def _estimate(scans: CacheEntry, trajectory: CacheEntry) -> tuple[pa.Table, np.ndarray, np.ndarray | None]:
    table = trajectory.read_table(columns=["frame", "stamp", "pose"])
    truth = ground_truth(scans)
    gt = None if truth is None else truth[1]
    poses = sensor_to_reference(poses_column(table, "pose"), scans.meta["sensor_to_gt"], None if gt is None else gt[0])
    return table, poses, gt


def _export_trajectory(out: Path, scans: CacheEntry, trajectory: CacheEntry, odometry: CacheEntry | None = None,
                       cloud: CacheEntry | None = None) -> None:
    table, poses, _ = _estimate(scans, trajectory)
    stamps = table.column("stamp").to_numpy()
    _atomic(out / "trajectory_kitti.txt", lambda tmp: write_kitti(tmp, poses))
    _atomic(out / "trajectory_tum.txt", lambda tmp: write_tum(tmp, poses, stamps))
    frame = scans.meta.get("gt_frame") or "sensor"
    exported = pa.table(
        {"frame": table.column("frame"), "stamp": table.column("stamp"), "pose": fixed_column(poses, 16)},
        metadata={b"frame": frame.encode(), b"layout": b"pose: row-major 4x4"},
    )
    _atomic(out / "trajectory.parquet", lambda tmp: pq.write_table(exported, tmp, compression="zstd"))
    before = None if odometry is None else _estimate(scans, odometry)[1]
    points = None
    if cloud is not None:  # map points from the first scan's sensor frame into the trajectory's
        points = _map_in(cloud, poses[0] @ np.asarray(scans.meta["sensor_to_gt"], dtype=np.float64).reshape(4, 4))
    _atomic(out / "result.mcap", lambda tmp: write_result_mcap(stamps, poses, tmp, frame_id=f"inaf_{frame}", odometry_poses=before,
                                                               map_points=points))  # its own staging lies beside tmp: removed if killed


def _map_in(cloud: CacheEntry, to_reference: np.ndarray) -> np.ndarray:
    """(M, 4) float32 x, y, z, intensity of the map moved by ``to_reference``, in float64 and then
    cast as the mcap writer casts: only these are held while it makes its own copies of the cloud,
    and each float64 temporary is freed once used."""
    table = cloud.read_table()
    xyz = np.column_stack([table.column(c).to_numpy() for c in ("x", "y", "z")]).astype(np.float64)
    moved = xyz @ to_reference[:3, :3].T
    del xyz
    moved += to_reference[:3, 3]
    points = np.empty((len(moved), 4), dtype=np.float32)
    points[:, :3] = moved  # float64 -> float32 as np.asarray(..., dtype=np.float32) casts
    points[:, 3] = table.column("intensity").to_numpy()
    return points


def _export_map(out: Path, cloud: CacheEntry) -> list[str]:
    """map.ply and map.pcd (with intensity) from the map stage's table, straight from its columns."""
    from inaf_batch.io.clouds import FIELDS, write_pcd, write_ply

    table = cloud.read_table(columns=list(FIELDS))
    columns = [table.column(name).to_numpy() for name in FIELDS]  # float32 without nulls: views of the table
    written = []
    for name, write in (("map.ply", write_ply), ("map.pcd", write_pcd)):
        _atomic(out / name, lambda tmp: write(tmp, columns))  # noqa: B023 (called at once)
        written.append(name)
    return written


def _export_metrics(out: Path, metrics: dict[str, Any], scans: CacheEntry, trajectory: CacheEntry, title: str,
                    loop_edges: list | None = None) -> None:
    _, poses, gt = _estimate(scans, trajectory)
    _write_text(out / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    _write_text(out / "metrics.md", metrics_markdown(metrics, title))
    # KITTI's camera frame has y down and z forward; every other ground truth here is z up
    plane = ("x", "z") if scans.meta.get("gt_frame") == "camera" else ("x", "y")
    _atomic(out / "trajectory.png", lambda tmp: plot_top_view(gt, poses, tmp, title, plane=plane, edges=loop_edges))
    if metrics.get("segments"):
        _atomic(out / "segment_errors.png", lambda tmp: plot_segment_errors(metrics["per_length"], tmp))
