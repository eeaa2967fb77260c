"""The ROS sources (bare MCAP, ROS 1 bags, ROS 2 bag folders) and ``open_source``, on REAL KITTI
00 scans written by the real writers (``inaf_batch.io``) and, for layouts the writers
do not produce, by ``mcap_ros2``'s and ``mcap``'s own writers; every bad input a user brings
must become an InputError naming the file."""

from __future__ import annotations

import os
import types
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from inaf_batch.errors import InputError
from inaf_batch.geometry.dual_quaternion import quaternion_from_matrix
from inaf_batch.geometry.se3 import kitti_lines_to_poses, orthonormalize
from inaf_batch.io.drive import DriveScan
from inaf_batch.io.ros_logs import ros1_typestore, ros2_msgdef, ros2_typestore, write_bag1, write_bag2, write_mcap
from inaf_batch.sources import rosbag
from inaf_batch.sources.base import FrameSelection
from inaf_batch.sources.detect import open_source
from inaf_batch.sources.kitti import KittiSource, estimate_sweep_channels, read_calib
from inaf_batch.sources.rosbag import Bag1Source, Bag2Source, McapSource

from .conftest import REAL_KITTI

SEQ = REAL_KITTI / "sequences" / "00"
FRAMES = 4
PC2 = "sensor_msgs/msg/PointCloud2"
EPOCH = 1_317_384_506  # stamps made absolute (s), as a recorder writes them


def real_drive(frames: int) -> list[DriveScan]:
    """The first ``frames`` real scans: points, stamps (absolute), per-point time, ring, LiDAR-frame
    ground truth (KITTI's camera poses through calib's Tr)."""
    tr = read_calib(SEQ / "calib.txt")
    lines = (REAL_KITTI / "poses" / "00.txt").read_text().splitlines()[:frames]
    camera = kitti_lines_to_poses(np.array([[float(v) for v in line.split()] for line in lines]))
    lidar = np.linalg.inv(tr) @ camera @ tr
    times = [float(t) for t in (SEQ / "times.txt").read_text().split()[:frames]]
    scans = []
    for i in range(frames):
        points = np.fromfile(SEQ / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)
        pose = lidar[i].copy()
        pose[:3, :3] = orthonormalize(pose[:3, :3])
        point_time, ring = estimate_sweep_channels(points)
        scans.append(DriveScan(i, EPOCH + times[i], points, point_time, ring, pose))
    return scans


@pytest.fixture(scope="module")
def drive():
    """Four real scans (see ``real_drive``)."""
    return real_drive(FRAMES)


def bins() -> list[np.ndarray]:
    return [np.fromfile(SEQ / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4) for i in range(FRAMES)]


def stamp_parts(stamp: float) -> tuple[int, int]:
    sec = int(np.floor(stamp))
    return sec, int(round((stamp - sec) * 1e9))


def ns(stamp: float) -> int:
    sec, nsec = stamp_parts(stamp)
    return sec * 1_000_000_000 + nsec


def check_source(source, drive, *, point_time: bool, gt: bool = True, frames=range(FRAMES)) -> None:
    """Points float32-identical to the .bin files, stamps and ground truth to 1e-6."""
    originals = bins()
    frames = list(frames)
    assert source.frame_ids.tolist() == frames
    assert np.abs(source.stamps - [drive[f].stamp for f in frames]).max() < 1e-6
    got = list(source.scans())
    assert [s.frame for s in got] == frames
    for scan in got:
        assert scan.points.dtype == np.float32 and np.array_equal(scan.points, originals[scan.frame])
        assert abs(scan.stamp - drive[scan.frame].stamp) < 1e-6
        if point_time:
            assert np.abs(scan.point_time - drive[scan.frame].point_time).max() < 1e-6
        else:
            assert scan.point_time is None
    if gt:
        assert source.gt_poses.shape == (len(frames), 4, 4)
        assert np.abs(source.gt_poses - np.stack([drive[f].pose for f in frames])).max() < 1e-6
        assert np.array_equal(source.sensor_to_gt, np.eye(4))
    else:
        assert source.gt_poses is None


# --- What the writers write ---------------------------------------------------------------------


def test_mcap_plain_xyzi(tmp_path, drive):
    path = tmp_path / "plain.mcap"
    write_mcap(drive, path, layout="xyzi")
    source = McapSource(path)
    source.validate()
    assert source.topic == "/velodyne_points" and source.gt_topic == "/ground_truth/pose" and source.gt_frame == "map"
    assert source.name == "mcap-plain" and source.stamp_source == "header" and source.frame_id == "velodyne"
    check_source(source, drive, point_time=False)


def test_mcap_velodyne_layout_with_pose_or_tf_ground_truth(tmp_path, drive):
    path = tmp_path / "velodyne.mcap"
    write_mcap(drive, path)  # the padded velodyne layout, ring and time
    check_source(McapSource(path), drive, point_time=True)
    by_tf = McapSource(path, gt_topic="/tf")
    check_source(by_tf, drive, point_time=True)
    assert by_tf.gt_topic == "/tf" and by_tf.gt_frame == "map"
    assert by_tf.time_rules == {"time: relative s": FRAMES}
    assert McapSource(path, gt_topic="none").gt_poses is None


def test_ros1_bag(tmp_path, drive):
    path = tmp_path / "drive.bag"
    write_bag1(drive, path, layout="velodyne_packed", lidar_topic="/points_raw", frame_id="velodyne_top")
    source = Bag1Source(path)
    assert source.name == "rosbag1-drive" and source.topic == "/points_raw" and source.frame_id == "velodyne_top"
    check_source(source, drive, point_time=True)
    check_source(Bag1Source(path, gt_topic="/tf"), drive, point_time=True)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_ros2_bag_folders(tmp_path, drive, storage):
    path = tmp_path / f"bag_{storage}"
    write_bag2(drive, path, storage=storage, layout="ouster")
    source = Bag2Source(path)
    assert source.name == f"rosbag2-bag_{storage}"
    check_source(source, drive, point_time=True)
    assert source.time_rules == {"t: relative ns": FRAMES}


def test_several_bags_of_one_drive(tmp_path, drive):
    folder = tmp_path / "split"
    folder.mkdir()
    write_bag1(drive[2:], folder / "drive_1.bag")  # written first, later in time
    write_bag1(drive[:2], folder / "drive_0.bag")
    for source in (Bag1Source(folder), Bag1Source([folder / "drive_1.bag", folder / "drive_0.bag"]), open_source(folder),
                   open_source([folder / "drive_0.bag", folder / "drive_1.bag"])):
        assert isinstance(source, Bag1Source)
        check_source(source, drive, point_time=True)


def test_frame_selection_and_streaming(tmp_path, drive, monkeypatch):
    path = tmp_path / "drive.mcap"
    write_mcap(drive, path)
    source = McapSource(path, frames=FrameSelection.parse("1:3"))
    decoded = []
    real_decode = rosbag.decode
    monkeypatch.setattr(rosbag, "decode", lambda *a, **k: decoded.append(1) or real_decode(*a, **k))
    source.validate()
    assert decoded == []  # the index pass decodes no points
    scans = source.scans()
    first = next(scans)
    assert first.frame == 1 and len(decoded) == 1  # one cloud decoded per scan asked for
    assert [s.frame for s in scans] == [2] and len(decoded) == 2
    check_source(source, drive, point_time=True, frames=[1, 2])
    with pytest.raises(InputError, match=r"--frames 7: selects no scan of 4"):
        McapSource(path, frames=FrameSelection.parse("7:")).validate()


# --- Layouts built by hand ----------------------------------------------------------------------


def cloud_msg(stamp: float, frame_id: str, fields: list[tuple[str, int, int]], point_step: int, width: int, height: int,
              row_step: int, data: bytes, big: bool = False) -> dict:
    sec, nsec = stamp_parts(stamp)
    return {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": frame_id}, "height": height, "width": width,
            "fields": [{"name": n, "offset": o, "datatype": d, "count": 1} for n, o, d in fields],
            "is_bigendian": big, "point_step": point_step, "row_step": row_step, "data": data, "is_dense": False}


def odometry_msg(stamp: float, pose: np.ndarray, child: str = "lidar") -> dict:
    """nav_msgs/Odometry (ROS 2 dict): the pose of ``child`` in 'odom'."""
    sec, nsec = stamp_parts(stamp)
    w, x, y, z = quaternion_from_matrix(pose[:3, :3])
    return {"header": {"stamp": {"sec": sec, "nanosec": nsec}, "frame_id": "odom"}, "child_frame_id": child,
            "pose": {"pose": {"position": dict(zip("xyz", map(float, pose[:3, 3]))),
                              "orientation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}},
                     "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                      "covariance": [0.0] * 36}}


def write_ros2_mcap(path: Path, messages: list[tuple[str, str, dict, int]]) -> None:
    """(topic, type, message dict, log time ns), in the order given."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as stream:
        writer = Writer(stream)
        schemas = {}
        for topic, msgtype, msg, log_ns in messages:
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_msgdef(msgtype, ros2_msgdef(msgtype))
            writer.write_message(topic, schemas[msgtype], msg, log_time=log_ns, publish_time=log_ns)
        writer.finish()


def organised_float64(points: np.ndarray, rng: np.random.Generator) -> tuple[list, int, int, int, int, bytes]:
    """Organised (height 16), float64, fields in an odd order, NaN "no return" cells, row padding."""
    height = 16
    width = -(-len(points) * 5 // 4 // height)  # a quarter more cells than points
    cells = np.full((height * width, 4), np.nan)
    cells[np.sort(rng.choice(height * width, size=len(points), replace=False))] = points
    step, pad = 40, 16
    dtype = np.dtype({"names": ["intensity", "z", "y", "x"], "formats": ["<f8"] * 4, "offsets": [0, 8, 16, 24], "itemsize": step})
    rows = np.zeros((height, width), dtype=dtype)
    for k, name in enumerate("xyz"):
        rows[name] = cells[:, k].reshape(height, width)
    rows["intensity"] = cells[:, 3].reshape(height, width)
    data = b"".join(row.tobytes() + b"\x7f" * pad for row in rows)
    fields = [("intensity", 0, 8), ("z", 8, 8), ("y", 16, 8), ("x", 24, 8)]
    return fields, step, width, height, width * step + pad, data


def big_endian_odd_order(points: np.ndarray, point_time: np.ndarray) -> tuple[list, int, bytes]:
    """Big-endian float32 y, x, intensity, z with a UINT32 't' in ns between them."""
    dtype = np.dtype({"names": ["y", "t", "x", "intensity", "z"], "formats": [">f4", ">u4", ">f4", ">f4", ">f4"],
                      "offsets": [0, 4, 12, 16, 24], "itemsize": 28})
    raw = np.zeros(len(points), dtype=dtype)
    raw["x"], raw["y"], raw["z"], raw["intensity"] = points.T
    raw["t"] = np.round(point_time.astype(np.float64) * 1e9).astype(np.uint32)
    return [("y", 0, 7), ("t", 4, 6), ("x", 12, 7), ("intensity", 16, 7), ("z", 24, 7)], 28, raw.tobytes()


def absolute_time(points: np.ndarray, point_time: np.ndarray, stamp: float) -> tuple[list, int, bytes]:
    """float32 x, y, z, intensity and a FLOAT64 'timestamp' in s since the epoch (Hesai-like)."""
    dtype = np.dtype({"names": ["x", "y", "z", "intensity", "timestamp"], "formats": ["<f4"] * 4 + ["<f8"],
                      "offsets": [0, 4, 8, 12, 16], "itemsize": 24})
    raw = np.zeros(len(points), dtype=dtype)
    raw["x"], raw["y"], raw["z"], raw["intensity"] = points.T
    raw["timestamp"] = stamp + point_time.astype(np.float64)
    return [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("timestamp", 16, 8)], 24, raw.tobytes()


def test_hand_built_layouts_and_interpolated_odometry(tmp_path, drive):
    """Organised float64 with NaN cells, big-endian in an odd order, an absolute time field - one
    topic each - and Odometry ground truth between the scans, interpolated (checked against
    scipy's Slerp)."""
    rng = np.random.default_rng(7)
    messages = []
    for scan in drive:
        log = ns(scan.stamp)
        fields, step, width, height, row_step, data = organised_float64(scan.points, rng)
        messages.append(("/organised", PC2, cloud_msg(scan.stamp, "lidar", fields, step, width, height, row_step, data), log))
        fields, step, data = big_endian_odd_order(scan.points, scan.point_time)
        messages.append(("/big_endian", PC2, cloud_msg(scan.stamp, "lidar", fields, step, len(scan.points), 1, step * len(scan.points), data, big=True), log))
        fields, step, data = absolute_time(scan.points, scan.point_time, scan.stamp)
        messages.append(("/absolute", PC2, cloud_msg(scan.stamp, "lidar", fields, step, len(scan.points), 1, step * len(scan.points), data), log))
    # Ground truth at 20 Hz from 50 ms before the first scan to 50 ms after the last: samples between the scans.
    gt_times = np.arange(drive[0].stamp - 0.05, drive[-1].stamp + 0.06, 0.05)
    scan_times = np.array([s.stamp for s in drive])
    key_rotations = Rotation.from_matrix(np.stack([s.pose[:3, :3] for s in drive]))
    sample_rot = Slerp(scan_times - scan_times[0], key_rotations)(np.clip(gt_times, scan_times[0], scan_times[-1]) - scan_times[0])
    sample_pos = np.stack([np.interp(gt_times, scan_times, [s.pose[k, 3] for s in drive]) for k in range(3)], axis=1)
    for t, R, p in zip(gt_times, sample_rot.as_matrix(), sample_pos):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p + [0.3 * np.sin(7 * t), 0.0, 0.0]  # wiggle: interpolation must use the samples
        messages.append(("/odom", "nav_msgs/msg/Odometry", odometry_msg(float(t), T), ns(float(t))))
    messages.sort(key=lambda m: m[3])
    path = tmp_path / "hand.mcap"
    write_ros2_mcap(path, messages)

    with pytest.raises(InputError, match=r"several PointCloud2 topics: /absolute .*/big_endian .*/organised .*; choose one with --topic"):
        McapSource(path)
    originals = bins()
    expected_gt = None
    for topic, has_time in (("/organised", False), ("/big_endian", True), ("absolute", True)):  # no leading '/': accepted
        source = McapSource(path, topic=topic)
        assert source.topic == "/" + topic.lstrip("/") and source.gt_topic == "/odom" and source.gt_frame == "odom"
        got = list(source.scans())
        for scan, original, truth in zip(got, originals, drive, strict=True):
            assert np.array_equal(scan.points, original)
            if has_time:
                assert np.abs(scan.point_time - truth.point_time).max() < 1e-6
            else:
                assert scan.point_time is None
        if topic == "/organised":
            assert source.dropped_nonfinite == sum(16 * (-(-len(s.points) * 5 // 4 // 16)) - len(s.points) for s in drive)
        if topic == "absolute":
            assert source.time_rules == {"timestamp: absolute s": FRAMES}
        # The reference: scipy's Slerp and np.interp over the Odometry samples themselves.
        ref_R = Slerp(gt_times - gt_times[0], sample_rot)(scan_times - gt_times[0]).as_matrix()
        wiggled = sample_pos + np.stack([0.3 * np.sin(7 * gt_times), 0 * gt_times, 0 * gt_times], axis=1)
        ref_t = np.stack([np.interp(scan_times, gt_times, wiggled[:, k]) for k in range(3)], axis=1)
        assert np.abs(source.gt_poses[:, :3, :3] - ref_R).max() < 1e-6
        assert np.abs(source.gt_poses[:, :3, 3] - ref_t).max() < 1e-6
        assert np.abs(source.gt_poses[:, :3, 3] - np.stack([s.pose[:3, 3] for s in drive])).max() > 1e-3  # the wiggle shows
        expected_gt = source.gt_poses if expected_gt is None else expected_gt
        assert np.array_equal(source.gt_poses, expected_gt)


def test_ros1_profile_mcap(tmp_path, drive):
    """An MCAP of ROS 1 messages (profile ros1, ros1msg schemas, as `mcap convert` makes from a
    bag): rosbags' AnyReader refuses it, the source reads it."""
    from mcap.writer import Writer

    store = ros1_typestore()
    t = store.types
    path = tmp_path / "ros1.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros1", library="test")
        text = store.generate_msgdef(PC2)[0]
        schema = writer.register_schema("sensor_msgs/PointCloud2", "ros1msg", text.encode())
        channel = writer.register_channel("/velodyne_points", "ros1", schema)
        for k, scan in enumerate(drive):
            sec, nsec = stamp_parts(scan.stamp)
            header = t["std_msgs/msg/Header"](seq=k, stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="velodyne")
            fields = [t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=7, count=1) for n, o in zip(("x", "y", "z", "intensity"), (0, 4, 8, 12))]
            msg = t[PC2](header=header, height=1, width=len(scan.points), fields=fields, is_bigendian=False, point_step=16,
                         row_step=16 * len(scan.points), data=np.frombuffer(scan.points.tobytes(), np.uint8), is_dense=True)
            writer.add_message(channel, log_time=ns(scan.stamp), data=store.serialize_ros1(msg, PC2), publish_time=ns(scan.stamp))
        writer.finish()
    source = open_source(path)
    assert isinstance(source, McapSource) and source.log.profile == "ros1"
    check_source(source, drive, point_time=False, gt=False)


def test_clouds_logged_out_of_stamp_order_and_zero_stamps(tmp_path, drive):
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    order = [2, 0, 3, 1]
    path = tmp_path / "shuffled.mcap"
    write_ros2_mcap(path, [("/points", PC2, cloud_msg(drive[k].stamp, "v", xyzi, 16, len(drive[k].points), 1, 0, drive[k].points.tobytes()),
                            ns(drive[0].stamp) + i) for i, k in enumerate(order)])
    check_source(McapSource(path), drive, point_time=False, gt=False)  # frames in stamp order, held until their turn
    check_source(McapSource(path, frames=FrameSelection(1, 3)), drive, point_time=False, gt=False, frames=[1, 2])

    # Every header stamp zero: the log time is the stamp.
    path = tmp_path / "zero.mcap"
    write_ros2_mcap(path, [("/points", PC2, cloud_msg(0.0, "v", xyzi, 16, len(s.points), 1, 0, s.points.tobytes()), ns(s.stamp)) for s in drive])
    source = McapSource(path)
    check_source(source, drive, point_time=False, gt=False)
    assert source.stamp_source == "log time"
    # Some zero: an error.
    path = tmp_path / "some_zero.mcap"
    write_ros2_mcap(path, [("/points", PC2, cloud_msg(0.0 if i == 2 else s.stamp, "v", xyzi, 16, len(s.points), 1, 0, s.points.tobytes()), ns(s.stamp))
                           for i, s in enumerate(drive)])
    with pytest.raises(InputError, match=rf"^{path}: /points: 1 of 4 clouds have a zero header stamp \(first: message 2\)$"):
        McapSource(path).validate()


# --- Topics and ground truth --------------------------------------------------------------------


def test_topic_errors_list_the_pointcloud2_topics(tmp_path, drive):
    path = tmp_path / "drive.mcap"
    write_mcap(drive[:2], path)
    with pytest.raises(InputError, match=rf"^{path}: no topic '/lidar' \(PointCloud2 topics: /velodyne_points\)$"):
        McapSource(path, topic="/lidar")
    with pytest.raises(InputError, match=r"topic /ground_truth/pose is geometry_msgs/msg/PoseStamped, not sensor_msgs/msg/PointCloud2 \(PointCloud2 topics: /velodyne_points\)"):
        McapSource(path, topic="/ground_truth/pose")
    with pytest.raises(InputError, match=r"no topic '/nope', not a ground-truth topic .*candidates: /ground_truth/pose"):
        McapSource(path, gt_topic="/nope")
    with pytest.raises(InputError, match=r"topic /velodyne_points is sensor_msgs/msg/PointCloud2, not a ground-truth topic"):
        McapSource(path, gt_topic="/velodyne_points")

    # Only poses on a topic and no clouds at all.
    path = tmp_path / "poses_only.mcap"
    write_ros2_mcap(path, [("/odom", "nav_msgs/msg/Odometry", odometry_msg(s.stamp, s.pose), ns(s.stamp)) for s in drive])
    with pytest.raises(InputError, match=rf"^{path}: no sensor_msgs/msg/PointCloud2 topic \(topics: /odom \(nav_msgs/msg/Odometry, 4 messages\)\)$"):
        McapSource(path)


def test_ground_truth_guessing(tmp_path, drive):
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    clouds = [("/points", PC2, cloud_msg(s.stamp, "lidar", xyzi, 16, len(s.points), 1, 0, s.points.tobytes()), ns(s.stamp)) for s in drive]
    odom = [(topic, "nav_msgs/msg/Odometry", odometry_msg(s.stamp, s.pose), ns(s.stamp)) for s in drive for topic in ("/gt", "/wheel_odom")]
    path = tmp_path / "two_odom.mcap"
    write_ros2_mcap(path, clouds + odom)
    with pytest.raises(InputError, match=r"several ground-truth topics: /gt \(nav_msgs/msg/Odometry, 4 messages\); /wheel_odom .*--gt-topic"):
        McapSource(path)
    source = McapSource(path, gt_topic="/gt")
    assert source.gt_topic == "/gt" and np.abs(source.gt_poses - np.stack([s.pose for s in drive])).max() < 1e-6
    assert McapSource(path, gt_topic="").gt_poses is None and McapSource(path, gt_topic="").gt_frame == "world"

    # No ground truth at all.
    path = tmp_path / "no_gt.mcap"
    write_ros2_mcap(path, clouds)
    source = McapSource(path)
    assert source.gt_poses is None and source.gt_topic is None and source.gt_frame == "world"


def test_ground_truth_shorter_than_the_scans(tmp_path, drive):
    xyzi = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
    clouds = [("/points", PC2, cloud_msg(s.stamp, "lidar", xyzi, 16, len(s.points), 1, 0, s.points.tobytes()), ns(s.stamp)) for s in drive]
    poses = [("/gt", "nav_msgs/msg/Odometry", odometry_msg(s.stamp, s.pose), ns(s.stamp)) for s in drive[1:3]]
    path = tmp_path / "short_gt.mcap"
    write_ros2_mcap(path, clouds + poses)
    span = f"{drive[1].stamp:.6f}..{drive[2].stamp:.6f}"
    with pytest.raises(InputError, match=rf"^{path}: ground truth /gt spans {span} s but 2 selected scans lie outside it \(frames 0, 3\); "
                                         r"frames 1:3 lie inside it \(--frames 1:3\)$"):
        McapSource(path).validate()
    inside = McapSource(path, frames=FrameSelection(1, 3))
    check_source(inside, drive, point_time=False, frames=[1, 2])


def test_fingerprint(tmp_path, drive):
    path = tmp_path / "drive.mcap"
    write_mcap(drive[:2], path)
    base = McapSource(path).fingerprint()
    assert McapSource(path).fingerprint() == base
    assert McapSource(path, frames=FrameSelection(0, 1)).fingerprint() != base
    assert McapSource(path, gt_topic="/tf").fingerprint() != base
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))
    assert McapSource(path).fingerprint() != base
    bag = tmp_path / "drive.bag"
    write_bag1(drive[:2], bag)
    assert Bag1Source(bag).fingerprint() != Bag1Source(bag, topic="/velodyne_points", frames=FrameSelection(1, None)).fingerprint()


# --- open_source --------------------------------------------------------------------------------


def test_open_source_guesses_from_the_path(tmp_path, drive, kitti_copy):
    root = kitti_copy(2)
    assert isinstance(open_source(root), KittiSource) and isinstance(open_source(root / "sequences" / "00"), KittiSource)
    assert isinstance(open_source(root / "sequences" / "00" / "velodyne"), KittiSource)
    write_mcap(drive[:1], tmp_path / "a.mcap")
    write_bag1(drive[:1], tmp_path / "a.bag")
    write_bag2(drive[:1], tmp_path / "bag2")
    assert isinstance(open_source(tmp_path / "a.mcap"), McapSource)
    assert isinstance(open_source(str(tmp_path / "a.bag")), Bag1Source)
    assert isinstance(open_source(tmp_path / "bag2"), Bag2Source)
    assert isinstance(open_source(tmp_path / "bag2" / "metadata.yaml"), Bag2Source)
    assert isinstance(open_source(tmp_path / "bag2" / "bag2.db3"), Bag2Source)
    assert isinstance(open_source(tmp_path), Bag1Source)  # a folder with a .bag in it

    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "empty").mkdir()
    for path in (tmp_path / "notes.txt", tmp_path / "empty"):
        with pytest.raises(InputError, match=rf"^{path}: not a KITTI folder, .mcap, .bag or ROS 2 bag folder$"):
            open_source(path)
    with pytest.raises(InputError, match=r"no such file or folder"):
        open_source(tmp_path / "missing.mcap")
    with pytest.raises(InputError, match="--sequence is for KITTI folders"):
        open_source(tmp_path / "a.mcap", sequence="00")
    with pytest.raises(InputError, match="--topic is for ROS logs"):
        open_source(root, topic="/points")


# --- Bad input ----------------------------------------------------------------------------------


def one_line_naming(err: pytest.ExceptionInfo, path: Path) -> str:
    message = str(err.value)
    assert message.startswith(f"{path}:") and "\n" not in message and "Traceback" not in message
    return message


@pytest.fixture(scope="module")
def good(tmp_path_factory, drive):
    folder = tmp_path_factory.mktemp("good")
    small = [DriveScan(s.frame, s.stamp, s.points[:20000], s.point_time[:20000], s.ring[:20000], s.pose) for s in drive]
    write_mcap(small, folder / "drive.mcap")
    write_bag1(small, folder / "drive.bag")
    return types.SimpleNamespace(mcap=(folder / "drive.mcap").read_bytes(), bag=(folder / "drive.bag").read_bytes())


def opened(path, **kwargs):
    source = open_source(path, **kwargs)
    source.validate()
    return list(source.scans())


@pytest.mark.parametrize(
    "name, make, match",
    [
        ("random.mcap", lambda g: os.urandom(4096), "not an MCAP file"),
        ("random.bag", lambda g: os.urandom(4096), r"not a ROS 1 bag \(it does not start with '#ROSBAG V2.0'\)"),
        ("zero.mcap", lambda g: b"", r"empty file \(0 bytes\)"),
        ("zero.bag", lambda g: b"", r"empty file \(0 bytes\)"),
        ("old.bag", lambda g: b"#ROSBAG V1.2\n" + bytes(100), "ROS 1 bag format 1.2 is not readable"),
        ("truncated.mcap", lambda g: g.mcap[: len(g.mcap) // 2], "truncated MCAP"),
        ("truncated.bag", lambda g: g.bag[: len(g.bag) // 2], r"cannot read this ROS 1 bag \(corrupt or truncated\?\)"),
        ("corrupt_chunk.mcap", lambda g: g.mcap[:3000] + os.urandom(200) + g.mcap[3200:], "corrupt"),
        ("corrupt_header.bag", lambda g: g.bag[:13] + os.urandom(60) + g.bag[73:], r"cannot read this ROS 1 bag"),
    ],
)
def test_broken_files(tmp_path, good, name, make, match):
    path = tmp_path / name
    path.write_bytes(make(good))
    with pytest.raises(InputError, match=match) as err:
        opened(path)
    one_line_naming(err, path)


def test_empty_logs(tmp_path):
    from mcap.writer import Writer
    from rosbags.rosbag1 import Writer as Bag1Writer
    from rosbags.rosbag2 import Writer as Bag2Writer

    path = tmp_path / "empty.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="test")
        writer.finish()
    with pytest.raises(InputError, match="empty MCAP: no topics, no messages") as err:
        opened(path)
    one_line_naming(err, path)

    path = tmp_path / "channel_only.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(PC2, "ros2msg", ros2_msgdef(PC2).encode())
        writer.register_channel("/points", "cdr", schema)
        writer.finish()
    with pytest.raises(InputError, match="empty MCAP: no messages") as err:
        opened(path)
    one_line_naming(err, path)

    path = tmp_path / "empty.bag"
    with Bag1Writer(path) as writer:
        writer.add_connection("/points", PC2, typestore=ros1_typestore())
    with pytest.raises(InputError, match="empty ROS 1 bag: no messages") as err:
        opened(path)
    one_line_naming(err, path)

    path = tmp_path / "empty_bag2"
    with Bag2Writer(path, version=8) as writer:
        pass
    with pytest.raises(InputError, match="empty ROS 2 bag: no topics, no messages") as err:
        opened(path)
    one_line_naming(err, path)


def test_unknown_message_encoding(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "json.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        schema = writer.register_schema(PC2, "jsonschema", b"{}")
        channel = writer.register_channel("/points", "json", schema)
        writer.add_message(channel, log_time=1, data=b'{"header": {}}', publish_time=1)
        writer.finish()
    with pytest.raises(InputError, match=r"topic /points: unknown message encoding 'json' \(readable: cdr, ros1\)") as err:
        opened(path)
    one_line_naming(err, path)


XYZ_FIELDS = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]


@pytest.mark.parametrize(
    "fields, point_step, width, size, match",
    [
        (XYZ_FIELDS, 12, 100, 1199, r"data is 1199 bytes, shorter than the 1200 declared"),
        (XYZ_FIELDS + [("intensity", 12, 7)], 12, 100, 1200, r"field 'intensity' \(offset 12, 1 x FLOAT32\) overruns point_step 12"),
        ([("a", 0, 7), ("b", 4, 7), ("c", 8, 7)], 12, 100, 1200, r"no x, y, z fields \(fields: a, b, c\)"),
        (XYZ_FIELDS + [("intensity", 0, 9)], 12, 100, 1200, "field 'intensity' has unknown datatype code 9"),
        (XYZ_FIELDS + [("pad", 0, 0)], 12, 100, 1200, "field 'pad' has unknown datatype code 0"),
        (XYZ_FIELDS, 0, 100, 1200, "point_step is 0"),
    ],
)
@pytest.mark.parametrize("container", ["mcap", "bag"])
def test_malformed_clouds_name_file_topic_and_message(tmp_path, drive, fields, point_step, width, size, match, container):
    """The second cloud is malformed; validate() (the index pass) catches it before any scan."""
    good_cloud = drive[0].points[:100]
    clouds = [(XYZ_FIELDS + [("intensity", 12, 7)], 16, 100, good_cloud.tobytes()), (fields, point_step, width, bytes(size))]
    if container == "mcap":
        path = tmp_path / "bad.mcap"
        write_ros2_mcap(path, [("/points", PC2, cloud_msg(drive[k].stamp, "v", f, step, w, 1, step * w, data), ns(drive[k].stamp))
                               for k, (f, step, w, data) in enumerate(clouds)])
    else:
        from rosbags.rosbag1 import Writer as Bag1Writer

        store = ros1_typestore()
        t = store.types
        path = tmp_path / "bad.bag"
        with Bag1Writer(path) as writer:
            connection = writer.add_connection("/points", PC2, typestore=store)
            for k, (f, step, w, data) in enumerate(clouds):
                sec, nsec = stamp_parts(drive[k].stamp)
                header = t["std_msgs/msg/Header"](seq=k, stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="v")
                msg = t[PC2](header=header, height=1, width=w, is_bigendian=False, point_step=step, row_step=step * w, is_dense=True,
                             fields=[t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=d, count=1) for n, o, d in f],
                             data=np.frombuffer(data, np.uint8))
                writer.write(connection, ns(drive[k].stamp), store.serialize_ros1(msg, PC2))
    source = open_source(path)
    with pytest.raises(InputError, match=rf"/points message 1: {match}") as err:
        source.validate()
    one_line_naming(err, path)
    with pytest.raises(InputError, match=rf"/points message 1: {match}"):
        list(open_source(path).scans())  # scans() alone runs the index pass too


def test_a_message_that_does_not_deserialise(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "garbage_payload.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(PC2, "ros2msg", ros2_msgdef(PC2).encode())
        channel = writer.register_channel("/points", "cdr", schema)
        writer.add_message(channel, log_time=1, data=b"\x00\x01\x00\x00" + os.urandom(40), publish_time=1)
        writer.finish()
    with pytest.raises(InputError, match=r"/points message 0: cannot be decoded") as err:
        opened(path)
    one_line_naming(err, path)


def test_unindexed_mcap_is_scanned(tmp_path, drive):
    from mcap.writer import IndexType, Writer

    path = tmp_path / "unindexed.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream, use_chunking=False, index_types=IndexType.NONE, use_statistics=False, repeat_channels=False,
                        repeat_schemas=False, use_summary_offsets=False)
        writer.start(profile="ros2", library="test")
        schema = writer.register_schema(PC2, "ros2msg", ros2_msgdef(PC2).encode())
        channel = writer.register_channel("/points", "cdr", schema)
        store = ros2_typestore()
        t = store.types
        for s in drive[:2]:
            sec, nsec = stamp_parts(s.stamp)
            header = t["std_msgs/msg/Header"](stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="v")
            fields = [t["sensor_msgs/msg/PointField"](name=n, offset=o, datatype=7, count=1) for n, o in zip(("x", "y", "z", "intensity"), (0, 4, 8, 12))]
            msg = t[PC2](header=header, height=1, width=len(s.points), fields=fields, is_bigendian=False, point_step=16,
                         row_step=16 * len(s.points), data=np.frombuffer(s.points.tobytes(), np.uint8), is_dense=True)
            writer.add_message(channel, log_time=ns(s.stamp), publish_time=ns(s.stamp), data=store.serialize_cdr(msg, PC2))
        writer.finish()
    from mcap.reader import make_reader

    with open(path, "rb") as stream:
        assert make_reader(stream).get_summary() is None  # really unindexed
    source = McapSource(path)
    assert source.log.topics["/points"].count == 2
    got = list(source.scans())
    assert [s.frame for s in got] == [0, 1] and all(np.array_equal(g.points, b) for g, b in zip(got, bins()[:2]))
