"""`inaf-batch simulate` and `inaf-batch demo` as a user runs them: every format read back by the
real readers, several sequences in one KITTI root, same seed same bytes, bad arguments exit 2."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from tests.test_cli import cli

FRAMES = "20:23"  # kitti:07 moves from frame ~20 on


def _digest(folder) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(path.relative_to(folder).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def test_kitti_format_adds_sequences_and_runs(tmp_path):
    root = tmp_path / "kitti"
    for trajectory in ("kitti:07", "kitti:04"):
        done = cli("simulate", "--trajectory", trajectory, "--frames", FRAMES, "--format", "kitti", "--seed", "1", "--out", root)
        assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in (root / "sequences").iterdir()) == ["04", "07"]
    assert len(list((root / "sequences/07/velodyne").glob("*.bin"))) == 3
    assert len((root / "poses/07.txt").read_text().splitlines()) == 3
    ran = cli("run", "--pipeline", "icp", "--input", root, "--sequence", "07", "--out", tmp_path / "out", "--cache-dir", tmp_path / "cache")
    assert ran.returncode == 0, ran.stderr
    metrics = json.loads((tmp_path / "out/metrics.json").read_text())
    assert metrics["frames"] == 3 and metrics["rpe_trans_m"] < 0.1
    again = cli("simulate", "--trajectory", "kitti:07", "--frames", FRAMES, "--out", root)
    assert again.returncode == 2 and "exists already (--overwrite replaces it)" in again.stderr


def test_same_seed_same_bytes(tmp_path):
    for name in ("a", "b"):
        assert cli("simulate", "--trajectory", "kitti:07", "--frames", FRAMES, "--seed", "3", "--out", tmp_path / name).returncode == 0
    assert cli("simulate", "--trajectory", "kitti:07", "--frames", FRAMES, "--seed", "4", "--out", tmp_path / "c").returncode == 0
    assert _digest(tmp_path / "a") == _digest(tmp_path / "b") != _digest(tmp_path / "c")


@pytest.mark.parametrize("fmt, produced", [("mcap", "loop.mcap"), ("bag1", "loop.bag"), ("bag2", "loop")])
def test_ros_formats_read_back(tmp_path, fmt, produced):
    from rosbags.highlevel import AnyReader

    done = cli("simulate", "--trajectory", "loop", "--frames", "0:3", "--format", fmt, "--out", tmp_path)
    assert done.returncode == 0, done.stderr
    path = tmp_path / produced
    with AnyReader([path]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics["/velodyne_points"] == "sensor_msgs/msg/PointCloud2"
        assert topics["/ground_truth/pose"] == "geometry_msgs/msg/PoseStamped"
        clouds = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/velodyne_points"]
    assert len(clouds) == 3 and clouds[0].width > 60_000
    assert {f.name for f in clouds[0].fields} >= {"x", "y", "z", "intensity", "ring", "time"}
    if fmt == "mcap":
        from mcap_ros2.reader import read_ros2_messages

        decoded = [m for m in read_ros2_messages(str(path)) if m.channel.topic == "/velodyne_points"]
        assert len(decoded) == 3 and decoded[0].ros_msg.width == clouds[0].width
    ran = cli("run", "--pipeline", "icp", "--input", path, "--out", tmp_path / "out", "--cache-dir", tmp_path / "cache")
    assert ran.returncode == 0, ran.stderr
    assert np.loadtxt(tmp_path / "out/trajectory_kitti.txt").shape == (3, 12)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--trajectory", "kitti:11"], "kitti:00 to kitti:10"),
        (["--trajectory", "spiral"], "neither kitti:NN nor a preset"),
        (["--trajectory", "loop", "--frames", "5:x"], "--frames"),
    ],
)
def test_bad_arguments_exit_2(tmp_path, args, message):
    done = cli("simulate", *args, "--out", tmp_path)
    assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr


@pytest.mark.slow
def test_demo_simulates_writes_mcap_and_reports(tmp_path):
    done = cli("demo", "--frames", "10", "--out", tmp_path / "demo", "--cache-dir", tmp_path / "cache")
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "demo/drive/loop.mcap").is_file()
    assert "outputs in" in done.stdout and "ATE RMSE" in done.stdout
    manifest = json.loads((tmp_path / "demo/run/manifest.json").read_text())
    assert manifest["frames"] == 10 and manifest["gt_topic"] == "/ground_truth/pose"


@pytest.mark.parametrize("fmt, out", [("mcap", "drive.mcap"), ("bag1", "logs/night.bag")])
def test_out_naming_the_file_writes_that_file(tmp_path, fmt, out):
    done = cli("simulate", "--trajectory", "loop", "--frames", "0:2", "--format", fmt, "--out", tmp_path / out)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / out).is_file(), sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*"))
    assert f"--input {tmp_path / out}" in done.stdout


def test_labels_are_written_as_semantic_kitti_per_point(tmp_path):
    from inaf_batch.sim.drive import DriveConfig, SimulatedDrive
    from inaf_batch.sim.layout import SEMANTIC_KITTI, SceneConfig

    root = tmp_path / "kitti"
    done = cli("simulate", "--trajectory", "kitti:07", "--frames", FRAMES, "--seed", "1", "--labels", "--out", root)
    assert done.returncode == 0, done.stderr
    bins = sorted((root / "sequences/07/velodyne").glob("*.bin"))
    label_files = sorted((root / "sequences/07/labels").glob("*.label"))
    assert [p.stem for p in label_files] == [p.stem for p in bins]
    drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(20, 23), seed=1, scene=SceneConfig(kind="urban", seed=1)))
    for path, bin_path, scan in zip(label_files, bins, drive.scans()):
        labels = np.fromfile(path, dtype="<u4")
        assert labels.size == np.fromfile(bin_path, dtype="<f4").size // 4  # one label per point, in the points' order
        assert np.array_equal(labels, SEMANTIC_KITTI[scan.label])
        classes, counts = np.unique(labels & 0xFFFF, return_counts=True)
        assert classes[counts.argmax()] == 40  # road
    plain = cli("simulate", "--trajectory", "kitti:04", "--frames", FRAMES, "--seed", "1", "--out", root)
    assert plain.returncode == 0 and not (root / "sequences/04/labels").exists()
    refused = cli("simulate", "--trajectory", "loop", "--frames", "0:2", "--format", "mcap", "--labels", "--out", tmp_path / "m")
    assert refused.returncode == 2 and "--labels" in refused.stderr and len(refused.stderr.strip().splitlines()) == 1
