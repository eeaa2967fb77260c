"""Deskewing from the scans' own timing, not from a fixed 10 Hz: a 20 Hz sensor (0.05 s sweeps 0.05 s
apart) registers as well as the 10 Hz one over the same stretch of road, and a dropped frame (two
scans 0.2 s apart) leaves the frames after it registered as well as the rest, on arrays and through
a real MCAP, ingest and the stages.

The old behaviour (every scan 0.1 s after the last) is the odometry fed stamps 0.1 s apart: the
same velocity, motion / 0.1 s, and the same prediction, the last motion as is."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import inaf_batch
from inaf_batch.geometry import se3
from inaf_batch.registration.deskew import DeskewingOdometry
from inaf_batch.registration.icp import ScanToMapOdometry
from inaf_batch.sim.drive import DriveConfig, SimulatedDrive
from inaf_batch.sim.sensor import Hdl64Config
from inaf_batch.io.ros_logs import write_mcap
from inaf_batch.simulate import ROS_EPOCH_S

# KITTI 07 from 12.0 to 14.5 s: a 30 deg/s turn at 4.7 m/s, where the sweep matters most
START_S, STOP_S, DROPPED = 12.0, 14.5, 132


def _drive(rate_hz: float) -> SimulatedDrive:
    frames = (int(round(START_S * rate_hz)), int(round(STOP_S * rate_hz)))
    return SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=frames, sensor=Hdl64Config(azimuth_steps=1000, rate_hz=rate_hz)))


@pytest.fixture(scope="module")
def scans_10hz():
    drive = _drive(10.0)
    return drive, [drive.scan(int(f)) for f in drive.frames]


@pytest.fixture(scope="module")
def scans_20hz():
    drive = _drive(20.0)
    return [drive.scan(int(f)) for f in drive.frames]


@pytest.fixture(scope="module")
def with_a_gap(scans_10hz):
    """The 10 Hz drive without one scan: the next comes 0.2 s after the one before it."""
    return [s for s in scans_10hz[1] if s.frame != DROPPED]


def _register(scans, stamps) -> tuple[np.ndarray, list[float]]:
    """Poses and the adaptive threshold's sigma after each frame."""
    odometry = DeskewingOdometry()
    poses, sigmas = [], []
    for scan, stamp in zip(scans, stamps):
        poses.append(odometry.register_frame(scan.points[:, :3], scan.point_time, stamp).pose)
        sigmas.append(odometry.odometry.threshold.sigma)
    return np.stack(poses), sigmas


def _stamps(scans) -> np.ndarray:
    return np.array([s.stamp for s in scans])


def _ate(poses: np.ndarray, scans) -> float:
    truth = se3.inverse(scans[0].pose) @ np.stack([s.pose for s in scans])
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


def _pair_errors(relatives: np.ndarray, scans) -> tuple[np.ndarray, np.ndarray]:
    """Per pair (m, deg) of estimated T_{t-1,t} (N-1 of them) against the truth."""
    truth = se3.relative_poses(np.stack([s.pose for s in scans]))[1:]
    error = se3.inverse(truth) @ relatives
    return np.linalg.norm(error[:, :3, 3], axis=1), np.degrees(se3.rotation_angle(error[:, :3, :3]))


def test_the_drive_comes_at_the_sensors_rate(scans_20hz):
    assert np.allclose(np.diff(_stamps(scans_20hz)), 0.05)
    assert np.ptp(scans_20hz[0].point_time) == pytest.approx(0.05, abs=1e-3)


def test_a_20_hz_sensor_registers_as_well_as_a_10_hz_one(scans_10hz, scans_20hz):
    ate_10 = _ate(_register(scans_10hz[1], _stamps(scans_10hz[1]))[0], scans_10hz[1])
    ate_20 = _ate(_register(scans_20hz, _stamps(scans_20hz))[0], scans_20hz)
    # the old 0.1 s assumption: half the velocity, half of each 20 Hz sweep's smear left in
    ate_old = _ate(_register(scans_20hz, 0.1 * np.arange(len(scans_20hz)))[0], scans_20hz)
    bar = 1.1 * ate_10  # measured: 10 Hz 2.5 cm, 20 Hz 1.6 cm, 20 Hz as if 10 Hz 3.9 cm
    assert ate_20 < bar, (ate_20, ate_10)
    assert ate_old > bar, (ate_old, ate_10)


def _around_the_gap(scans) -> list[int]:
    """The pair across the gap and the one after it (indices into the N-1 pairs)."""
    gap = int(np.argmax(np.diff(_stamps(scans))))
    return [gap, gap + 1]


def test_the_frames_after_a_dropped_frame_register_as_well_as_the_rest(with_a_gap):
    pairs = _around_the_gap(with_a_gap)
    assert np.diff(_stamps(with_a_gap))[pairs[0]] == pytest.approx(0.2)
    poses, sigmas = _register(with_a_gap, _stamps(with_a_gap))
    meters, degrees = _pair_errors(se3.relative_poses(poses)[1:], with_a_gap)
    # measured: 2.5 / 4.0 cm, 0.08 / 0.09 deg (the worst pair elsewhere 3.7 cm); the old
    # behaviour deskews the scan after those with the gap's 0.2 s motion as if it took 0.1 s: 22 cm, 0.65 deg
    assert meters[pairs].max() < 0.06 and degrees[pairs].max() < 0.25, (meters[pairs], degrees[pairs])
    old_meters, old_degrees = _pair_errors(se3.relative_poses(_register(with_a_gap, 0.1 * np.arange(len(with_a_gap)))[0])[1:], with_a_gap)
    assert old_meters[pairs].max() > 0.12 and old_degrees[pairs].max() > 0.4
    # predicted twice the last motion, the frame across the gap leaves the adaptive threshold as it
    # was; predicted with the last motion as is, its 0.5 m miss doubled sigma (0.92 -> 1.93 m) for good
    assert sigmas[pairs[0] + 1] < 1.1 * sigmas[pairs[0]], sigmas


@pytest.fixture(scope="module")
def gap_run(with_a_gap, tmp_path_factory):
    """The drive with the gap as the MCAP a driver would record, through the icp pipeline."""
    tmp = tmp_path_factory.mktemp("gap")
    path = tmp / "gap.mcap"
    write_mcap((dataclasses.replace(s, stamp=s.stamp + ROS_EPOCH_S) for s in with_a_gap), path)
    return inaf_batch.run(path, pipeline="icp", out=tmp / "out", cache_dir=tmp / "cache"), tmp / "cache"


def test_a_dropped_frame_through_the_mcap_source_and_the_stages(gap_run, with_a_gap, scans_10hz):
    from inaf_batch.engine.cache import CacheStore
    from inaf_batch.stages.deskewed_scans import iter_deskewed_points
    from inaf_batch.engine.tables import poses_column

    result, cache = gap_run
    store = CacheStore(cache)
    keys = {r.name: r.key for r in result.records}
    relatives = poses_column(store.lookup("icp_qe", keys["icp_qe"]).read_table(columns=["relative"]), "relative")
    meters, degrees = _pair_errors(relatives[1:], with_a_gap)
    pairs = _around_the_gap(with_a_gap)
    assert meters[pairs].max() < 0.06 and degrees[pairs].max() < 0.25, (meters[pairs], degrees[pairs])
    assert meters.max() < 0.06, meters
    # the stages that deskew by the odometry's poses afterwards (loops, map_scans) divide by the
    # stamps too: with the true poses, every scan lands where the true motion during its sweep puts
    # it (measured: median 1-5 mm; the scan after the gap as if 0.1 s: 13 cm, as bad as no deskewing)
    drive = scans_10hz[0]
    truth = np.stack([s.pose for s in with_a_gap])
    ingest = store.lookup("ingest", keys["ingest"])
    for scan, (_, _, points, _) in zip(with_a_gap, iter_deskewed_points(ingest, truth)):
        exact = drive.motion_compensated(scan).points[:, :3]
        assert np.median(np.linalg.norm(points - exact, axis=1)) < 0.01, scan.frame


def test_the_prediction_scales_with_the_time_since_the_last_scan():
    odometry = ScanToMapOdometry()
    motion = se3.se3_exp(np.array([0.0, 0.0, 0.05, 1.0, 0.0, 0.0]))
    odometry.last_pose, odometry.last_delta, odometry.last_dt = se3.se3_exp(np.full(6, 0.1)), motion, 0.1
    assert np.allclose(odometry.predict(0.2), odometry.last_pose @ motion @ motion)
    assert np.allclose(odometry.predict(0.1), odometry.last_pose @ motion)
    assert np.array_equal(odometry.predict(), odometry.last_pose @ motion)  # no stamps: the last motion as is
