"""Undoing the rolling sweep: exact against per-point SE(3) exponentials; a drive that starts at
speed registers its first frames as well as the rest; and on a simulated MCAP drive with per-point
times, deskewing (the default) lowers the error in a fast turn."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inaf_batch
from inaf_batch.geometry import se3
from inaf_batch.registration.deskew import DeskewingOdometry, deskew, sweep_motions
from inaf_batch.registration.icp import ScanToMapOdometry
from inaf_batch.sim.drive import DriveConfig, SimulatedDrive
from inaf_batch.sim.sensor import Hdl64Config
from inaf_batch.simulate import simulate


def test_deskew_is_the_interpolated_pose_of_each_point():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=20.0, size=(500, 3))
    times = rng.uniform(-0.05, 0.05, size=500)
    motion = se3.se3_exp(np.array([0.02, -0.01, 0.08, 1.2, 0.1, -0.05]))
    out = deskew(points, times, motion)
    for i in range(0, 500, 25):
        pose = se3.se3_exp(times[i] / 0.1 * se3.se3_log(motion))
        assert np.allclose(out[i], pose[:3, :3] @ points[i] + pose[:3, 3], atol=1e-12)
    assert np.allclose(deskew(points, times, np.eye(4)), points)
    assert np.allclose(deskew(points, np.zeros(500), motion), points)


def test_sweep_motions_give_the_first_scan_the_second_ones_motion():
    poses = np.stack([se3.se3_exp(np.array([0, 0, 0.01 * k, 0.9 * k, 0, 0])) for k in range(4)])
    motions = sweep_motions(poses)
    assert np.allclose(motions[1:], se3.inverse(poses[:-1]) @ poses[1:])
    assert np.allclose(motions[0], motions[1])
    assert np.allclose(sweep_motions(poses[:1]), np.eye(4))


def _forward_errors(poses: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-pair forward error (m) of estimated against true relative poses."""
    estimated, true = se3.inverse(poses[:-1]) @ poses[1:], se3.inverse(truth[:-1]) @ truth[1:]
    return (se3.inverse(true) @ estimated)[:, 0, 3]


def test_a_drive_that_starts_at_speed_registers_its_first_frames():
    """The demo loop starts at 9 m/s: the first scan, smeared by its sweep, would stay in the
    local map and pull the next frames' ICP forward by about 0.27 m, unless it is deskewed again
    once the second scan gives the first motion."""
    drive = SimulatedDrive(DriveConfig(trajectory="loop", frames=(0, 300), sensor=Hdl64Config(azimuth_steps=1000)))
    scans = [drive.scan(f) for f in range(6)]
    truth = np.stack([s.pose for s in scans])
    bootstrapped = DeskewingOdometry()
    with_bootstrap = np.stack([bootstrapped.register_frame(s.points[:, :3], s.point_time).pose for s in scans])
    plain, without = ScanToMapOdometry(), []
    for k, s in enumerate(scans):  # deskewed by the last motion, the first scan left as captured
        without.append(plain.register_frame(deskew(s.points[:, :3], s.point_time, plain.last_delta) if k else s.points[:, :3]).pose)
    assert np.abs(_forward_errors(with_bootstrap, truth)).max() < 0.02
    assert np.abs(_forward_errors(np.stack(without), truth)).max() > 0.1  # the failure the bootstrap removes


@pytest.fixture(scope="module")
def drive_from_standstill(tmp_path_factory):
    """KITTI 07's start (standstill, then up to about 8 m/s), simulated with per-point times."""
    out = tmp_path_factory.mktemp("drive")
    return simulate("kitti:07", out, frames="0:120", fmt="mcap", seed=0).path


def _ate(path, tmp, deskewed: bool) -> float:
    name = "on" if deskewed else "off"
    inaf_batch.run(path, pipeline="icp", out=tmp / name, cache_dir=tmp / "cache", overrides=[f"ingest.deskew={str(deskewed).lower()}"])
    return json.loads((tmp / name / "metrics.json").read_text())["ate_rmse_m"]


def test_deskewing_lowers_the_drift(drive_from_standstill, tmp_path):
    on = _ate(drive_from_standstill, tmp_path, True)
    off = _ate(drive_from_standstill, tmp_path, False)
    assert on < 0.6 * off, (on, off)
