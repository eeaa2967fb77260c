"""Ground truth through the TF tree: ``TfTree`` on arrays (tf2's chains, static and interpolated
edges, ambiguities), then ROS 1 bags, ROS 2 bags and an MCAP written by the real writers from the
ten real KITTI scans with the ground truth of ``base_link`` (Odometry, or ``/tf`` odom ->
base_link) and the LiDAR's extrinsic on ``/tf_static``: the sources give the LiDAR's own poses,
and ``inaf-batch run`` the KITTI folder's metrics."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from scipy.spatial.transform import Rotation, Slerp

from inaf_batch.cli import main
from inaf_batch.errors import InputError
from inaf_batch.geometry.se3 import inverse, make_pose
from inaf_batch.io.drive import DriveScan
from inaf_batch.io.ros_logs import _RosbagsSink, _stream_ros, _Topics, _translation_quaternion, ros1_typestore, ros2_typestore
from inaf_batch.sources.base import FrameSelection
from inaf_batch.sources.detect import open_source
from inaf_batch.sources.ground_truth import ODOMETRY, TF_MESSAGE
from inaf_batch.sources.pointcloud2 import get_layout
from inaf_batch.sources.tf_tree import NotConnected, TfError, TfTree

from .test_ros_sources import PC2, SEQ, cloud_msg, ns, odometry_msg, real_drive, write_ros2_mcap

# The LiDAR on the robot: 0.5 m ahead of base_link, 1.5 m up, turned 90 deg in yaw.
BASE_VELODYNE = make_pose(Rotation.from_euler("z", 90, degrees=True).as_matrix(), [0.5, 0.0, 1.5])
FRAMES = 10
MS = 1_000_000


def pose(yaw_deg: float, t: tuple[float, float, float], roll_deg: float = 0.0) -> np.ndarray:
    return make_pose(Rotation.from_euler("zyx", [yaw_deg, 0.0, roll_deg], degrees=True).as_matrix(), t)


# --- TfTree on arrays ---------------------------------------------------------------------------


def test_chains_compose_static_and_interpolated_edges_up_and_down_the_tree():
    odom_base = np.stack([pose(0, (0, 0, 0)), pose(10, (1, 0.2, 0), 4), pose(30, (2.5, 0.9, 0.1), -2)])
    stamps = np.array([0, 100, 200]) * MS
    base_camera = pose(-90, (0.3, -0.1, 1.2))
    tree = TfTree()
    tree.add_dynamic("odom", "base_link", stamps, odom_base)
    tree.add_static("base_link", "velodyne", BASE_VELODYNE)
    tree.add_static("base_link", "camera", base_camera)
    assert tree.root("velodyne") == "odom" and tree.frames == ["base_link", "camera", "odom", "velodyne"]

    # Between samples: linear + SLERP of the /tf edge, then the static extrinsic (scipy as reference).
    at = np.array([0, 50, 130, 200]) * MS
    reference = np.tile(np.eye(4), (len(at), 1, 1))
    reference[:, :3, :3] = Slerp(stamps, Rotation.from_matrix(odom_base[:, :3, :3]))(at).as_matrix()
    reference[:, :3, 3] = np.stack([np.interp(at, stamps, odom_base[:, k, 3]) for k in range(3)], axis=1)
    got = tree.lookup("odom", "velodyne", at)
    assert np.abs(got - reference @ BASE_VELODYNE).max() < 1e-12

    # Up and down: between siblings (static only, any time) and inverted.
    assert np.abs(tree.lookup("camera", "velodyne", np.array([-10**18, 10**18])) - inverse(base_camera) @ BASE_VELODYNE).max() < 1e-12
    assert np.abs(tree.lookup("velodyne", "odom", at) - inverse(got)).max() < 1e-12
    assert np.abs(tree.lookup("camera", "odom", at) - inverse(base_camera) @ inverse(reference)).max() < 1e-12
    assert np.array_equal(tree.lookup("velodyne", "velodyne", at), np.tile(np.eye(4), (4, 1, 1)))

    # No extrapolation: only stamps inside the /tf samples.
    chain = tree.chain("odom", "velodyne")
    assert [(e.parent, e.child, e.static) for e in chain.up] == [("base_link", "velodyne", True), ("odom", "base_link", False)]
    assert chain.covers(np.array([-1, 0, 200 * MS, 200 * MS + 1])).tolist() == [False, True, True, False]
    with pytest.raises(TfError, match="outside the /tf samples"):
        chain.poses_at(np.array([201 * MS]))


def test_static_transforms_are_time_invariant_and_the_latest_wins():
    tree = TfTree()
    tree.add_static("base_link", "velodyne", pose(0, (9, 9, 9)))
    tree.add_static("base_link", "velodyne", BASE_VELODYNE)  # republished: replaces
    assert np.abs(tree.lookup("base_link", "velodyne", np.array([0, 10**18]))[1] - BASE_VELODYNE).max() < 1e-12


def test_ambiguous_or_unconnected_frames_are_errors_only_when_a_chain_needs_them():
    tree = TfTree()
    tree.add_static("base_link", "velodyne", BASE_VELODYNE)
    tree.add_dynamic("odom", "base_link", np.array([0]), pose(0, (0, 0, 0))[None])
    tree.add_dynamic("map", "base_link", np.array([0]), pose(0, (1, 0, 0))[None], topic="/other_tf")
    tree.add_static("imu_mount", "imu", np.eye(4))
    tree.add_static("a", "b", np.eye(4))
    tree.add_static("b", "a", np.eye(4))
    assert np.allclose(tree.lookup("base_link", "velodyne", np.array([5])), BASE_VELODYNE)  # never walks base_link's parent
    with pytest.raises(TfError, match=r"frame 'base_link' has 2 parent transforms in the TF tree \('map' on /other_tf, 'odom' on /tf\)"):
        tree.chain("odom", "velodyne")
    with pytest.raises(TfError, match="frame 'base_link' has 2 parent transforms"):  # one of them might lead to imu_mount
        tree.chain("imu", "velodyne")
    clean = TfTree()
    clean.add_static("base_link", "velodyne", BASE_VELODYNE)
    clean.add_static("imu_mount", "imu", np.eye(4))
    with pytest.raises(NotConnected, match=r"no TF chain connects 'imu' and 'velodyne' \(their roots: 'imu_mount', 'base_link'\)"):
        clean.chain("imu", "velodyne")
    with pytest.raises(TfError, match="loop"):
        tree.root("a")


# --- Logs of a robot: ground truth of base_link, the LiDAR on /tf_static ------------------------


class _RobotSink(_RosbagsSink):
    """The writers' rosbags sink, with the ground truth as a robot logs it: the pose of base_link
    (``odometry``: nav_msgs/Odometry on /odom, ``tf``: /tf odom -> base_link) instead of the
    LiDAR's, the LiDAR's extrinsic base_link -> velodyne once on /tf_static."""

    def __init__(self, writer, store, ros1: bool, gt: str) -> None:
        super().__init__(writer, store, ros1, _Topics("/velodyne_points", "/odom", "/tf", "velodyne", "odom"))
        self.gt = gt

    def _transform(self, seq: int, stamp: tuple[int, int], parent: str, child: str, T: np.ndarray) -> object:
        t = self.t
        (tx, ty, tz), (qx, qy, qz, qw) = _translation_quaternion(T)
        return t["geometry_msgs/msg/TransformStamped"](
            header=self._header(seq, stamp, parent), child_frame_id=child,
            transform=t["geometry_msgs/msg/Transform"](translation=t["geometry_msgs/msg/Vector3"](x=tx, y=ty, z=tz),
                                                       rotation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)))

    def extrinsic(self, stamp: tuple[int, int], ns: int, parent: str = "base_link") -> None:
        self._write("/tf_static", TF_MESSAGE, self.t[TF_MESSAGE](transforms=[self._transform(0, stamp, parent, "velodyne", BASE_VELODYNE)]), ns)

    def pose(self, seq: int, stamp: tuple[int, int], ns: int, pose: np.ndarray) -> None:
        base = pose @ inverse(BASE_VELODYNE)  # T_odom_base = T_odom_velodyne inv(T_base_velodyne)
        if self.gt == "tf":
            self._write("/tf", TF_MESSAGE, self.t[TF_MESSAGE](transforms=[self._transform(seq, stamp, "odom", "base_link", base)]), ns)
            return
        t = self.t
        (tx, ty, tz), (qx, qy, qz, qw) = _translation_quaternion(base)
        vector = t["geometry_msgs/msg/Vector3"]
        msg = t[ODOMETRY](
            header=self._header(seq, stamp, "odom"), child_frame_id="base_link",
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=tx, y=ty, z=tz),
                                                 orientation=t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)),
                covariance=np.zeros(36)),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](twist=t["geometry_msgs/msg/Twist"](linear=vector(x=0.0, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=0.0)),
                                                             covariance=np.zeros(36)))
        self._write("/odom", ODOMETRY, msg, ns)


def write_robot_log(scans: list[DriveScan], path: Path, ros: int, gt: str, extrinsic_parent: str | None = "base_link") -> Path:
    """A ROS 1 .bag or ROS 2 bag folder (sqlite3) of the scans (xyzi, as KITTI's .bin: no per-point
    time), the ground truth of base_link and (unless None) the extrinsic from ``extrinsic_parent``."""
    if ros == 1:
        from rosbags.rosbag1 import Writer

        writer, store = Writer(path), ros1_typestore()
    else:
        from rosbags.rosbag2 import Writer

        writer, store = Writer(path, version=8), ros2_typestore()
    with writer:
        sink = _RobotSink(writer, store, ros == 1, gt)
        if extrinsic_parent is not None:
            sec, nsec = divmod(ns(scans[0].stamp), 1_000_000_000)
            sink.extrinsic((sec, nsec), ns(scans[0].stamp), extrinsic_parent)
        _stream_ros(scans, sink, get_layout("xyzi"))
    return path


def tf_dict(stamp_ns: int, parent: str, child: str, T: np.ndarray) -> dict:
    (tx, ty, tz), (qx, qy, qz, qw) = _translation_quaternion(T)
    return {"header": {"stamp": {"sec": stamp_ns // 1_000_000_000, "nanosec": stamp_ns % 1_000_000_000}, "frame_id": parent},
            "child_frame_id": child, "transform": {"translation": {"x": tx, "y": ty, "z": tz}, "rotation": {"x": qx, "y": qy, "z": qz, "w": qw}}}


@pytest.fixture(scope="module")
def drive10():
    return real_drive(FRAMES)


@pytest.fixture(scope="module")
def lidar_poses(drive10):
    """The KITTI LiDAR poses the composed ground truth must equal (T_world_velodyne)."""
    return np.stack([s.pose for s in drive10])


@pytest.fixture(scope="module")
def logs(tmp_path_factory, drive10):
    folder = tmp_path_factory.mktemp("robot_logs")
    made = {(ros, gt): write_robot_log(drive10, folder / (f"{gt}.bag" if ros == 1 else f"{gt}_bag2"), ros, gt)
            for ros in (1, 2) for gt in ("odometry", "tf")}
    # The same /tf layout as a bare MCAP (mcap_ros2's writer), the extrinsic stamped 0 (time-invariant all the same).
    messages = [("/tf_static", TF_MESSAGE, {"transforms": [tf_dict(0, "base_link", "velodyne", BASE_VELODYNE)]}, ns(drive10[0].stamp))]
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    for scan in drive10:
        log = ns(scan.stamp)
        messages.append(("/points", PC2, cloud_msg(scan.stamp, "/velodyne", xyzi, 16, len(scan.points), 1, 0, scan.points.tobytes()), log))
        messages.append(("/tf", TF_MESSAGE, {"transforms": [tf_dict(log, "/odom", "base_link", scan.pose @ inverse(BASE_VELODYNE))]}, log))
    made["mcap", "tf"] = folder / "tf.mcap"
    write_ros2_mcap(made["mcap", "tf"], messages)
    return made


@pytest.mark.parametrize("key", [(1, "odometry"), (1, "tf"), (2, "odometry"), (2, "tf"), ("mcap", "tf")], ids=lambda k: f"{k[0]}-{k[1]}" if isinstance(k, tuple) else str(k))
def test_the_ground_truth_is_the_lidar_pose_through_the_extrinsic(logs, key, lidar_poses):
    ros, gt = key
    source = open_source(logs[key])
    source.validate()
    assert source.frame_id == "velodyne" and source.gt_frame == "odom" and np.array_equal(source.sensor_to_gt, np.eye(4))
    assert source.gt_topic == ("/odom" if gt == "odometry" else "/tf")  # guessed
    assert np.abs(source.gt_poses - lidar_poses).max() < 1e-6
    base = lidar_poses @ inverse(BASE_VELODYNE)
    assert np.abs(source.gt_poses[:, :3, 3] - base[:, :3, 3]).max() > 0.5  # what ignoring the extrinsic gave
    named = open_source(logs[key], gt_topic="/tf" if gt == "tf" else "odom")
    assert np.array_equal(named.gt_poses, source.gt_poses)


def run_cli(*args: object) -> tuple[int, str, str]:
    result = CliRunner().invoke(main, [str(a) for a in args], env={"INAF_DEBUG": None})
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def kitti_metrics(tmp_path_factory):
    """`inaf-batch run --pipeline icp` on the KITTI folder of the same ten real scans."""
    tmp = tmp_path_factory.mktemp("kitti_run")
    code, _, err = run_cli("run", "--input", SEQ, "--pipeline", "icp", "--out", tmp / "out", "--cache-dir", tmp / "cache")
    assert code == 0, err
    return json.loads((tmp / "out" / "metrics.json").read_text())


@pytest.mark.parametrize("key", [(1, "odometry"), (2, "tf")], ids=["ros1-odometry", "ros2-tf"])
def test_run_on_the_bag_gives_the_kitti_folder_metrics(tmp_path, logs, key, kitti_metrics):
    code, out, err = run_cli("run", "--input", logs[key], "--pipeline", "icp", "--out", tmp_path / "out", "--cache-dir", tmp_path / "cache")
    assert code == 0, err
    assert f"ground truth: {'/odom' if key[1] == 'odometry' else '/tf'}" in out
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["frames"] == kitti_metrics["frames"] == FRAMES
    assert metrics["rpe_trans_m"] == pytest.approx(kitti_metrics["rpe_trans_m"], abs=1e-3)
    assert metrics["ate_rmse_m"] == pytest.approx(kitti_metrics["ate_rmse_m"], abs=1e-3)
    assert metrics["rpe_rot_deg"] == pytest.approx(kitti_metrics["rpe_rot_deg"], abs=1e-3)


@pytest.mark.parametrize("ros", [1, 2])
def test_an_unconnected_frame_is_a_one_line_error_naming_both_frames(tmp_path, drive10, ros):
    scans = drive10[:3]
    path = write_robot_log(scans, tmp_path / ("drive.bag" if ros == 1 else "drive_bag2"), ros, "odometry", extrinsic_parent="imu_link")
    with pytest.raises(InputError) as err:
        open_source(path).validate()
    message = str(err.value)
    assert message.startswith(f"{path}: ground truth /odom is the pose of 'base_link' (in 'odom'), the clouds are in 'velodyne', "
                              "and no TF chain connects 'base_link' to 'velodyne' (frames on /tf_static: imu_link, velodyne)")
    code, out, stderr = run_cli("run", "--input", path, "--pipeline", "icp", "--out", tmp_path / "out", "--cache-dir", tmp_path / "cache")
    assert code == 2 and stderr.strip().count("\n") == 0 and str(path) in stderr and "'base_link'" in stderr and "'velodyne'" in stderr
    assert not (tmp_path / "out" / "metrics.json").exists()

    code, out, stderr = run_cli("run", "--input", path, "--gt-topic", "none", "--pipeline", "icp", "--out", tmp_path / "out", "--cache-dir", tmp_path / "cache")
    assert code == 0, stderr
    assert "ground truth: none" in out and (tmp_path / "out" / "trajectory_tum.txt").is_file()
    assert not (tmp_path / "out" / "metrics.json").exists()


def test_tf_without_the_extrinsic_is_an_error_not_a_run_without_metrics(tmp_path, drive10):
    path = write_robot_log(drive10[:3], tmp_path / "drive_bag2", 2, "tf", extrinsic_parent=None)
    with pytest.raises(InputError, match=rf"^{path}: /tf does not move the clouds' frame 'velodyne' \('velodyne' is not a child frame there; "
                                         r"frames on /tf: base_link, odom\); name the ground truth with --gt-topic, or run with --gt-topic none$"):
        open_source(path).validate()
    with pytest.raises(InputError, match=rf"^{path}: ground-truth topic /tf has no transform to the clouds' frame 'velodyne'"):
        open_source(path, gt_topic="/tf").validate()
    assert open_source(path, gt_topic="none").gt_poses is None


def test_odometry_whose_child_is_the_cloud_frame_or_empty_needs_no_tree(tmp_path, drive10):
    """Today's logs: the Odometry of the LiDAR itself (or with no child frame) is its pose."""
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    scans = drive10[:3]
    for child in ("velodyne", ""):
        path = tmp_path / f"odom_{child or 'empty'}.mcap"
        write_ros2_mcap(path, [m for s in scans for m in (
            ("/points", PC2, cloud_msg(s.stamp, "velodyne", xyzi, 16, len(s.points), 1, 0, s.points.tobytes()), ns(s.stamp)),
            ("/odom", ODOMETRY, odometry_msg(s.stamp, s.pose, child=child), ns(s.stamp)))])
        source = open_source(path)
        assert source.gt_frame == "odom" and np.abs(source.gt_poses - np.stack([s.pose for s in scans])).max() < 1e-6


def test_a_time_stamped_extrinsic_bounds_the_ground_truth_span(tmp_path, drive10):
    """Odometry of base_link over all scans, the extrinsic on /tf over scans 1-2 only: the span is
    the overlap, and the error names both."""
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    scans = drive10[:4]
    messages = []
    for k, s in enumerate(scans):
        messages.append(("/points", PC2, cloud_msg(s.stamp, "velodyne", xyzi, 16, len(s.points), 1, 0, s.points.tobytes()), ns(s.stamp)))
        messages.append(("/odom", ODOMETRY, odometry_msg(s.stamp, s.pose @ inverse(BASE_VELODYNE), child="base_link"), ns(s.stamp)))
        if k in (1, 2):
            messages.append(("/tf", TF_MESSAGE, {"transforms": [tf_dict(ns(s.stamp), "base_link", "velodyne", BASE_VELODYNE)]}, ns(s.stamp)))
    path = tmp_path / "tf_extrinsic.mcap"
    write_ros2_mcap(path, messages)
    span = f"{scans[1].stamp:.6f}..{scans[2].stamp:.6f}"
    with pytest.raises(InputError, match=rf"^{path}: ground truth /odom with /tf \('base_link' -> 'velodyne'\) spans {span} s but 2 selected "
                                         r"scans lie outside it \(frames 0, 3\); frames 1:3 lie inside it \(--frames 1:3\)$"):
        open_source(path).validate()
    inside = open_source(path, frames=FrameSelection(1, 3))
    assert np.abs(inside.gt_poses - np.stack([s.pose for s in scans[1:3]])).max() < 1e-6
