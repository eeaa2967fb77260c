"""Safety: whatever topic and frame names a log carries (``../../evil``, absolute paths, odd
characters, a line break), a run writes only under --out and the cache, and its outputs carry the
names as data; a checkpoint that would run code is refused without running it; the same input
and config give the same bytes in another --out with another cache."""

from __future__ import annotations

import json
import os
import pickle
import shlex
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from inaf_batch.cli import main
from inaf_batch.geometry.se3 import kitti_lines_to_poses, orthonormalize
from inaf_batch.io.drive import DriveScan
from inaf_batch.io.ros_logs import write_mcap
from inaf_batch.sources.kitti import estimate_sweep_channels, read_calib

from .conftest import REAL_KITTI
from .faults import outputs

SEQ = REAL_KITTI / "sequences" / "00"
LIDAR_TOPIC = "/../../evil/velodyne points ✓ %s {0} $HOME"
POSE_TOPIC = "/../../../tmp/evil/ground truth"
TF_TOPIC = "/tf/../../evil"
SENSOR_FRAME = "../../evil_sensor; rm -rf ~"
WORLD_FRAME = "/abs/path/../../evil world\tand a\nline break"


@pytest.fixture(scope="module")
def evil_log(tmp_path_factory) -> Path:
    """Four real KITTI scans (every 6th point) with their ground truth, under evil names."""
    tr = read_calib(SEQ / "calib.txt")
    lines = (REAL_KITTI / "poses/00.txt").read_text().splitlines()[:4]
    camera = kitti_lines_to_poses(np.array([[float(v) for v in line.split()] for line in lines]))
    times = [float(t) for t in (SEQ / "times.txt").read_text().split()[:4]]
    scans = []
    for i, pose in enumerate(np.linalg.inv(tr) @ camera @ tr):
        points = np.fromfile(SEQ / "velodyne" / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 4)[::6]
        pose[:3, :3] = orthonormalize(pose[:3, :3])
        scans.append(DriveScan(i, 1_317_384_506 + times[i], points, *estimate_sweep_channels(points), pose))
    path = tmp_path_factory.mktemp("log") / "evil.mcap"
    write_mcap(scans, path, lidar_topic=LIDAR_TOPIC, frame_id=SENSOR_FRAME, world_frame=WORLD_FRAME, pose_topic=POSE_TOPIC, tf_topic=TF_TOPIC)
    return path


def _run_in(cwd: Path, *args: str) -> tuple[int, str]:
    """`inaf-batch ARGS` in-process from `cwd` (relative --out and --cache-dir land in it)."""
    cwd.mkdir(parents=True, exist_ok=True)
    previous = Path.cwd()
    os.chdir(cwd)
    try:
        result = CliRunner().invoke(main, list(args), env={"INAF_DEBUG": None})
    finally:
        os.chdir(previous)
    assert result.exception is None or isinstance(result.exception, SystemExit), repr(result.exception)
    return result.exit_code, result.stderr


def _everything(root: Path) -> set[Path]:
    return set(root.rglob("*"))


def test_evil_names_write_nowhere_else_and_runs_are_deterministic(evil_log, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    base = tmp_path.parent  # this session's temporary root, which "../../" of the working folders below reaches
    before = _everything(base)
    runs = [tmp_path / "first", tmp_path / "second"]
    for cwd in runs:
        code, stderr = _run_in(cwd, "run", "--pipeline", "icp", "--input", str(evil_log), "--topic", LIDAR_TOPIC, "--out", "out", "--cache-dir", "cache")
        assert code == 0, stderr
    made = _everything(base) - before
    allowed = [cwd / "out" for cwd in runs] + [cwd / "cache" for cwd in runs]
    assert all(any(p == a or a in p.parents for a in allowed) for p in made - set(runs)), sorted(map(str, made))
    assert not any("evil" in p.name for p in made) and not Path("/abs").exists() and not Path("/tmp/evil").exists()

    first, second = (cwd / "out" for cwd in runs)
    assert outputs(first) == outputs(second)  # another --out, another cache: the same bytes
    with open(first / "result.mcap", "rb") as stream:
        messages = [(channel.topic, msg) for _, channel, _, msg in make_reader(stream, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert {topic for topic, _ in messages} == {"/inaf/odometry", "/tf"}
    poses = [msg for topic, msg in messages if topic == "/inaf/odometry"]
    transforms = [t for topic, msg in messages if topic == "/tf" for t in msg.transforms]
    assert len(poses) == 4 and {p.header.frame_id for p in poses} == {"map"}
    assert {t.child_frame_id for t in transforms} == {"inaf_" + WORLD_FRAME.lstrip("/")}  # the name as data, whole

    manifest = json.loads((first / "manifest.json").read_text())
    assert manifest["topic"] == LIDAR_TOPIC and manifest["gt_topic"] == POSE_TOPIC
    assert manifest["trajectory_frame"] == WORLD_FRAME.lstrip("/")


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {shlex.quote(str(self.marker))}",))


def test_a_checkpoint_that_would_run_code_is_refused_unrun(evil_log, tmp_path):
    import torch

    marker = tmp_path / "payload_ran"
    pickled, zipped = tmp_path / "pickled.pt", tmp_path / "zipped.pt"
    pickled.write_bytes(pickle.dumps({"format": "inaf-batch-checkpoint", "version": 1, "state": _RunsCode(marker)}, protocol=2))
    torch.save({"format": "inaf-batch-checkpoint", "version": 1, "state": _RunsCode(marker)}, zipped)
    for checkpoint in (pickled, zipped):
        code, stderr = _run_in(tmp_path / checkpoint.stem, "run", "--pipeline", "icp", "--input", str(evil_log), "--topic", LIDAR_TOPIC, "--pipeline", "icp_qe",
                               "--set", f'fusion.weights="{checkpoint}"', "--out", "out", "--cache-dir", "cache")
        assert code == 2 and len(stderr.splitlines()) == 1 and stderr.startswith(f"inaf-batch: error: {checkpoint}"), stderr
        assert not (tmp_path / checkpoint.stem / "out").exists()
    assert not marker.exists()
