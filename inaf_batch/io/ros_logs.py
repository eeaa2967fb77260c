"""A drive written as a ROS log, and a run's result as an MCAP for Foxglove.

- ``write_mcap``: a bare ROS 2 MCAP file (CDR), through ``mcap_ros2``;
- ``write_bag1``: a ROS 1 ``.bag``, through ``rosbags.rosbag1``;
- ``write_bag2``: a ROS 2 bag folder (sqlite3 or mcap storage), through ``rosbags.rosbag2``.

The logs carry three topics: the scans as ``sensor_msgs/PointCloud2`` (layout from
``inaf_batch.sources.pointcloud2.LAYOUTS``) on ``lidar_topic`` in ``frame_id``, and the ground
truth LiDAR pose (world <- lidar) as ``geometry_msgs/PoseStamped`` (frame ``world_frame``) on
``pose_topic`` and as ``tf2_msgs/TFMessage`` (``world_frame`` -> ``frame_id``) on ``tf_topic``;
every message is stamped (header, log time and publish time) with the scan's stamp. Each is
written under a temporary name beside its destination and renamed into place at the end."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from inaf_batch.geometry.dual_quaternion import quaternion_from_matrix
from inaf_batch.io.atomic import staged_output
from inaf_batch.io.drive import PoseCoverage, ScanLike, WriteSummary, checked_points, checked_pose, checked_stamp
from inaf_batch.sources.pointcloud2 import EncodedCloud, Layout, encode, get_layout

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
ROS_TYPES = (POINTCLOUD2, POSE_STAMPED, TF_MESSAGE)

# tf2_msgs/TFMessage is not in rosbags' ROS 1 Noetic store; this is its ROS 1 definition.
_TF_MESSAGE_MSG = "geometry_msgs/TransformStamped[] transforms\n"


def _sec_nanosec(stamp: float) -> tuple[int, int]:
    if stamp < 0:
        raise ValueError(f"stamp {stamp} s is negative: ROS times cannot be")
    sec = int(np.floor(stamp))
    nanosec = int(round((stamp - sec) * 1e9))
    if nanosec >= 1_000_000_000:
        sec, nanosec = sec + 1, nanosec - 1_000_000_000
    return sec, nanosec


def _translation_quaternion(T: np.ndarray) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    w, x, y, z = (float(v) for v in quaternion_from_matrix(T[:3, :3]))
    tx, ty, tz = (float(v) for v in T[:3, 3])
    return (tx, ty, tz), (x, y, z, w)


def ros1_typestore():
    """rosbags' ROS 1 Noetic typestore plus tf2_msgs/msg/TFMessage."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    if TF_MESSAGE not in store.types:
        store.register(get_types_from_msg(_TF_MESSAGE_MSG, TF_MESSAGE))
    return store


def ros2_typestore():
    """rosbags' ROS 2 Humble typestore (it has all three types)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def ros2_msgdef(typename: str) -> str:
    """The ROS 2 concatenated message definition of a type (the ``ros2msg`` schema an MCAP
    carries: the type's .msg text, then each dependency after a line of 80 '=' and 'MSG: pkg/Name')."""
    return ros2_typestore().generate_msgdef(typename, ros_version=2)[0]


class _Sink(Protocol):
    def cloud(self, seq: int, stamp: tuple[int, int], ns: int, cloud: EncodedCloud) -> None: ...

    def pose(self, seq: int, stamp: tuple[int, int], ns: int, pose: np.ndarray) -> None: ...


@dataclass(frozen=True)
class _Topics:
    lidar_topic: str
    pose_topic: str
    tf_topic: str
    frame_id: str
    world_frame: str


class _RosbagsSink:
    """Messages as rosbags objects, serialised by its typestore (CDR for ROS 2, ROS 1 wire format
    for ROS 1), written through a rosbags Writer; connections are added on first use."""

    def __init__(self, writer: Any, store: Any, ros1: bool, topics: _Topics) -> None:
        self.writer, self.store, self.ros1, self.topics = writer, store, ros1, topics
        self.serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
        self.connections: dict[str, Any] = {}
        self.t = store.types

    def _write(self, topic: str, typename: str, msg: object, ns: int) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, typename, typestore=self.store)
        self.writer.write(self.connections[topic], ns, self.serialize(msg, typename))

    def _header(self, seq: int, stamp: tuple[int, int], frame_id: str) -> object:
        time = self.t["builtin_interfaces/msg/Time"](sec=stamp[0], nanosec=stamp[1])
        header = self.t["std_msgs/msg/Header"]
        return header(seq=seq, stamp=time, frame_id=frame_id) if self.ros1 else header(stamp=time, frame_id=frame_id)

    def cloud(self, seq: int, stamp: tuple[int, int], ns: int, cloud: EncodedCloud) -> None:
        field_type = self.t["sensor_msgs/msg/PointField"]
        msg = self.t[POINTCLOUD2](
            header=self._header(seq, stamp, self.topics.frame_id),
            height=cloud.height,
            width=cloud.width,
            fields=[field_type(name=f.name, offset=f.offset, datatype=f.datatype, count=f.count) for f in cloud.fields],
            is_bigendian=cloud.is_bigendian,
            point_step=cloud.point_step,
            row_step=cloud.row_step,
            data=np.frombuffer(cloud.data, dtype=np.uint8),
            is_dense=cloud.is_dense,
        )
        self._write(self.topics.lidar_topic, POINTCLOUD2, msg, ns)

    def pose(self, seq: int, stamp: tuple[int, int], ns: int, pose: np.ndarray) -> None:
        (tx, ty, tz), (qx, qy, qz, qw) = _translation_quaternion(pose)
        t = self.t
        quaternion = t["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw)
        pose_msg = t[POSE_STAMPED](
            header=self._header(seq, stamp, self.topics.world_frame),
            pose=t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=tx, y=ty, z=tz), orientation=quaternion),
        )
        self._write(self.topics.pose_topic, POSE_STAMPED, pose_msg, ns)
        transform = t["geometry_msgs/msg/TransformStamped"](
            header=self._header(seq, stamp, self.topics.world_frame),
            child_frame_id=self.topics.frame_id,
            transform=t["geometry_msgs/msg/Transform"](
                translation=t["geometry_msgs/msg/Vector3"](x=tx, y=ty, z=tz), rotation=quaternion),
        )
        self._write(self.topics.tf_topic, TF_MESSAGE, t[TF_MESSAGE](transforms=[transform]), ns)


class _McapRos2Sink:
    """Messages as plain dicts, CDR-encoded by ``mcap_ros2`` from the registered ros2msg schemas."""

    def __init__(self, writer: Any, topics: _Topics) -> None:
        self.writer, self.topics = writer, topics
        self.schemas: dict[str, Any] = {}

    def _write(self, topic: str, typename: str, msg: dict, ns: int) -> None:
        if typename not in self.schemas:
            self.schemas[typename] = self.writer.register_msgdef(typename, ros2_msgdef(typename))
        self.writer.write_message(topic, self.schemas[typename], msg, log_time=ns, publish_time=ns)

    @staticmethod
    def _header(stamp: tuple[int, int], frame_id: str) -> dict:
        return {"stamp": {"sec": stamp[0], "nanosec": stamp[1]}, "frame_id": frame_id}

    def cloud(self, seq: int, stamp: tuple[int, int], ns: int, cloud: EncodedCloud) -> None:
        msg = {
            "header": self._header(stamp, self.topics.frame_id),
            "height": cloud.height,
            "width": cloud.width,
            "fields": [{"name": f.name, "offset": f.offset, "datatype": f.datatype, "count": f.count} for f in cloud.fields],
            "is_bigendian": cloud.is_bigendian,
            "point_step": cloud.point_step,
            "row_step": cloud.row_step,
            "data": cloud.data,  # bytes: mcap_ros2 writes them in one go
            "is_dense": cloud.is_dense,
        }
        self._write(self.topics.lidar_topic, POINTCLOUD2, msg, ns)

    def pose(self, seq: int, stamp: tuple[int, int], ns: int, pose: np.ndarray) -> None:
        (tx, ty, tz), (qx, qy, qz, qw) = _translation_quaternion(pose)
        quaternion = {"x": qx, "y": qy, "z": qz, "w": qw}
        pose_msg = {"header": self._header(stamp, self.topics.world_frame),
                    "pose": {"position": {"x": tx, "y": ty, "z": tz}, "orientation": quaternion}}
        self._write(self.topics.pose_topic, POSE_STAMPED, pose_msg, ns)
        transform = {"header": self._header(stamp, self.topics.world_frame), "child_frame_id": self.topics.frame_id,
                     "transform": {"translation": {"x": tx, "y": ty, "z": tz}, "rotation": quaternion}}
        self._write(self.topics.tf_topic, TF_MESSAGE, {"transforms": [transform]}, ns)


def _stream_ros(scans: Iterable[ScanLike], sink: _Sink, layout: Layout) -> tuple[int, int]:
    """Encode and hand each scan (and its pose) to the sink; returns (scans, poses)."""
    coverage = PoseCoverage()
    count = 0
    for index, scan in enumerate(scans):
        pts = checked_points(scan, index)
        stamp = checked_stamp(scan, index)
        pose = checked_pose(scan, index)
        coverage.check(pose, index)
        try:
            cloud = encode(pts, scan.point_time, scan.ring, layout)
        except ValueError as err:
            raise ValueError(f"scan {index} (frame {scan.frame}): {err}") from None
        sec, nanosec = _sec_nanosec(stamp)
        ns = sec * 1_000_000_000 + nanosec
        sink.cloud(index, (sec, nanosec), ns, cloud)
        del cloud
        if pose is not None:
            sink.pose(index, (sec, nanosec), ns, pose)
        count += 1
    if count == 0:
        raise ValueError("no scans to write")
    return count, coverage.count


def write_mcap(
    scans: Iterable[ScanLike],
    path: Path | str,
    lidar_topic: str = "/velodyne_points",
    frame_id: str = "velodyne",
    world_frame: str = "map",
    layout: str | Layout = "velodyne",
    *,
    pose_topic: str = "/ground_truth/pose",
    tf_topic: str = "/tf",
    overwrite: bool = False,
    compression: str = "zstd",
    chunk_size: int = 1024 * 1024,
) -> WriteSummary:
    """A bare ``.mcap`` (profile ros2, CDR messages, ros2msg schemas; chunks of ``chunk_size``
    bytes compressed with ``compression``: zstd, lz4 or none)."""
    from mcap.writer import CompressionType
    from mcap_ros2.writer import Writer

    kinds = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
    if compression not in kinds:
        raise ValueError(f"compression '{compression}' is not one of {', '.join(kinds)}")

    lay = get_layout(layout)
    topics = _Topics(lidar_topic, pose_topic, tf_topic, frame_id, world_frame)
    with staged_output(path, overwrite) as staged:
        with open(staged, "wb") as stream:
            writer = Writer(stream, chunk_size=chunk_size, compression=kinds[compression])
            count, poses = _stream_ros(scans, _McapRos2Sink(writer, topics), lay)
            writer.finish()
    return WriteSummary(Path(path), "mcap", count, poses)


def write_bag1(
    scans: Iterable[ScanLike],
    path: Path | str,
    lidar_topic: str = "/velodyne_points",
    frame_id: str = "velodyne",
    world_frame: str = "map",
    layout: str | Layout = "velodyne",
    *,
    pose_topic: str = "/ground_truth/pose",
    tf_topic: str = "/tf",
    overwrite: bool = False,
) -> WriteSummary:
    """A ROS 1 ``.bag`` (format 2.0, uncompressed chunks; ROS 1 Noetic message definitions)."""
    from rosbags.rosbag1 import Writer

    lay = get_layout(layout)
    topics = _Topics(lidar_topic, pose_topic, tf_topic, frame_id, world_frame)
    with staged_output(path, overwrite) as staged:
        with Writer(staged) as writer:
            count, poses = _stream_ros(scans, _RosbagsSink(writer, ros1_typestore(), True, topics), lay)
    return WriteSummary(Path(path), "bag1", count, poses)


def write_bag2(
    scans: Iterable[ScanLike],
    path: Path | str,
    storage: Literal["sqlite3", "mcap"] = "sqlite3",
    lidar_topic: str = "/velodyne_points",
    frame_id: str = "velodyne",
    world_frame: str = "map",
    layout: str | Layout = "velodyne",
    *,
    version: Literal[8, 9] = 8,
    pose_topic: str = "/ground_truth/pose",
    tf_topic: str = "/tf",
    overwrite: bool = False,
) -> WriteSummary:
    """A ROS 2 bag folder (``metadata.yaml`` of ``version`` plus one .db3 or .mcap file; ROS 2
    Humble message definitions, CDR)."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    plugins = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
    if storage not in plugins:
        raise ValueError(f"unknown rosbag2 storage '{storage}' (known: {', '.join(plugins)})")
    lay = get_layout(layout)
    topics = _Topics(lidar_topic, pose_topic, tf_topic, frame_id, world_frame)
    with staged_output(path, overwrite) as staged:
        with Writer(staged, version=version, storage_plugin=plugins[storage]) as writer:
            count, poses = _stream_ros(scans, _RosbagsSink(writer, ros2_typestore(), False, topics), lay)
    return WriteSummary(Path(path), f"bag2-{storage}", count, poses)


def write_result_mcap(
    stamps: Sequence[float],
    poses: np.ndarray,
    path: Path | str,
    *,
    frame_id: str = "inaf_estimate",
    world_frame: str = "map",
    odometry_poses: np.ndarray | None = None,
    map_points: np.ndarray | None = None,
) -> WriteSummary:
    """A run's result as a bare ``.mcap`` for Foxglove: the final trajectory as PoseStamped on
    ``/inaf/odometry`` (or, when a backend optimised it, on ``/inaf/optimized`` with the odometry
    before it on ``/inaf/odometry``) and as ``/tf``; the map, when given ((M, 4) x, y, z,
    intensity in ``world_frame``), as one PointCloud2 on ``/inaf/map``."""
    from mcap_ros2.writer import Writer

    final_topic = "/inaf/optimized" if odometry_poses is not None else "/inaf/odometry"
    sink_topics = _Topics("/inaf/map", final_topic, "/tf", frame_id, world_frame)
    with staged_output(path, True) as staged:
        with open(staged, "wb") as stream:
            writer = Writer(stream)
            sink = _McapRos2Sink(writer, sink_topics)
            for index, (stamp, pose) in enumerate(zip(stamps, poses)):
                sec, nanosec = _sec_nanosec(float(stamp))
                ns = sec * 1_000_000_000 + nanosec
                sink.pose(index, (sec, nanosec), ns, np.asarray(pose, dtype=np.float64))
                if odometry_poses is not None:
                    (tx, ty, tz), (qx, qy, qz, qw) = _translation_quaternion(np.asarray(odometry_poses[index], dtype=np.float64))
                    sink._write("/inaf/odometry", POSE_STAMPED, {"header": sink._header((sec, nanosec), world_frame), "pose": {
                        "position": {"x": tx, "y": ty, "z": tz}, "orientation": {"x": qx, "y": qy, "z": qz, "w": qw}}}, ns)
            if map_points is not None and len(stamps):
                sec, nanosec = _sec_nanosec(float(stamps[-1]))
                cloud = encode(np.asarray(map_points, dtype=np.float32), layout="xyzi")
                map_sink = _McapRos2Sink(writer, _Topics("/inaf/map", final_topic, "/tf", world_frame, world_frame))
                map_sink.schemas = sink.schemas
                map_sink.cloud(0, (sec, nanosec), sec * 1_000_000_000 + nanosec, cloud)
            writer.finish()
    return WriteSummary(Path(path), "mcap", 0 if map_points is None else 1, len(stamps))
