"""The installed console script end to end on real KITTI scans: what a user types, exit codes and
one-line errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

BIN = Path(sys.executable).parent / "inaf-batch"


def cli(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    command = [str(BIN)] if BIN.exists() else [sys.executable, "-m", "inaf_batch.cli"]
    return subprocess.run([*command, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)


@pytest.fixture
def run_dir(kitti_copy, tmp_path):
    root = kitti_copy(5)
    return root, tmp_path / "out", tmp_path / "cache"


def test_run_writes_every_output(run_dir):
    root, out, cache = run_dir
    done = cli("run", "--pipeline", "icp", "--input", root, "--sequence", "00", "--out", out, "--cache-dir", cache)
    assert done.returncode == 0, done.stderr
    assert "ATE RMSE" in done.stdout
    for name in ["trajectory_kitti.txt", "trajectory_tum.txt", "trajectory.parquet", "manifest.json", "metrics.json", "metrics.md", "trajectory.png"]:
        assert (out / name).is_file(), name
    kitti = np.loadtxt(out / "trajectory_kitti.txt")
    tum = np.loadtxt(out / "trajectory_tum.txt")
    assert kitti.shape == (5, 12) and tum.shape == (5, 8)
    assert np.allclose(kitti[:, [3, 7, 11]], tum[:, 1:4])
    assert (out / "trajectory.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= {"t_err_pct", "r_err_deg_per_100m", "ate_rmse_m", "rpe_trans_m", "rpe_rot_deg", "frames", "path_length_m", "fps", "per_length"}
    assert metrics["fps"] > 0


def test_result_mcap_reads_back_with_rosbags(run_dir):
    from rosbags.highlevel import AnyReader

    root, out, cache = run_dir
    assert cli("run", "--pipeline", "icp", "--input", root, "--sequence", "00", "--out", out, "--cache-dir", cache).returncode == 0
    kitti = np.loadtxt(out / "trajectory_kitti.txt").reshape(-1, 3, 4)
    with AnyReader([out / "result.mcap"]) as reader:
        topics = {c.topic: c.msgtype for c in reader.connections}
        assert topics == {"/inaf/odometry": "geometry_msgs/msg/PoseStamped", "/tf": "tf2_msgs/msg/TFMessage"}
        poses = [reader.deserialize(raw, c.msgtype) for c, _, raw in reader.messages() if c.topic == "/inaf/odometry"]
    assert len(poses) == 5
    positions = np.array([[p.pose.position.x, p.pose.position.y, p.pose.position.z] for p in poses])
    assert np.allclose(positions, kitti[:, :, 3], atol=1e-9)


def test_stages_shows_plan_and_cache_state(run_dir):
    root, out, cache = run_dir
    before = cli("stages", "--pipeline", "icp", "--input", root / "sequences" / "00", "--cache-dir", cache)
    assert before.returncode == 0 and before.stdout.count("to compute") == 4
    cli("run", "--pipeline", "icp", "--input", root / "sequences" / "00", "--out", out, "--cache-dir", cache)
    after = cli("stages", "--pipeline", "icp", "--input", root / "sequences" / "00", "--cache-dir", cache)
    assert after.stdout.count("cached") == 4
    changed = cli("stages", "--pipeline", "icp", "--input", root / "sequences" / "00", "--cache-dir", cache, "--set", "icp_qe.voxel_size=0.9")
    lines = {line.split()[0]: line for line in changed.stdout.splitlines()[1:]}
    assert "cached" in lines["ingest"] and "to compute" in lines["icp_qe"] and "to compute" in lines["metrics"]


def test_cache_ls_verify_gc(run_dir):
    root, out, cache = run_dir
    cli("run", "--pipeline", "icp", "--input", root, "--sequence", "00", "--out", out, "--cache-dir", cache)
    listing = cli("cache", "ls", "--cache-dir", cache)
    assert listing.returncode == 0 and listing.stdout.count(" rows ") == 4
    assert cli("cache", "verify", "--cache-dir", cache).returncode == 0
    table = next((cache / "odometry").glob("*/table.parquet"))
    table.write_bytes(table.read_bytes()[:-1] + b"\x00")
    damaged = cli("cache", "verify", "--cache-dir", cache)
    assert damaged.returncode == 1 and "odometry" in damaged.stdout
    (cache / "ingest" / ".tmp-deadbeef-999999-00000000").mkdir()
    swept = cli("cache", "gc", "--cache-dir", cache)
    assert swept.returncode == 0 and ".tmp-deadbeef" in swept.stdout
    assert cli("cache", "verify", "--cache-dir", cache).returncode == 0


def test_eval_matches_the_run(run_dir, tmp_path):
    root, out, cache = run_dir
    cli("run", "--pipeline", "icp", "--input", root, "--sequence", "00", "--out", out, "--cache-dir", cache)
    report = tmp_path / "eval.json"
    done = cli("eval", "--gt", root / "poses" / "00.txt", "--est", out / "trajectory_kitti.txt", "--json", report)
    assert done.returncode == 0, done.stderr
    ours = json.loads(report.read_text())
    run_metrics = json.loads((out / "metrics.json").read_text())
    assert ours["ate_rmse_m"] == pytest.approx(run_metrics["ate_rmse_m"], rel=1e-9)


@pytest.mark.parametrize(
    "args, message",
    [
        (["run", "--pipeline", "icp", "--input", "{root}/nowhere"], "nowhere: no such file or folder"),
        (["run", "--pipeline", "icp", "--input", "{root}", "--sequence", "42"], "sequences/42: no such sequence"),
        (["run", "--pipeline", "icp", "--input", "{root}", "--sequence", "00", "--pipeline", "nope"], "nope.toml: no such pipeline"),
        (["run", "--pipeline", "icp", "--input", "{root}", "--sequence", "00", "--set", "icp_qe.nonsense=1"], "unknown key icp_qe.nonsense"),
        (["run", "--pipeline", "icp", "--input", "{root}", "--sequence", "00", "--set", "nostage.key=1"], "no stage 'nostage'"),
        (["run", "--pipeline", "icp", "--input", "{root}", "--sequence", "00", "--frames", "a:b"], "--frames"),
        (["run", "--pipeline", "icp", "--input", "{root}", "--sequence", "00", "--force", "backend"], "stage 'backend': is not in this pipeline"),
        (["eval", "--gt", "{root}/poses/00.txt", "--est", "{root}/sequences/00/times.txt"], "times.txt:1:"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(run_dir, args, message):
    root, out, cache = run_dir
    done = cli(*[a.format(root=root) for a in args], cwd=out.parent)
    assert done.returncode == 2, (done.returncode, done.stderr)
    assert message in done.stderr
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_a_pipeline_name_is_not_shadowed_by_a_folder_of_that_name(run_dir, tmp_path):
    root, out, cache = run_dir
    (tmp_path / "icp").mkdir()  # e.g. left by an earlier --out icp
    done = cli("stages", "--pipeline", "icp", "--input", root, "--sequence", "00", "--cache-dir", cache, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    (tmp_path / "mine.toml").write_text('[pipeline]\nstages = ["ingest", "icp_qe", "odometry"]\n')
    by_path = cli("stages", "--pipeline", "mine.toml", "--input", root, "--sequence", "00", "--cache-dir", cache, cwd=tmp_path)
    assert by_path.returncode == 0 and "metrics" not in by_path.stdout, by_path.stderr


def test_a_truncated_scan_fails_cleanly_and_keeps_the_cache(run_dir):
    root, out, cache = run_dir
    assert cli("run", "--pipeline", "icp", "--input", root, "--sequence", "00", "--out", out, "--cache-dir", cache, "--until", "ingest").returncode == 0
    extra = root / "sequences/00/velodyne/000005.bin"
    shutil.copy(root / "sequences/00/velodyne/000004.bin", extra)
    extra.write_bytes(extra.read_bytes()[:-3])
    with (root / "sequences/00/times.txt").open("a") as handle:
        handle.write("0.6\n")
    with (root / "poses/00.txt").open("a") as handle:
        handle.write((root / "poses/00.txt").read_text().splitlines()[-1] + "\n")
    done = cli("run", "--pipeline", "icp", "--input", root, "--sequence", "00", "--out", out, "--cache-dir", cache)
    assert done.returncode == 2 and "000005.bin: size" in done.stderr and "Traceback" not in done.stderr
    assert len(list((cache / "ingest").glob("*/manifest.json"))) == 1
    assert not list((cache / "ingest").glob(".tmp-*"))


def test_help_tells_every_command():
    done = cli("--help")
    assert done.returncode == 0
    for command in ["run", "stages", "cache", "eval"]:
        assert command in done.stdout


def test_eval_agrees_with_the_devkit_on_real_ground_truth(tmp_path):
    """`inaf-batch eval` on real KITTI 04 ground truth with injected drift against the literal
    devkit transcription in test_kitti_metric."""
    from inaf_batch.io.trajectories import write_kitti
    from tests.test_kitti_metric import devkit_calc_sequence_errors, devkit_save_stats, inject_drift, load_gt

    gt = load_gt("04")
    est = inject_drift(gt, yaw_per_frame=2e-4, scale=0.02, seed=7)
    write_kitti(tmp_path / "est.txt", est)
    done = cli("eval", "--gt", Path(__file__).parent.parent / "inaf_batch/data/kitti_gt_poses/04.txt", "--est", tmp_path / "est.txt", "--json", tmp_path / "m.json")
    assert done.returncode == 0, done.stderr
    ours = json.loads((tmp_path / "m.json").read_text())
    t_err, r_err = devkit_save_stats(devkit_calc_sequence_errors(gt, est))
    assert ours["t_err_pct"] == pytest.approx(t_err * 100, rel=1e-6)
    assert ours["r_err_deg_per_100m"] == pytest.approx(r_err * 180 / np.pi * 100, rel=1e-6)
    assert ours["t_err_pct"] > 1.0
