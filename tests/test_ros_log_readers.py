"""The two ROS log readers on logs written by the real writers: the topics they list and the
messages they yield, in log order, deserialised only when asked; a damaged file is an InputError
that names it."""

from __future__ import annotations

import numpy as np
import pytest

from inaf_batch.errors import InputError
from inaf_batch.io.drive import DriveScan
from inaf_batch.io.ros_logs import write_bag1, write_bag2, write_mcap
from inaf_batch.sources.ros_log_readers import McapLog, RosbagsLog

SCANS = 3
STAMP = 1_600_000_000.0
TOPICS = {"/velodyne_points": "sensor_msgs/msg/PointCloud2", "/ground_truth/pose": "geometry_msgs/msg/PoseStamped",
          "/tf": "tf2_msgs/msg/TFMessage"}


def _drive() -> list[DriveScan]:
    rng = np.random.default_rng(3)
    scans = []
    for i in range(SCANS):
        pose = np.eye(4)
        pose[0, 3] = float(i)
        points = rng.uniform(-20, 20, (50, 4)).astype(np.float32)
        scans.append(DriveScan(frame=i, stamp=STAMP + 0.1 * i, points=points, point_time=np.zeros(50, np.float32),
                               ring=np.zeros(50, np.uint16), pose=pose))
    return scans


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    write_mcap(_drive(), root / "drive.mcap")
    write_bag1(_drive(), root / "drive.bag")
    write_bag2(_drive(), root / "bag2", version=8)
    return {
        "mcap": McapLog(root / "drive.mcap"),
        "bag1": RosbagsLog([root / "drive.bag"], "ROS 1 bag", root / "drive.bag", [root / "drive.bag"]),
        "bag2": RosbagsLog([root / "bag2"], "ROS 2 bag", root / "bag2", sorted((root / "bag2").iterdir())),
    }


@pytest.mark.parametrize("kind", ["mcap", "bag1", "bag2"])
def test_the_topics_are_listed_with_their_types_and_counts(logs, kind):
    topics = logs[kind].topics
    assert {name: info.msgtype for name, info in topics.items()} == TOPICS
    assert {info.count for info in topics.values()} == {SCANS}
    assert {info.encoding for info in topics.values()} == ({"ros1"} if kind == "bag1" else {"cdr"})


@pytest.mark.parametrize("kind", ["mcap", "bag1", "bag2"])
def test_messages_come_in_log_order_and_deserialise_on_demand(logs, kind):
    # deserialised while the log is read, as the sources do (a bag's reader is open only then)
    clouds = [(m.topic, m.log_ns, m.deserialize()) for m in logs[kind].messages(["/velodyne_points"])]
    assert [topic for topic, _, _ in clouds] == ["/velodyne_points"] * SCANS
    assert [ns for _, ns, _ in clouds] == sorted(ns for _, ns, _ in clouds)
    first = clouds[0][2]
    assert (first.width, first.height) == (50, 1) and first.header.stamp.sec == int(STAMP)
    poses = [m.deserialize() for m in logs[kind].messages(["/ground_truth/pose"])]
    assert [p.pose.position.x for p in poses] == [0.0, 1.0, 2.0]


def test_a_truncated_mcap_is_an_input_error_naming_the_file(tmp_path):
    path = tmp_path / "drive.mcap"
    write_mcap(_drive(), path)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(InputError) as raised:
        log = McapLog(path)
        list(log.messages(["/velodyne_points"]))
    assert str(path) in str(raised.value)
