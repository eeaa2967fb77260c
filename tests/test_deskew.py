"""Undoing the rolling sweep: exact against per-point SE(3) exponentials of the velocity; a drive
that starts at speed registers its first frames as well as the rest; and on a simulated MCAP drive
with per-point times, deskewing (the default) lowers the error in a fast turn. Other scan rates and
dropped frames: test_deskew_timing.py."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inaf_batch
from inaf_batch.geometry import se3
from inaf_batch.registration.deskew import DeskewingOdometry, constant_velocity, deskew, sweep_motions
from inaf_batch.registration.icp import ScanToMapOdometry
from inaf_batch.sim.drive import DriveConfig, SimulatedDrive
from inaf_batch.sim.sensor import Hdl64Config
from inaf_batch.simulate import simulate


def test_deskew_is_the_interpolated_pose_of_each_point():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=20.0, size=(500, 3))
    times = rng.uniform(-0.05, 0.05, size=500)
    velocity = np.array([0.2, -0.1, 0.8, 12.0, 1.0, -0.5])  # rad/s, m/s
    out = deskew(points, times, velocity)
    for i in range(0, 500, 25):
        pose = se3.se3_exp(times[i] * velocity)
        assert np.allclose(out[i], pose[:3, :3] @ points[i] + pose[:3, 3], atol=1e-12)
    assert np.allclose(deskew(points, times, np.zeros(6)), points)
    assert np.allclose(deskew(points, np.zeros(500), velocity), points)


def test_the_velocity_is_the_motion_over_the_time_between_the_stamps():
    motion = se3.se3_exp(np.array([0.02, -0.01, 0.08, 1.2, 0.1, -0.05]))
    times = np.linspace(-0.05, 0.05, 11)
    assert np.allclose(constant_velocity(motion, 0.2, times), se3.se3_log(motion) / 0.2)  # a dropped frame
    # no usable interval (no stamps, or one that does not increase): the sweep's own span stands in
    assert np.allclose(constant_velocity(motion, None, times), se3.se3_log(motion) / 0.1)
    assert np.allclose(constant_velocity(motion, 0.0, 0.5 * times), se3.se3_log(motion) / 0.05)
    assert np.array_equal(constant_velocity(motion, None, np.zeros(5)), np.zeros(6))


def test_sweep_motions_give_the_first_scan_the_second_ones_motion():
    poses = np.stack([se3.se3_exp(np.array([0, 0, 0.01 * k, 0.9 * k, 0, 0])) for k in range(4)])
    stamps = np.array([0.0, 0.05, 0.15, 0.2])  # 20 Hz with a dropped frame
    motions, intervals = sweep_motions(poses, stamps)
    assert np.allclose(motions[1:], se3.inverse(poses[:-1]) @ poses[1:])
    assert np.allclose(motions[0], motions[1])
    assert np.allclose(intervals, [0.05, 0.05, 0.1, 0.05])
    single, interval = sweep_motions(poses[:1], stamps[:1])
    assert np.allclose(single, np.eye(4)) and np.isnan(interval).all()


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
    with_bootstrap = np.stack([bootstrapped.register_frame(s.points[:, :3], s.point_time, s.stamp).pose for s in scans])
    plain, without = ScanToMapOdometry(), []
    for k, s in enumerate(scans):  # deskewed by the last motion, the first scan left as captured
        velocity = constant_velocity(plain.last_delta, plain.last_dt, s.point_time)
        without.append(plain.register_frame(deskew(s.points[:, :3], s.point_time, velocity) if k else s.points[:, :3], s.stamp).pose)
    assert np.abs(_forward_errors(with_bootstrap, truth)).max() < 0.02
    assert np.abs(_forward_errors(np.stack(without), truth)).max() > 0.1  # the failure the bootstrap removes


@pytest.fixture(scope="module")
def drive_from_standstill(tmp_path_factory):
    """KITTI 07's start (standstill, then up to about 8 m/s), simulated with per-point times; 60
    frames and 1,000 columns a turn show the drift as well as 120 frames of 2,000 (0.26 of it
    left with deskewing, against 0.29) in less than half the time."""
    out = tmp_path_factory.mktemp("drive")
    return simulate("kitti:07", out, frames="0:60", fmt="mcap", seed=0, sensor=Hdl64Config(azimuth_steps=1000)).path


def _ate(path, tmp, deskewed: bool) -> float:
    name = "on" if deskewed else "off"
    inaf_batch.run(path, pipeline="icp", out=tmp / name, cache_dir=tmp / "cache", overrides=[f"ingest.deskew={str(deskewed).lower()}"])
    return json.loads((tmp / name / "metrics.json").read_text())["ate_rmse_m"]


@pytest.mark.slow
def test_deskewing_lowers_the_drift(drive_from_standstill, tmp_path):
    on = _ate(drive_from_standstill, tmp_path, True)
    off = _ate(drive_from_standstill, tmp_path, False)
    assert on < 0.6 * off, (on, off)
