"""Writes the malformed-input corpus next to this file: the broken KITTI folders, ROS logs and
folders that ``cases.toml`` lists, each with the one-line error ``inaf-batch run`` must give.

Run once after changing a case (``.venv/bin/python tests/corpus/make_corpus.py``) and commit the
result; the tests read the committed files and never run this. The logs are made by the real
writers (mcap, mcap_ros2, rosbags), the random bytes by a seeded generator, so a rerun gives the
same files. Clouds are tiny (a few dozen points) to keep the corpus small.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
GENERATED = ("kitti", "logs", "folders")  # what a rerun replaces
PC2 = "sensor_msgs/msg/PointCloud2"
POINTS = 48
STAMP = 1_317_384_506.0  # absolute seconds, as a recorder writes them
XYZI = [("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7)]
XYZ = XYZI[:3]

# The real KITTI 00 Tr (velodyne -> left camera) and two real pose lines.
TR = ("4.276802385584e-04 -9.999672484946e-01 -8.084491683471e-03 -1.198459927713e-02 "
      "-7.210626507497e-03 8.081198471645e-03 -9.999413164504e-01 -5.403984729748e-02 "
      "9.999738645903e-01 4.859485810390e-04 -7.206933692422e-03 -2.921968648686e-01")
POSES = ["9.999978e-01 5.272628e-04 -2.066935e-03 -4.690294e-02 -5.296506e-04 9.999992e-01 -1.154865e-03 "
         "-2.839928e-02 2.066324e-03 1.155958e-03 9.999971e-01 8.586941e-01",
         "9.999910e-01 1.048972e-03 -4.131348e-03 -9.374345e-02 -1.058514e-03 9.999968e-01 -2.308104e-03 "
         "-5.676064e-02 4.128913e-03 2.312456e-03 9.999887e-01 1.716275e+00"]

rng = np.random.default_rng(20240607)


def scan_bytes(n: int = POINTS) -> bytes:
    """A tiny scan: float32 x, y, z, intensity."""
    return rng.normal(0.0, 10.0, (n, 4)).astype(np.float32).tobytes()


# --- KITTI sequence folders -----------------------------------------------------------------------


def kitti(name: str, bins: list[bytes] | None = None, calib: str | bytes | None = f"Tr: {TR}\n",
          times: str | bytes | None = "0.0\n0.1\n", poses: str | bytes | None = "\n".join(POSES) + "\n") -> None:
    """A sequence folder (velodyne/, calib.txt, times.txt, poses.txt beside it); None leaves a file out."""
    seq = HERE / "kitti" / name
    (seq / "velodyne").mkdir(parents=True)
    for i, data in enumerate([scan_bytes(), scan_bytes()] if bins is None else bins):
        (seq / "velodyne" / f"{i:06d}.bin").write_bytes(data)
    for file, content in (("calib.txt", calib), ("times.txt", times), ("poses.txt", poses)):
        if content is not None:
            (seq / file).write_bytes(content.encode() if isinstance(content, str) else content)


def make_kitti() -> None:
    kitti("truncated_bin", bins=[scan_bytes(), scan_bytes()[:-5]])
    kitti("empty_bin", bins=[scan_bytes(), b""])
    kitti("no_scans", bins=[])
    (HERE / "kitti" / "no_scans" / "velodyne" / "README.txt").write_text("no scans here, on purpose (git keeps no empty folder)\n")
    kitti("poses_line_count", poses=POSES[0] + "\n")
    kitti("poses_not_numeric", poses=POSES[0] + "\n" + POSES[1].replace("1.716275e+00", "1.7x6275e+00") + "\n")
    kitti("poses_short_line", poses=POSES[0] + "\n" + POSES[1].rsplit(" ", 1)[0] + "\n")
    kitti("poses_nan", poses=POSES[0] + "\n" + POSES[1].replace("1.716275e+00", "nan") + "\n")
    kitti("poses_binary", poses=b"\xff\xfe\x00garbage\n")
    kitti("calib_short_tr", calib="P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: " + TR.rsplit(" ", 1)[0] + "\n")
    kitti("calib_not_numeric", calib="Tr: " + TR.replace("-5.403984729748e-02", "minus0.054") + "\n")
    kitti("calib_no_tr", calib="P0: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    kitti("calib_not_rotation", calib="Tr: " + " ".join(str(2 * float(v)) for v in TR.split()) + "\n")
    kitti("calib_binary", calib=bytes(rng.integers(128, 256, 64, dtype=np.uint8)))
    kitti("calib_huge_values", calib="Tr: " + " ".join(["1e300", "1e300", "0", "0", "1e300", "-1e300", "0", "0", "0", "0", "1e300", "0"]) + "\n")
    kitti("times_not_numeric", times="0.0\nsoon\n")
    kitti("times_line_count", times="0.0\n")
    kitti("times_binary", times=b"0.0\n\xc3\x28\n")
    kitti("bin_is_a_folder", bins=[scan_bytes()])
    (HERE / "kitti" / "bin_is_a_folder" / "velodyne" / "000001.bin").mkdir()
    (HERE / "kitti" / "bin_is_a_folder" / "velodyne" / "000001.bin" / "README.txt").write_text("a folder named like a scan\n")
    root = HERE / "kitti" / "root_without_sequence"
    (root / "sequences" / "00" / "velodyne").mkdir(parents=True)
    (root / "sequences" / "00" / "velodyne" / "000000.bin").write_bytes(scan_bytes())


# --- ROS logs ------------------------------------------------------------------------------------


def stamp(t: float) -> dict:
    sec = int(t)
    return {"sec": sec, "nanosec": int(round((t - sec) * 1e9))}


def cloud(t: float, fields: list[tuple[str, int, int]], point_step: int, width: int, data: bytes, height: int = 1,
          row_step: int | None = None, count: int = 1) -> dict:
    return {"header": {"stamp": stamp(t), "frame_id": "velodyne"}, "height": height, "width": width,
            "fields": [{"name": n, "offset": o, "datatype": d, "count": count if n == "x" else 1} for n, o, d in fields],
            "is_bigendian": False, "point_step": point_step, "row_step": point_step * width if row_step is None else row_step,
            "data": data, "is_dense": True}


def odometry(t: float, x: float) -> dict:
    return {"header": {"stamp": stamp(t), "frame_id": "odom"}, "child_frame_id": "velodyne",
            "pose": {"pose": {"position": {"x": x, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}},
                     "covariance": [0.0] * 36},
            "twist": {"twist": {"linear": {"x": 0.0, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.0}},
                      "covariance": [0.0] * 36}}


def good_cloud(t: float) -> dict:
    return cloud(t, XYZI, 16, POINTS, scan_bytes())


def ros2_mcap(name: str, messages: list[tuple[str, str, dict]]) -> Path:
    """(topic, type, message) in order, 0.1 s apart, through mcap_ros2's writer."""
    from mcap_ros2.writer import Writer

    from inaf_batch.io.ros_logs import ros2_msgdef

    path = HERE / "logs" / name
    with open(path, "wb") as stream:
        writer = Writer(stream)
        schemas: dict[str, object] = {}
        for k, (topic, msgtype, msg) in enumerate(messages):
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_msgdef(msgtype, ros2_msgdef(msgtype))
            log_ns = int(STAMP * 1e9) + k * 100_000_000
            writer.write_message(topic, schemas[msgtype], msg, log_time=log_ns, publish_time=log_ns)
        writer.finish()
    return path


def raw_mcap(name: str, build: Callable[[object], None], profile: str = "ros2") -> None:
    """An MCAP through mcap's own writer, for what mcap_ros2 refuses to write."""
    from mcap.writer import Writer

    with open(HERE / "logs" / name, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile=profile, library="inaf-batch corpus")
        build(writer)
        writer.finish()


def ros1_bag(name: str, messages: list[tuple[str, str, dict]]) -> None:
    """A ROS 1 bag through rosbags' writer; messages as for ``ros2_mcap`` (a cloud's fields as dicts)."""
    from rosbags.rosbag1 import Writer

    from inaf_batch.io.ros_logs import ros1_typestore

    store = ros1_typestore()
    t = store.types
    path = HERE / "logs" / name
    with Writer(path) as writer:
        connections: dict[str, object] = {}
        for k, (topic, msgtype, msg) in enumerate(messages):
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=store)
            header = t["std_msgs/msg/Header"](seq=k, stamp=t["builtin_interfaces/msg/Time"](**msg["header"]["stamp"]),
                                              frame_id=msg["header"]["frame_id"])
            if msgtype == PC2:
                fields = [t["sensor_msgs/msg/PointField"](**f) for f in msg["fields"]]
                body = t[PC2](header=header, height=msg["height"], width=msg["width"], fields=fields, is_bigendian=False,
                              point_step=msg["point_step"], row_step=msg["row_step"], is_dense=True,
                              data=np.frombuffer(msg["data"], np.uint8))
            else:  # geometry_msgs/msg/PoseStamped
                p = msg["pose"]
                body = t[msgtype](header=header, pose=t["geometry_msgs/msg/Pose"](
                    position=t["geometry_msgs/msg/Point"](**p["position"]), orientation=t["geometry_msgs/msg/Quaternion"](**p["orientation"])))
            log_ns = int(STAMP * 1e9) + k * 100_000_000
            writer.write(connections[topic], log_ns, store.serialize_ros1(body, msgtype))


def pose_stamped(t: float, x: float) -> dict:
    return {"header": {"stamp": stamp(t), "frame_id": "map"},
            "pose": {"position": {"x": x, "y": 0.0, "z": 0.0}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}}


def make_logs() -> None:
    logs = HERE / "logs"
    logs.mkdir()
    (logs / "random.mcap").write_bytes(rng.bytes(4096))
    (logs / "random.bag").write_bytes(rng.bytes(4096))
    (logs / "empty.mcap").write_bytes(b"")
    (logs / "empty.bag").write_bytes(b"")
    magic = b"\x89MCAP0\r\n"
    (logs / "magic_then_random.mcap").write_bytes(magic + rng.bytes(2048) + magic)
    (logs / "header_then_random.bag").write_bytes(b"#ROSBAG V2.0\n" + rng.bytes(2048))
    (logs / "old_format.bag").write_bytes(b"#ROSBAG V1.2\n" + bytes(64))
    raw_mcap("no_records.mcap", lambda writer: None)

    t0 = STAMP
    ros2_mcap("good.mcap", [("/points", PC2, good_cloud(t0 + 0.1 * k)) for k in range(3)])
    whole = (logs / "good.mcap").read_bytes()
    (logs / "truncated.mcap").write_bytes(whole[: len(whole) // 2])
    (logs / "good.mcap").unlink()  # only its truncated copy is a case

    ros2_mcap("no_pointcloud2.mcap", [("/odom", "nav_msgs/msg/Odometry", odometry(t0 + 0.1 * k, 0.5 * k)) for k in range(3)])
    ros1_bag("no_pointcloud2.bag", [("/pose", "geometry_msgs/msg/PoseStamped", pose_stamped(t0 + 0.1 * k, 0.5 * k)) for k in range(3)])
    ros2_mcap("two_cloud_topics.mcap", [(topic, PC2, good_cloud(t0)) for topic in ("/front", "/rear")])

    bad_clouds = {  # name: the malformed second cloud of a two-cloud log
        "cloud_data_short": cloud(t0 + 0.1, XYZ, 12, 100, bytes(1199)),
        "cloud_field_overrun": cloud(t0 + 0.1, XYZ + [("intensity", 12, 7)], 12, 100, bytes(1200)),
        "cloud_no_xyz": cloud(t0 + 0.1, [("a", 0, 7), ("b", 4, 7), ("c", 8, 7)], 12, 100, bytes(1200)),
        "cloud_unknown_datatype": cloud(t0 + 0.1, XYZ + [("intensity", 0, 9)], 12, 100, bytes(1200)),
        "cloud_point_step_zero": cloud(t0 + 0.1, XYZ, 0, 100, bytes(1200)),
        "cloud_row_step_short": cloud(t0 + 0.1, XYZ, 12, 10, bytes(1200), height=10, row_step=100),
        "cloud_x_count_2": cloud(t0 + 0.1, [("x", 0, 7), ("y", 8, 7), ("z", 12, 7)], 16, 10, bytes(160), count=2),
    }
    for name, bad in bad_clouds.items():
        ros2_mcap(f"{name}.mcap", [("/points", PC2, good_cloud(t0)), ("/points", PC2, bad)])
    ros1_bag("cloud_data_short.bag", [("/points", PC2, good_cloud(t0)), ("/points", PC2, bad_clouds["cloud_data_short"])])

    zero = good_cloud(t0 + 0.1)
    zero["header"]["stamp"] = {"sec": 0, "nanosec": 0}
    ros2_mcap("some_zero_stamps.mcap", [("/points", PC2, good_cloud(t0)), ("/points", PC2, zero), ("/points", PC2, good_cloud(t0 + 0.2))])
    ros2_mcap("gt_shorter_than_scans.mcap", [("/points", PC2, good_cloud(t0 + 0.1 * k)) for k in range(3)]
              + [("/odom", "nav_msgs/msg/Odometry", odometry(t0 + 0.1 + 0.05 * k, 0.1 * k)) for k in range(3)])

    from inaf_batch.io.ros_logs import ros2_msgdef

    def garbage_payload(writer) -> None:
        schema = writer.register_schema(PC2, "ros2msg", ros2_msgdef(PC2).encode())
        channel = writer.register_channel("/points", "cdr", schema)
        writer.add_message(channel, log_time=1, data=b"\x00\x01\x00\x00" + rng.bytes(40), publish_time=1)

    def json_encoding(writer) -> None:
        schema = writer.register_schema(PC2, "jsonschema", b"{}")
        channel = writer.register_channel("/points", "json", schema)
        writer.add_message(channel, log_time=1, data=b'{"header": {}}', publish_time=1)

    def channel_only(writer) -> None:
        schema = writer.register_schema(PC2, "ros2msg", ros2_msgdef(PC2).encode())
        writer.register_channel("/points", "cdr", schema)

    raw_mcap("garbage_payload.mcap", garbage_payload)
    raw_mcap("json_encoding.mcap", json_encoding, profile="")
    raw_mcap("channel_without_messages.mcap", channel_only)


# --- Folders -------------------------------------------------------------------------------------


def make_folders() -> None:
    from rosbags.rosbag2 import Writer

    folders = HERE / "folders"
    (folders / "not_a_bag").mkdir(parents=True)
    (folders / "not_a_bag" / "notes.txt").write_text("a folder that is no bag\n")
    (folders / "mcap_without_metadata").mkdir()
    (folders / "mcap_without_metadata" / "drive_0.mcap").write_bytes(b"")
    (folders / "bag2_bad_metadata").mkdir()
    (folders / "bag2_bad_metadata" / "metadata.yaml").write_text("rosbag2_bagfile_information: [this is not, a bag\n")
    with Writer(folders / "bag2_empty", version=8):
        pass


def main() -> None:
    for name in GENERATED:
        shutil.rmtree(HERE / name, ignore_errors=True)
    make_kitti()
    make_logs()
    make_folders()
    size = sum(p.stat().st_size for name in GENERATED for p in (HERE / name).rglob("*") if p.is_file())
    print(f"corpus written under {HERE} ({size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
