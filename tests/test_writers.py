"""The drive writers on three REAL KITTI 00 scans, each output read back by a real reader: the
project's KITTI source, rosbags' AnyReader (MCAP, ROS 1 bag, ROS 2 bags) and mcap_ros2."""

from __future__ import annotations

import types
import weakref
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

from inaf_batch.errors import InputError
from inaf_batch.geometry.dual_quaternion import matrix_from_quaternion
from inaf_batch.geometry.se3 import kitti_lines_to_poses, orthonormalize
from inaf_batch.io.drive import DriveScan
from inaf_batch.io.kitti_drive import write_kitti
from inaf_batch.io.ros_logs import write_bag1, write_bag2, write_mcap
from inaf_batch.sources.kitti import KittiSource, estimate_sweep_channels, locate, read_calib

from .conftest import REAL_KITTI

SEQ = REAL_KITTI / "sequences" / "00"
FRAMES = 3
TOPICS = {"/velodyne_points", "/ground_truth/pose", "/tf"}
# The velodyne layout as a reader sees it: (name, offset, datatype, count).
VELODYNE_FIELDS = [("x", 0, 7, 1), ("y", 4, 7, 1), ("z", 8, 7, 1), ("intensity", 16, 7, 1), ("ring", 20, 4, 1), ("time", 24, 7, 1)]
ROS_TO_NUMPY = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}
# ROS 1 md5sums of the standard definitions (what roscpp/rosbag check against).
ROS1_MD5 = {
    "sensor_msgs/msg/PointCloud2": "1158d486dd51d683ce2f1be655c3c181",
    "geometry_msgs/msg/PoseStamped": "d3812c3cbc69362b77dc0b19b345f8f5",
    "tf2_msgs/msg/TFMessage": "94810edda583a504dfda3829e70d7eec",
}


@pytest.fixture(scope="module")
def real():
    """The real scans, stamps, camera-frame ground truth and Tr of KITTI 00's first frames."""
    tr = read_calib(SEQ / "calib.txt")
    bins = [SEQ / "velodyne" / f"{i:06d}.bin" for i in range(FRAMES)]
    points = [np.fromfile(b, dtype=np.float32).reshape(-1, 4) for b in bins]
    time_lines = (SEQ / "times.txt").read_text().splitlines()[:FRAMES]
    pose_lines = (REAL_KITTI / "poses" / "00.txt").read_text().splitlines()[:FRAMES]
    camera = kitti_lines_to_poses(np.array([[float(v) for v in line.split()] for line in pose_lines]))
    lidar = np.linalg.inv(tr) @ camera @ tr
    return types.SimpleNamespace(tr=tr, bins=bins, points=points, time_lines=time_lines,
                                 stamps=[float(t) for t in time_lines], camera=camera, lidar=lidar)


@pytest.fixture(scope="module")
def scans(real):
    """DriveScans with the real points and the real ground truth in the LiDAR frame (rotations
    made exactly orthonormal, so a quaternion carries them to 1e-12)."""
    out = []
    for i in range(FRAMES):
        pose = real.lidar[i].copy()
        pose[:3, :3] = orthonormalize(pose[:3, :3])
        point_time, ring = estimate_sweep_channels(real.points[i])
        out.append(DriveScan(frame=i + 1, stamp=real.stamps[i], points=real.points[i], point_time=point_time, ring=ring, pose=pose))
    return out


# --- KITTI --------------------------------------------------------------------------------------


def test_kitti_round_trips_points_times_calib_and_camera_frame_poses(tmp_path, real):
    raw = [DriveScan(frame=10 + i, stamp=real.stamps[i], points=real.points[i], point_time=None, ring=None, pose=real.lidar[i])
           for i in range(FRAMES)]
    summary = write_kitti(iter(raw), tmp_path / "kitti", "00", real.tr)
    seq = tmp_path / "kitti" / "sequences" / "00"
    assert summary.path == seq and summary.scans == FRAMES and summary.poses == FRAMES

    # Points byte for byte, frames renumbered from 0.
    assert sorted(p.name for p in (seq / "velodyne").iterdir()) == [f"{i:06d}.bin" for i in range(FRAMES)]
    for i, original in enumerate(real.bins):
        assert (seq / "velodyne" / f"{i:06d}.bin").read_bytes() == original.read_bytes()
    # times.txt in KITTI's own %e form: the very lines KITTI has.
    assert (seq / "times.txt").read_text().splitlines() == real.time_lines
    # calib.txt: KITTI 00's P0-P3 verbatim and our Tr.
    original_calib = (SEQ / "calib.txt").read_text().splitlines()
    written_calib = (seq / "calib.txt").read_text().splitlines()
    assert written_calib[:4] == original_calib[:4] and written_calib[4].startswith("Tr: ")
    assert np.abs(read_calib(seq / "calib.txt") - real.tr).max() < 1e-12
    # Ground truth in the camera frame: Tr L inv(Tr) = KITTI's poses, 12 numbers a line.
    rows = np.loadtxt(tmp_path / "kitti" / "poses" / "00.txt")
    assert rows.shape == (FRAMES, 12)
    expected = real.tr @ real.lidar @ np.linalg.inv(real.tr)
    assert np.abs(kitti_lines_to_poses(rows) - expected).max() < 1e-9
    assert np.abs(kitti_lines_to_poses(rows) - real.camera).max() < 1e-9

    # And the product's own reader takes it as a KITTI sequence.
    source = KittiSource(tmp_path / "kitti", "00")
    assert np.array_equal(source.stamps, real.stamps)
    assert np.abs(source.gt_poses - real.camera).max() < 1e-9
    assert np.abs(source.sensor_to_gt - real.tr).max() < 1e-12
    for got, points in zip(source.scans(), real.points, strict=True):
        assert np.array_equal(got.points, points)


def test_two_sequences_share_one_root(tmp_path, scans):
    root = tmp_path / "kitti"
    write_kitti(scans, root, "00", np.eye(4))
    no_gt = [DriveScan(s.frame, 0.1 * k, s.points[:5000], None, None, None) for k, s in enumerate(scans[:2])]
    write_kitti(no_gt, root, 7, np.eye(4)[:3])  # int sequence -> "07"; a 3x4 Tr
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["00", "07"]
    assert sorted(p.name for p in (root / "poses").iterdir()) == ["00.txt"]
    first, second = KittiSource(root, "00"), KittiSource(root, "07")
    assert len(first.bins) == FRAMES and first.gt_poses is not None
    assert len(second.bins) == 2 and second.gt_poses is None
    assert np.allclose(second.stamps, [0.0, 0.1])
    assert next(second.scans()).points.shape == (5000, 4)
    with pytest.raises(InputError, match="00, 07"):
        locate(root, None)
    assert [p.name for p in root.iterdir() if p.name.startswith(".")] == []  # no staging left


def test_an_existing_sequence_is_kept_unless_overwrite(tmp_path, scans):
    root = tmp_path / "kitti"
    write_kitti(scans, root, "00", np.eye(4))
    before = (root / "sequences/00/velodyne/000002.bin").read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        write_kitti(scans[:1], root, "00", np.eye(4))
    assert (root / "sequences/00/velodyne/000002.bin").read_bytes() == before

    write_kitti(scans[:2], root, "00", np.eye(4), overwrite=True)
    assert sorted(p.name for p in (root / "sequences/00/velodyne").iterdir()) == ["000000.bin", "000001.bin"]
    assert len(np.loadtxt(root / "poses/00.txt")) == 2
    no_gt = [DriveScan(0, 0.0, scans[0].points, None, None, None)]
    write_kitti(no_gt, root, "00", np.eye(4), overwrite=True)
    assert not (root / "poses/00.txt").exists()  # the old ground truth would be wrong now


def test_labels_are_refused_when_they_do_not_match_the_points(tmp_path, scans):
    root = tmp_path / "kitti"
    write_kitti(scans, root, "00", np.eye(4), labels=lambda scan: np.arange(len(scan.points), dtype=np.uint32))
    assert np.array_equal(np.fromfile(root / "sequences/00/labels/000001.label", dtype="<u4"), np.arange(len(scans[1].points)))
    with pytest.raises(ValueError, match="labels for"):
        write_kitti(scans, root, "01", np.eye(4), labels=lambda scan: np.zeros(3, dtype=np.uint32))
    assert not (root / "sequences/01").exists()  # nothing half-written under the final name


def test_kitti_times_keep_absolute_stamps(tmp_path, scans):
    stamps = [1_700_000_000.123456, 1_700_000_000.223456]
    drive = [DriveScan(0, t, scans[0].points[:10], None, None, None) for t in stamps]
    write_kitti(drive, tmp_path, "00", np.eye(4))
    assert np.abs(KittiSource(tmp_path, "00").stamps - stamps).max() < 1e-6


def test_kitti_refuses_partial_ground_truth_and_leaves_nothing(tmp_path, scans):
    mixed = [scans[0], DriveScan(1, 0.2, scans[1].points, None, None, None)]
    with pytest.raises(ValueError, match="every scan or none"):
        write_kitti(mixed, tmp_path / "kitti", "00", np.eye(4))
    assert not (tmp_path / "kitti" / "sequences" / "00").exists()
    assert not (tmp_path / "kitti" / "poses" / "00.txt").exists()
    assert list((tmp_path / "kitti").iterdir()) == []


# --- ROS formats: the checks every reader's messages must pass ----------------------------------


def cloud_array(msg) -> np.ndarray:
    dtype = np.dtype({"names": [f.name for f in msg.fields], "formats": [ROS_TO_NUMPY[f.datatype] for f in msg.fields],
                      "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    return np.frombuffer(bytes(msg.data), dtype=dtype, count=msg.width * msg.height)


def pose_matrix(position, orientation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = matrix_from_quaternion([orientation.w, orientation.x, orientation.y, orientation.z])
    T[:3, 3] = [position.x, position.y, position.z]
    return T


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def check_ros_messages(messages: list[tuple[str, int, object]], drive: list[DriveScan], ros1: bool = False) -> None:
    """messages: (topic, log time in ns, decoded message) in the order read."""
    assert {topic for topic, _, _ in messages} == TOPICS
    by_topic = {topic: [(t, m) for tp, t, m in messages if tp == topic] for topic in TOPICS}
    assert all(len(v) == len(drive) for v in by_topic.values())
    for k, scan in enumerate(drive):
        ns = int(round(scan.stamp * 1e9))

        t, cloud = by_topic["/velodyne_points"][k]
        assert t == ns and stamp_ns(cloud.header) == ns and cloud.header.frame_id == "velodyne"
        if ros1:
            assert cloud.header.seq == k
        assert [(f.name, f.offset, f.datatype, f.count) for f in cloud.fields] == VELODYNE_FIELDS
        assert (cloud.height, cloud.width, cloud.point_step) == (1, len(scan.points), 32)
        assert cloud.row_step == 32 * len(scan.points) and not cloud.is_bigendian and cloud.is_dense
        points = cloud_array(cloud)
        for i, axis in enumerate(("x", "y", "z", "intensity")):
            assert np.array_equal(points[axis], scan.points[:, i])
        assert np.array_equal(points["ring"], scan.ring) and np.array_equal(points["time"], scan.point_time)

        t, pose = by_topic["/ground_truth/pose"][k]
        assert t == ns and stamp_ns(pose.header) == ns and pose.header.frame_id == "map"
        assert np.abs(pose_matrix(pose.pose.position, pose.pose.orientation) - scan.pose).max() < 1e-12

        t, tf = by_topic["/tf"][k]
        assert t == ns and len(tf.transforms) == 1
        transform = tf.transforms[0]
        assert stamp_ns(transform.header) == ns and (transform.header.frame_id, transform.child_frame_id) == ("map", "velodyne")
        moved = pose_matrix(transform.transform.translation, transform.transform.rotation)
        assert np.abs(moved - scan.pose).max() < 1e-12


def read_any(path: Path) -> tuple[list[tuple[str, int, object]], dict[str, tuple[str, str]]]:
    with AnyReader([path]) as reader:
        types_ = {c.topic: (c.msgtype, c.digest) for c in reader.connections}
        messages = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    return messages, types_


EXPECTED_TYPES = {"/velodyne_points": "sensor_msgs/msg/PointCloud2", "/ground_truth/pose": "geometry_msgs/msg/PoseStamped",
                  "/tf": "tf2_msgs/msg/TFMessage"}


def test_mcap_reads_back_with_anyreader_and_mcap_ros2(tmp_path, scans):
    path = tmp_path / "drive.mcap"
    summary = write_mcap(iter(scans), path)
    assert summary.scans == FRAMES and summary.poses == FRAMES and path.is_file()

    messages, types_ = read_any(path)
    assert {topic: msgtype for topic, (msgtype, _) in types_.items()} == EXPECTED_TYPES
    check_ros_messages(messages, scans)

    decoded = list(read_ros2_messages(str(path)))
    check_ros_messages([(m.channel.topic, m.log_time_ns, m.ros_msg) for m in decoded], scans)
    assert all(m.publish_time_ns == m.log_time_ns for m in decoded)
    assert {m.channel.topic: m.schema.name for m in decoded} == EXPECTED_TYPES
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == "ros2"
        summary_ = reader.get_summary()
        assert {s.encoding for s in summary_.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary_.channels.values()} == {"cdr"}


def test_bag1_reads_back_with_anyreader(tmp_path, scans):
    # Duck-typed scans (not DriveScan): anything with the attributes goes.
    duck = [types.SimpleNamespace(**{k: getattr(s, k) for k in ("frame", "stamp", "points", "point_time", "ring", "pose")}) for s in scans]
    path = tmp_path / "drive.bag"
    assert write_bag1(duck, path).scans == FRAMES
    messages, types_ = read_any(path)
    assert {topic: msgtype for topic, (msgtype, _) in types_.items()} == EXPECTED_TYPES
    assert {msgtype: digest for msgtype, digest in types_.values()} == ROS1_MD5
    check_ros_messages(messages, scans, ros1=True)


@pytest.mark.parametrize("storage", ["sqlite3", "mcap"])
def test_bag2_reads_back_with_anyreader(tmp_path, scans, storage):
    path = tmp_path / "drive_bag"
    assert write_bag2(scans, path, storage=storage).scans == FRAMES
    suffix = {"sqlite3": ".db3", "mcap": ".mcap"}[storage]
    assert sorted(p.name for p in path.iterdir()) == ["drive_bag" + suffix, "metadata.yaml"]
    metadata = (path / "metadata.yaml").read_text()
    assert "version: 8" in metadata and f"storage_identifier: {storage}" in metadata
    messages, types_ = read_any(path)
    assert {topic: msgtype for topic, (msgtype, _) in types_.items()} == EXPECTED_TYPES
    assert all(digest.startswith("RIHS01_") for _, digest in types_.values())
    check_ros_messages(messages, scans)
    if storage == "mcap":  # the bag's MCAP file is a valid ros2 MCAP for mcap_ros2 too
        decoded = [(m.channel.topic, m.log_time_ns, m.ros_msg) for m in read_ros2_messages(str(path / "drive_bag.mcap"))]
        check_ros_messages(decoded, scans)


# --- Behaviour common to every writer -----------------------------------------------------------

WRITERS = {
    "kitti": lambda drive, path: write_kitti(drive, path, "00", np.eye(4)),
    "mcap": lambda drive, path: write_mcap(drive, path),
    "bag1": lambda drive, path: write_bag1(drive, path),
    "bag2": lambda drive, path: write_bag2(drive, path),
    "bag2-mcap": lambda drive, path: write_bag2(drive, path, storage="mcap"),
}


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_writers_stream_scan_by_scan(tmp_path, scans, fmt):
    """The writer drops each scan before asking for the next but one: the drive is never held."""
    refs: list[weakref.ref] = []
    alive_when_asked: list[int] = []

    def drive():
        for k in range(6):
            source = scans[k % FRAMES]
            alive_when_asked.append(sum(r() is not None for r in refs))
            points = source.points[:3000].copy()
            refs.append(weakref.ref(points))
            yield DriveScan(k, 0.1 * (k + 1), points, source.point_time[:3000].copy(), source.ring[:3000].copy(), source.pose)

    summary = WRITERS[fmt](drive(), tmp_path / "out")
    assert summary.scans == 6
    assert alive_when_asked[0] == 0 and max(alive_when_asked) <= 1  # at most the scan just written


@pytest.mark.parametrize("fmt", ["mcap", "bag1", "bag2", "bag2-mcap"])
def test_a_failed_write_leaves_nothing(tmp_path, scans, fmt):
    no_ring = [DriveScan(0, 0.1, scans[0].points, scans[0].point_time, None, scans[0].pose)]
    with pytest.raises(ValueError, match="ring"):
        WRITERS[fmt](no_ring, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fmt", sorted(WRITERS))
def test_an_empty_drive_is_refused(tmp_path, fmt):
    with pytest.raises(ValueError, match="no scans"):
        WRITERS[fmt](iter(()), tmp_path / "out")
    assert list(tmp_path.iterdir()) == [] or fmt == "kitti" and list((tmp_path / "out").iterdir()) == []


def test_xyzi_layout_writes_scans_without_time_or_ring(tmp_path, scans):
    plain = [DriveScan(s.frame, s.stamp, s.points, None, None, None) for s in scans]
    path = tmp_path / "plain.mcap"
    summary = write_mcap(plain, path, lidar_topic="/points", frame_id="lidar", layout="xyzi")
    assert summary.poses == 0
    decoded = list(read_ros2_messages(str(path)))
    assert {m.channel.topic for m in decoded} == {"/points"}
    for m, scan in zip(decoded, scans, strict=True):
        assert m.ros_msg.point_step == 16 and m.ros_msg.header.frame_id == "lidar"
        assert bytes(m.ros_msg.data) == scan.points.tobytes()


def test_existing_outputs_are_kept_unless_overwrite(tmp_path, scans):
    path = tmp_path / "drive.mcap"
    write_mcap(scans[:1], path)
    size = path.stat().st_size
    with pytest.raises(FileExistsError):
        write_mcap(scans, path)
    assert path.stat().st_size == size
    write_mcap(scans, path, overwrite=True)
    assert len(list(read_ros2_messages(str(path)))) == 3 * FRAMES
    bag = tmp_path / "bag"
    write_bag2(scans[:1], bag)
    write_bag2(scans, bag, overwrite=True)
    assert len(read_any(bag)[0]) == 3 * FRAMES
