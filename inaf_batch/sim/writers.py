"""Write a drive (simulated or any other) in the formats users feed the product.

- ``write_kitti``: a KITTI odometry folder (``sequences/NN/{velodyne/*.bin, calib.txt,
  times.txt}`` and ``poses/NN.txt``, ground truth in the left-camera frame through ``Tr``), and
  where asked per-point labels as SemanticKITTI writes them (``labels/*.label``);
- ``write_mcap``: a bare ROS 2 MCAP file (CDR), through ``mcap_ros2``;
- ``write_bag1``: a ROS 1 ``.bag``, through ``rosbags.rosbag1``;
- ``write_bag2``: a ROS 2 bag folder (sqlite3 or mcap storage), through ``rosbags.rosbag2``.

The ROS outputs carry three topics: the scans as ``sensor_msgs/PointCloud2`` (layout from
``inaf_batch.sources.pointcloud2.LAYOUTS``) on ``lidar_topic`` in ``frame_id``, and the ground
truth LiDAR pose (world <- lidar) as ``geometry_msgs/PoseStamped`` (frame ``world_frame``) on
``pose_topic`` and as ``tf2_msgs/TFMessage`` (``world_frame`` -> ``frame_id``) on ``tf_topic``;
every message is stamped (header, log time and publish time) with the scan's stamp.

A drive is any iterable of objects with the attributes of ``DriveScan`` (the simulator's
``SimScan`` has them): it is consumed one scan at a time and never held whole. Each output is
written under a temporary name beside its destination and renamed into place at the end, so a
failed or interrupted write leaves nothing half-written under the final name.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np

from inaf_batch.geometry.dual_quaternion import quaternion_from_matrix
from inaf_batch.sources.pointcloud2 import EncodedCloud, Layout, encode, get_layout

# --- The drive ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class DriveScan:
    frame: int
    stamp: float  # s
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity in the LiDAR frame
    point_time: np.ndarray | None = None  # (N,) float32 s relative to stamp
    ring: np.ndarray | None = None  # (N,) uint16
    pose: np.ndarray | None = None  # (4, 4) float64 ground-truth LiDAR pose (world <- lidar)


class ScanLike(Protocol):
    """What the writers read from a scan (``DriveScan``, the simulator's ``SimScan``, ...)."""

    @property
    def frame(self) -> int: ...

    @property
    def stamp(self) -> float: ...

    @property
    def points(self) -> np.ndarray: ...

    @property
    def point_time(self) -> np.ndarray | None: ...

    @property
    def ring(self) -> np.ndarray | None: ...

    @property
    def pose(self) -> np.ndarray | None: ...


@dataclass(frozen=True)
class WriteSummary:
    path: Path  # the sequence folder for KITTI, else the file or bag folder
    format: str
    scans: int
    poses: int  # scans that had a ground-truth pose


def _points(scan: ScanLike, index: int) -> np.ndarray:
    pts = np.asarray(scan.points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"scan {index} (frame {scan.frame}): points must be (N, 4), got shape {pts.shape}")
    return pts


def _pose(scan: ScanLike, index: int) -> np.ndarray | None:
    if scan.pose is None:
        return None
    T = np.asarray(scan.pose, dtype=np.float64)
    where = f"scan {index} (frame {scan.frame})"
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"{where}: pose must be a finite 4x4 matrix, got shape {T.shape}")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-12):
        raise ValueError(f"{where}: pose's last row is not [0, 0, 0, 1]")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-4 or np.linalg.det(R) < 0:
        raise ValueError(f"{where}: pose's rotation is not a rotation")
    return T


def _stamp(scan: ScanLike, index: int) -> float:
    stamp = float(scan.stamp)
    if not np.isfinite(stamp):
        raise ValueError(f"scan {index} (frame {scan.frame}): stamp is not finite")
    return stamp


class _PoseCoverage:
    """Ground truth is all or nothing: every scan has a pose, or none has."""

    def __init__(self) -> None:
        self.first: bool | None = None
        self.count = 0

    def check(self, pose: np.ndarray | None, index: int) -> None:
        has = pose is not None
        if self.first is None:
            self.first = has
        elif has != self.first:
            raise ValueError(f"scan {index} {'has' if has else 'has no'} pose but scan 0 {'has' if self.first else 'has none'}: "
                             "ground truth must cover every scan or none")
        self.count += has


# --- Staged (atomic) outputs --------------------------------------------------------------------


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


@contextmanager
def _staging(parent: Path, name: str) -> Iterator[Path]:
    """A fresh temporary folder in ``parent`` (same filesystem, so renames out of it are atomic),
    removed with whatever is left in it."""
    parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", suffix=".partial", dir=parent))
    try:
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _commit(staged: Path, final: Path, overwrite: bool, trash: Path) -> None:
    """Move ``staged`` to ``final``; an existing ``final`` is replaced only with ``overwrite``
    (a file atomically; a folder is first moved into ``trash``, removed with the staging)."""
    if final.exists() or final.is_symlink():
        if not overwrite:
            raise FileExistsError(f"{final} exists (pass overwrite=True to replace it)")
        if final.is_dir() and not final.is_symlink():
            os.replace(final, trash / f"old-{final.name}")
    os.replace(staged, final)


@contextmanager
def _staged_output(final: Path | str, overwrite: bool) -> Iterator[Path]:
    """Yields a path to write instead of ``final`` (file or folder, not yet existing, with the same
    name); renames it to ``final`` if the block succeeds."""
    final = Path(final)
    if (final.exists() or final.is_symlink()) and not overwrite:
        raise FileExistsError(f"{final} exists (pass overwrite=True to replace it)")
    with _staging(final.parent, final.name) as tmp:
        staged = tmp / final.name
        yield staged
        _commit(staged, final, overwrite, tmp)


# --- KITTI --------------------------------------------------------------------------------------

# The projection matrices of KITTI odometry sequence 00 (calib.txt), written as they are there.
KITTI_00_P = {
    "P0": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00",
    "P1": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00",
    "P2": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03",
    "P3": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03",
}

_SEQUENCE_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def _tr_matrix(tr_velo_to_cam: Any) -> np.ndarray:
    tr = np.asarray(tr_velo_to_cam, dtype=np.float64)
    if tr.shape == (3, 4):
        tr = np.vstack([tr, [0.0, 0.0, 0.0, 1.0]])
    if tr.shape != (4, 4) or not np.all(np.isfinite(tr)):
        raise ValueError(f"tr_velo_to_cam must be a finite 3x4 or 4x4 matrix, got shape {tr.shape}")
    if not np.allclose(tr[3], [0.0, 0.0, 0.0, 1.0]) or abs(np.linalg.det(tr[:3, :3]) - 1.0) > 1e-3:
        raise ValueError("tr_velo_to_cam is not a rigid transform")
    return tr


def _kitti_time(stamp: float) -> str:
    """``%e`` like KITTI's times.txt, unless that loses more than a nanosecond (long or absolute
    stamps): then enough digits to give the stamp back."""
    text = f"{stamp:e}"
    if abs(float(text) - stamp) <= 1e-9:
        return text
    return f"{stamp:.15e}"


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in T[:3, :4].reshape(-1))


def _write_labels(values: np.ndarray, points: int, path: Path) -> None:
    values = np.asarray(values)
    if values.shape != (points,):
        raise ValueError(f"{path.name}: {values.shape[0] if values.ndim else 0} labels for {points} points")
    np.ascontiguousarray(values, dtype="<u4").tofile(path)


def write_kitti(
    scans: Iterable[ScanLike],
    root: Path | str,
    sequence: str | int,
    tr_velo_to_cam: Any,
    *,
    overwrite: bool = False,
    labels: Callable[[Any], np.ndarray] | None = None,
) -> WriteSummary:
    """Write ``root/sequences/NN/`` (``velodyne/000000.bin``..., frames renumbered from 0 in
    order; ``calib.txt`` with KITTI 00's P0-P3 and ``Tr``; ``times.txt``) and, when the scans have
    poses, ``root/poses/NN.txt`` with the camera-frame ground truth ``Tr @ L_i @ inv(Tr)``.
    ``labels``: a scan's SemanticKITTI class per point (``uint32``; the instance, in the upper 16
    bits, is 0), written as ``labels/000000.label``... beside ``velodyne/``.

    Other sequences in ``root`` are left alone; an existing sequence NN is an error unless
    ``overwrite`` (then it is replaced whole, and a stale ``poses/NN.txt`` is removed)."""
    root = Path(root)
    name = f"{sequence:02d}" if isinstance(sequence, int) else str(sequence)
    if not _SEQUENCE_NAME.match(name):
        raise ValueError(f"sequence '{name}' is not a folder name (letters, digits, '_' or '-')")
    tr = _tr_matrix(tr_velo_to_cam)
    tr_inv = np.linalg.inv(tr)
    seq_final = root / "sequences" / name
    poses_final = root / "poses" / f"{name}.txt"
    if (seq_final.exists() or poses_final.exists()) and not overwrite:
        existing = seq_final if seq_final.exists() else poses_final
        raise FileExistsError(f"{existing} exists (pass overwrite=True to replace sequence {name})")

    with _staging(root, f"kitti-{name}") as tmp:
        seq = tmp / "sequence"
        (seq / "velodyne").mkdir(parents=True)
        if labels is not None:
            (seq / "labels").mkdir()
        calib = [f"{key}: {values}" for key, values in KITTI_00_P.items()] + [f"Tr: {_kitti_line(tr)}"]
        (seq / "calib.txt").write_text("\n".join(calib) + "\n")
        poses_tmp = tmp / "poses.txt"
        coverage = _PoseCoverage()
        count = 0
        with open(seq / "times.txt", "w") as times, open(poses_tmp, "w") as poses:
            for index, scan in enumerate(scans):
                pts = _points(scan, index)
                stamp = _stamp(scan, index)
                pose = _pose(scan, index)
                coverage.check(pose, index)
                np.ascontiguousarray(pts, dtype="<f4").tofile(seq / "velodyne" / f"{index:06d}.bin")
                if labels is not None:
                    _write_labels(labels(scan), len(pts), seq / "labels" / f"{index:06d}.label")
                times.write(_kitti_time(stamp) + "\n")
                if pose is not None:
                    poses.write(_kitti_line(tr @ pose @ tr_inv) + "\n")
                count += 1
        if count == 0:
            raise ValueError("no scans to write")

        (root / "sequences").mkdir(parents=True, exist_ok=True)
        _commit(seq, seq_final, overwrite, tmp)
        if coverage.count:
            (root / "poses").mkdir(parents=True, exist_ok=True)
            os.replace(poses_tmp, poses_final)
        elif poses_final.exists():
            poses_final.unlink()  # overwrite without ground truth: the old one no longer matches
    return WriteSummary(seq_final, "kitti", count, coverage.count)


# --- ROS messages -------------------------------------------------------------------------------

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
    coverage = _PoseCoverage()
    count = 0
    for index, scan in enumerate(scans):
        pts = _points(scan, index)
        stamp = _stamp(scan, index)
        pose = _pose(scan, index)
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
    with _staged_output(path, overwrite) as staged:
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
    with _staged_output(path, overwrite) as staged:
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
    with _staged_output(path, overwrite) as staged:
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
    with _staged_output(path, True) as staged:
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
