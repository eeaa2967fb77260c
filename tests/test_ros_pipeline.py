"""`inaf-batch run --input drive.mcap` (and bags) end to end: logs written by the real writers from
the real KITTI scans give the same trajectory as the KITTI-folder run of the same scans, and metrics
from the ground-truth topic."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inaf_batch
from inaf_batch.io.ros_logs import write_bag1, write_mcap
from inaf_batch.sources.kitti import read_calib

from .test_ros_sources import EPOCH, FRAMES, PC2, SEQ, cloud_msg, drive, organised_float64, write_ros2_mcap  # noqa: F401

POSE = "geometry_msgs/msg/PoseStamped"


def _pose_msg(stamp: float, pose: np.ndarray) -> dict:
    from inaf_batch.geometry.dual_quaternion import quaternion_from_matrix

    sec, nsec = int(stamp), int(round((stamp - int(stamp)) * 1e9))
    w, x, y, z = quaternion_from_matrix(pose[:3, :3])
    return {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "map"},
            "pose": {"position": dict(zip("xyz", map(float, pose[:3, 3]))), "orientation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}}}


def _organised_mcap(path, scans) -> None:
    rng = np.random.default_rng(3)
    messages = []
    for scan in scans:
        fields, step, width, height, row_step, data = organised_float64(scan.points.astype(np.float64), rng)
        ns = int(round(scan.stamp * 1e9))
        messages.append(("/points", PC2, cloud_msg(scan.stamp, "velodyne", fields, step, width, height, row_step, data), ns))
        messages.append(("/gt", POSE, _pose_msg(scan.stamp, scan.pose), ns))
    write_ros2_mcap(path, messages)


def _lidar_motion_from_kitti_run(out, tr: np.ndarray) -> np.ndarray:
    poses = np.loadtxt(out / "trajectory_tum.txt")
    return _tum_to_poses(poses, lambda p: np.linalg.inv(tr) @ np.linalg.inv(p[0]) @ p @ tr)


def _lidar_motion_from_ros_run(out) -> np.ndarray:
    poses = np.loadtxt(out / "trajectory_tum.txt")
    return _tum_to_poses(poses, lambda p: np.linalg.inv(p[0]) @ p)


def _tum_to_poses(rows: np.ndarray, to_lidar) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    poses[:, :3, 3] = rows[:, 1:4]
    return to_lidar(poses)


@pytest.fixture(scope="module")
def kitti_run(tmp_path_factory):
    """The reference: the KITTI-folder run of the same four real scans."""
    tmp = tmp_path_factory.mktemp("kitti_run")
    result = inaf_batch.run(SEQ, pipeline="icp", frames=f"0:{FRAMES}", out=tmp / "out", cache_dir=tmp / "cache")
    return result, _lidar_motion_from_kitti_run(tmp / "out", read_calib(SEQ / "calib.txt"))


@pytest.mark.parametrize("layout", ["xyzi_mcap", "velodyne_mcap", "organised_float64_mcap", "ros1_bag"])
def test_ros_logs_match_the_kitti_folder_run(tmp_path, drive, kitti_run, layout):
    if layout == "xyzi_mcap":
        path = tmp_path / "drive.mcap"
        write_mcap(drive, path, layout="xyzi")
    elif layout == "velodyne_mcap":
        path = tmp_path / "drive.mcap"
        write_mcap(drive, path, layout="velodyne")
    elif layout == "organised_float64_mcap":
        path = tmp_path / "drive.mcap"
        _organised_mcap(path, drive)
    else:
        path = tmp_path / "drive.bag"
        write_bag1(drive, path, layout="velodyne_packed")
    result = inaf_batch.run(path, pipeline="icp", out=tmp_path / "out", cache_dir=tmp_path / "cache", overrides=["ingest.deskew=false"])
    reference, reference_motion = kitti_run
    motion = _lidar_motion_from_ros_run(tmp_path / "out")
    assert np.abs(motion[:, :3, 3] - reference_motion[:, :3, 3]).max() < 0.01
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["frames"] == FRAMES
    assert metrics["ate_rmse_m"] == pytest.approx(reference.metrics["ate_rmse_m"], abs=0.01)
    assert result.manifest["gt_topic"] in ("/ground_truth/pose", "/gt")
    if layout == "organised_float64_mcap":  # the empty cells of the organised cloud are counted
        assert result.manifest["dropped_nonfinite"] > 0
