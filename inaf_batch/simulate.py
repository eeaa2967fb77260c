"""`inaf-batch simulate` and `inaf-batch demo` from Python: a simulated drive written in one of the
formats users feed the product."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from inaf_batch.errors import InputError
from inaf_batch.sim.layout import SCENE_KINDS, SEMANTIC_KITTI, SceneConfig
from inaf_batch.sim.sensor import Hdl64Config
from inaf_batch.sim.trajectory import KITTI_TR, PRESETS
from inaf_batch.sources.base import FrameSelection

FORMATS = ("kitti", "mcap", "bag1", "bag2")
# ROS logs carry absolute stamps and readers take a zero stamp for "unset": simulated ROS drives
# start at this epoch (2020-09-13) instead of at 0 s, as KITTI's times.txt does.
ROS_EPOCH_S = 1_600_000_000.0


@dataclass(frozen=True)
class SimulationResult:
    path: Path  # the KITTI root, the .mcap or .bag file, or the ROS 2 bag folder
    input_path: Path  # what to hand `inaf-batch run --input`
    sequence: str | None  # what to hand `--sequence` (KITTI only)
    frames: int
    seconds: float


def check_trajectory(spec: str) -> None:
    if spec.startswith("kitti:"):
        number = spec.split(":", 1)[1]
        if number not in {f"{i:02d}" for i in range(11)}:
            raise InputError("--trajectory", f"'{spec}': the shipped KITTI trajectories are kitti:00 to kitti:10")
    elif spec not in PRESETS:
        raise InputError("--trajectory", f"'{spec}' is neither kitti:NN nor a preset ({', '.join(PRESETS)})")


def drive_name(spec: str) -> str:
    return spec.replace(":", "-")


def simulate(
    trajectory: str,
    out: Path | str,
    *,
    frames: str | None = None,
    fmt: str = "kitti",
    seed: int = 0,
    scene: str | None = None,
    sequence: str | None = None,
    overwrite: bool = False,
    progress: Callable[[Iterable[Any], int, str], Iterator[Any]] | None = None,
    sensor: Hdl64Config | None = None,
    labels: bool = False,
) -> SimulationResult:
    """Simulate `trajectory` (kitti:NN or a preset) and write it to `out` in `fmt`.

    KITTI: `out` is a KITTI root; the sequence is NN for kitti:NN (or `sequence`), so several
    calls into one root add sequences. MCAP / bag1 / bag2: the file (or bag folder) goes into `out`
    and is named after the trajectory. ``sensor`` replaces the HDL-64E's defaults (fewer columns
    make a faster drive). ``labels``: KITTI only, each point's class as SemanticKITTI labels it
    (``labels/*.label``; moving vehicles 252, parked cars 10)."""
    check_trajectory(trajectory)
    if fmt not in FORMATS:
        raise InputError("--format", f"'{fmt}' is not one of {', '.join(FORMATS)}")
    if labels and fmt != "kitti":
        raise InputError("--labels", f"only the kitti format has a place for labels, not {fmt}")
    try:
        selection = FrameSelection.parse(frames)
    except ValueError as exc:
        raise InputError("--frames", str(exc)) from None
    scene_kind = scene or _default_scene(trajectory)
    if scene_kind not in SCENE_KINDS:
        raise InputError("--scene", f"'{scene_kind}' is not one of {', '.join(SCENE_KINDS)}")
    # only now the simulator (Open3D) and the writers: a bad argument is refused at once
    from inaf_batch.io.kitti_drive import write_kitti
    from inaf_batch.io.ros_logs import write_bag1, write_bag2, write_mcap
    from inaf_batch.sim.drive import DriveConfig, SimulatedDrive

    config = DriveConfig(
        trajectory=trajectory,
        frames=(selection.start or 0, selection.stop),
        seed=seed,
        scene=SceneConfig(kind=scene_kind, seed=seed),
        sensor=sensor or Hdl64Config(),
    )
    started = time.perf_counter()
    drive = SimulatedDrive(config)
    # KITTI's scans are motion-compensated and carry no point times; the ROS formats carry the raw
    # sweep and its per-point times, as a driver publishes them
    scans = map(drive.motion_compensated, drive.scans()) if fmt == "kitti" else drive.scans()
    if progress is not None:
        scans = progress(scans, len(drive), "simulate")
    out = Path(out)
    name = drive_name(trajectory)
    if fmt == "kitti":
        seq = sequence or (trajectory.split(":", 1)[1] if trajectory.startswith("kitti:") else "00")
        semantic = (lambda scan: SEMANTIC_KITTI[scan.label]) if labels else None
        _write(write_kitti, scans, out, seq, KITTI_TR, overwrite=overwrite, labels=semantic)
        return SimulationResult(out, out, seq, len(drive), time.perf_counter() - started)
    scans = (dataclasses.replace(scan, stamp=scan.stamp + ROS_EPOCH_S) for scan in scans)
    path = log_path(out, fmt, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    writer = {"mcap": write_mcap, "bag1": write_bag1, "bag2": write_bag2}[fmt]
    _write(writer, scans, path, overwrite=overwrite)
    return SimulationResult(path, path, None, len(drive), time.perf_counter() - started)


LOG_SUFFIXES = {"mcap": ".mcap", "bag1": ".bag"}


def log_path(out: Path, fmt: str, name: str) -> Path:
    """`--out drive.mcap` is the file itself; any other `--out` is the folder the drive's file
    (or ROS 2 bag folder) goes into, named after the trajectory."""
    suffix = LOG_SUFFIXES.get(fmt)
    if suffix is not None and out.suffix == suffix:
        return out
    return out / (name + (suffix or ""))


def _write(writer: Callable[..., Any], scans: Iterable[Any], path: Path, *args: Any, overwrite: bool, **options: Any) -> None:
    try:
        writer(scans, path, *args, overwrite=overwrite, **options)
    except FileExistsError as exc:
        raise InputError(exc.filename or path, "exists already (--overwrite replaces it)") from None


def _default_scene(trajectory: str) -> str:
    """The scene that fits the drive: the tunnel for the corridor preset, the open highway for
    KITTI 01, streets otherwise."""
    return {"corridor": "corridor", "kitti:01": "highway"}.get(trajectory, "urban")
