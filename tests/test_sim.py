"""Tests of the built-in LiDAR drive simulator (inaf_batch.sim).

Most use short stretches of the real KITTI 07 ground truth (frames 100..110: ~8 m/s, so the
rolling sweep matters) in the default urban scene.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from inaf_batch.geometry import se3
from inaf_batch.sim import (
    HDL64_ELEVATIONS_DEG,
    KITTI_TR,
    PRESETS,
    SCENE_KINDS,
    DriveConfig,
    Hdl64Config,
    Label,
    Scene,
    SceneConfig,
    SimulatedDrive,
    Trajectory,
    kitti,
    parse,
    preset,
)
from inaf_batch.sim.trajectory import _DATA

# exact geometry: no random noise and none of the calibration and timing errors either
NOISE_FREE = Hdl64Config(range_noise_m=0.0, beam_divergence=0.0, vegetation_depth_m=0.0,
                         vertical_offset_deg=0.0, laser_range_offset_m=(0.0, 0.0), sweep_period_jitter=0.0)


# ----------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def drive07() -> SimulatedDrive:
    return SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(100, 110), seed=1))


@pytest.fixture(scope="module")
def noise_free07() -> SimulatedDrive:
    return SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(100, 110), seed=1, sensor=NOISE_FREE))


def _world(scan, traj: Trajectory, deskew: bool) -> np.ndarray:
    """Scan points in the world frame: each at its own time (deskew) or all at the stamp."""
    p = scan.xyz.astype(np.float64)
    if deskew:
        T = traj.interpolate(scan.stamp + scan.point_time.astype(np.float64))
        return np.einsum("nij,nj->ni", T[:, :3, :3], p) + T[:, :3, 3]
    return p @ scan.pose[:3, :3].T + scan.pose[:3, 3]


def _point_to_plane(reference: np.ndarray, query: np.ndarray, k: int = 10, radius: float = 0.5) -> np.ndarray:
    """|distance| of query points to the local planes of the reference (planar patches only)."""
    tree = cKDTree(reference)
    d, idx = tree.query(query, k=k)
    ok = d[:, -1] < radius
    nb = reference[idx[ok]]
    mu = nb.mean(axis=1)
    X = nb - mu[:, None]
    w, v = np.linalg.eigh(np.einsum("nki,nkj->nij", X, X))
    planar = w[:, 0] < 0.01 * w[:, 1]
    return np.abs(np.einsum("ni,ni->n", query[ok] - mu, v[:, :, 0]))[planar]


def _static(scan, max_range: float = 40.0) -> np.ndarray:
    r = np.linalg.norm(scan.xyz, axis=1)
    return (~scan.dynamic) & (scan.label != Label.VEGETATION) & (r < max_range)


# ----------------------------------------------------------------------------- trajectories
def test_kitti_ground_truth_round_trip():
    traj = kitti("07")
    assert len(traj) == 1101
    C = se3.kitti_lines_to_poses(np.loadtxt(_DATA / "07.txt"))
    assert np.abs(KITTI_TR @ traj.poses @ np.linalg.inv(KITTI_TR) - C).max() < 1e-9
    assert np.allclose(traj.poses[0], np.eye(4), atol=1e-6)  # the LiDAR frame 0 is the world
    assert np.allclose(np.diff(traj.stamps), 0.1)
    part = parse("kitti:07", (100, 150), seed=5)
    assert list(part.frames) == list(range(100, 150))
    assert part.stamps[0] == pytest.approx(10.0)
    assert np.array_equal(part.poses, traj.poses[100:150])
    # 00 has its own stamps
    assert kitti("00", 0, 3).stamps[1] == pytest.approx(0.1037359)
    with pytest.raises(ValueError):
        parse("kitti:11", (0, None), 0)
    with pytest.raises(ValueError):
        parse("nowhere", (0, 10), 0)


@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_plausible_drives(name):
    traj = preset(name, 600, seed=2)
    assert len(traj) == 600 and np.all(np.diff(traj.stamps) > 0)
    v = traj.speeds()
    acc = np.diff(v) / 0.1
    yaw = np.unwrap(np.arctan2(traj.poses[:, 1, 0], traj.poses[:, 0, 0]))
    assert v.max() <= 15.0 and v.min() >= 0.0
    assert np.abs(acc).max() < 4.0
    assert np.abs(np.diff(yaw) / 0.1).max() < 0.8
    R = traj.poses[:, :3, :3]
    assert np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max() < 1e-9
    # heading follows the velocity (no crabbing), up stays up
    d = np.diff(traj.positions, axis=0)
    moving = v > 1.0
    cos_heading = np.einsum("ni,ni->n", d[moving] / np.linalg.norm(d[moving], axis=1)[:, None], traj.poses[:-1][moving, :3, 0])
    assert cos_heading.min() > 0.99
    assert traj.poses[:, 2, 2].min() > 0.999
    assert traj.path_length() > 250.0  # 60 s of driving
    if name in ("loop", "figure-eight"):
        assert np.abs(traj.poses[-1] - traj.poses[0]).max() < 1e-9
        assert np.linalg.norm(traj.positions[150] - traj.positions[0]) > 20.0
    if name == "figure-eight":  # it crosses itself half-way, at the same height
        assert np.linalg.norm(traj.positions[300] - traj.positions[0]) < 3.0
        assert abs(traj.positions[300, 2] - traj.positions[0, 2]) < 0.05
    if name == "stop-and-go":
        assert np.count_nonzero(v == 0.0) >= 20
        assert np.count_nonzero(v > 5.0) >= 100
    if name in ("straight", "corridor"):
        assert abs(yaw[-1] - yaw[0]) < 0.2
    assert np.array_equal(preset(name, 600, seed=2).poses, traj.poses)
    assert not np.array_equal(preset(name, 600, seed=3).poses, traj.poses)


def test_interpolate():
    traj = kitti("07", 100, 120)
    assert np.array_equal(traj.interpolate(traj.stamps), traj.poses)
    t = np.linspace(traj.stamps[0] - 0.05, traj.stamps[-1] + 0.05, 777)
    P = traj.interpolate(t)
    assert P.shape == (777, 4, 4)
    R = P[:, :3, :3]
    assert np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max() < 1e-6
    # between two frames: the rotation angle splits, translation is smooth (C1: velocity continuous)
    mid = traj.interpolate(np.array([0.5 * (traj.stamps[3] + traj.stamps[4])]))[0]
    a = se3.geodesic_angle(traj.poses[3, :3, :3].T @ mid[:3, :3])
    b = se3.geodesic_angle(mid[:3, :3].T @ traj.poses[4, :3, :3])
    assert a == pytest.approx(b, rel=1e-6)
    fine = traj.interpolate(np.arange(traj.stamps[1], traj.stamps[-2], 0.001))[:, :3, 3]
    vel = np.diff(fine, axis=0) / 0.001
    assert np.abs(np.diff(vel, axis=0)).max() < 0.05  # no velocity jumps at the knots
    # before the first stamp: extrapolated at the first segment's velocity
    before = traj.interpolate(np.array([traj.stamps[0] - 0.05]))[0, :3, 3]
    v0 = (traj.positions[1] - traj.positions[0]) / 0.1
    assert np.allclose(before, traj.positions[0] - 0.05 * v0, atol=1e-9)


# ----------------------------------------------------------------------------- determinism
def test_deterministic_and_regenerable(drive07):
    full = list(drive07.scans())
    again = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(100, 110), seed=1))
    for k in (0, 4):
        a, b = full[k], again.scan(100 + k)
        assert a.frame == b.frame == 100 + k
        for field in ("points", "point_time", "ring", "label", "dynamic", "column", "pose"):
            assert np.array_equal(getattr(a, field), getattr(b, field)), field
    lone = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(100, 110), seed=1)).scan(107)
    assert np.array_equal(lone.points, full[7].points)
    other = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(100, 110), seed=2)).scan(100)
    assert len(other) != len(full[0]) or not np.array_equal(other.points, full[0].points)
    assert not np.array_equal(full[0].points[:1000], full[1].points[:1000])
    with pytest.raises(IndexError):
        drive07.scan(99)


# ----------------------------------------------------------------------------- sensor
def test_beam_structure(drive07):
    cfg = drive07.config.sensor
    scan = drive07.scan(102)
    xyz = scan.xyz.astype(np.float64)
    el = np.degrees(np.arctan2(xyz[:, 2] - cfg.emitter_height, np.hypot(xyz[:, 0], xyz[:, 1])))
    # 64 clusters in the elevation histogram, at the configured (non-uniform) angles
    s = np.sort(el)
    breaks = np.flatnonzero(np.diff(s) > 0.1)
    clusters = np.split(s, breaks + 1)
    assert len(clusters) == 64
    centres = np.array([np.median(c) for c in clusters])[::-1]
    expected = np.array(HDL64_ELEVATIONS_DEG)
    assert np.abs(centres - expected).max() < 0.01
    spacing = -np.diff(expected)
    assert 0.25 < spacing[:31].mean() < 0.4 and 0.45 < spacing[32:].mean() < 0.6  # two blocks
    assert expected[0] == pytest.approx(2.0, abs=0.1) and expected[-1] == pytest.approx(-24.9, abs=0.1)
    # ring ids: 0 is the top beam, each point on its ring's angle; ring-major order
    assert np.abs(el - expected[scan.ring]).max() < 0.01
    assert np.all(np.diff(scan.ring.astype(int)) >= 0)
    assert set(np.unique(scan.ring)) == set(range(64))
    # the sweep: clockwise from behind (tau = -0.05 s) through +x at the stamp to behind
    within = np.diff(scan.point_time[scan.ring == 10]) > 0
    assert within.all()
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    expected_az = np.pi - 2.0 * np.pi * (scan.point_time.astype(np.float64) * cfg.rate_hz + 0.5)
    diff = np.angle(np.exp(1j * (az - expected_az)))
    assert np.abs(diff).max() < 1e-3
    assert scan.point_time.min() >= -0.05 and scan.point_time.max() < 0.05
    assert np.allclose(scan.pose, drive07.trajectory.poses[2])


def test_scan_statistics_on_kitti07():
    drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(0, 1100), seed=1))
    counts = []
    for f in (150, 450, 800):
        scan = drive.scan(f)
        p = scan.points
        r = np.linalg.norm(p[:, :3], axis=1)
        counts.append(len(p))
        assert p.dtype == np.float32 and p.shape[1] == 4
        assert len(p) > 60_000
        assert 5.0 < np.median(r) < 15.0  # real HDL-64 in a city: ~10 m
        assert 20.0 < np.percentile(r, 95) < 60.0  # real: 30-38 m
        assert r.min() >= drive.config.sensor.min_range - 0.1 and r.max() <= 120.1
        assert 0.2 < p[:, 3].mean() < 0.36  # real KITTI: ~0.28-0.30
        assert p[:, 3].min() >= 0.0 and p[:, 3].max() <= 1.0
        assert 0.02 < np.mean(p[:, 3] == 0.0) < 0.25
        ground = np.isin(scan.label, [int(x) for x in (Label.ROAD, Label.LANE_MARKING, Label.SIDEWALK, Label.TERRAIN, Label.KERB)])
        assert 0.3 < ground.mean() < 0.8  # real: ~0.55
        assert np.any(scan.label == Label.BUILDING)
        # upper beams (above the horizon) mostly hit something
        assert np.count_nonzero(scan.ring < 6) > 0.5 * 6 * drive.config.sensor.azimuth_steps
    assert np.median(counts) > 90_000


def test_road_is_mount_height_below_the_lidar():
    drive = SimulatedDrive(DriveConfig(trajectory="straight", frames=(0, 40), seed=4, scene=SceneConfig(traffic=0.0, parked_cars=0.0), sensor=NOISE_FREE))
    scan = drive.scan(20)
    near = (scan.label == Label.ROAD) & (np.hypot(scan.xyz[:, 0], scan.xyz[:, 1]) < 8.0)
    assert np.count_nonzero(near) > 5000
    assert np.median(scan.xyz[near, 2]) == pytest.approx(-1.73, abs=0.02)


# ----------------------------------------------------------------------------- rolling sweep
def test_static_structure_aligns_once_the_sweep_is_undone(drive07, noise_free07):
    traj = noise_free07.trajectory
    assert np.linalg.norm(traj.positions[1] - traj.positions[0]) > 0.6  # driving (~8 m/s)
    a, b = noise_free07.scan(103), noise_free07.scan(104)
    res = {}
    for deskew in (True, False):
        A = _world(a, traj, deskew)[_static(a)]
        B = _world(b, traj, deskew)[_static(b)]
        res[deskew] = _point_to_plane(A, B)
    assert len(res[True]) > 20_000
    assert np.percentile(res[True], 90) < 5e-4  # exact geometry: float32 rounding only
    assert np.percentile(res[False], 90) > 2e-3
    assert np.percentile(res[False], 90) > 10 * np.percentile(res[True], 90)
    # with the default 2 cm range noise the residual stays under the noise scale
    a, b = drive07.scan(103), drive07.scan(104)
    r = _point_to_plane(_world(a, traj, True)[_static(a)], _world(b, traj, True)[_static(b)])
    sigma = drive07.config.sensor.range_noise_m
    assert 0.2 * sigma < np.median(r) < 0.8 * sigma


def test_motion_compensated_scans_align_at_their_stamps(noise_free07):
    """What a KITTI folder gets: each scan in the LiDAR frame at its stamp, as KITTI odometry's are."""
    traj = noise_free07.trajectory
    a, b = (noise_free07.motion_compensated(noise_free07.scan(f)) for f in (103, 104))
    assert not a.point_time.any()
    r = _point_to_plane(_world(a, traj, False)[_static(a)], _world(b, traj, False)[_static(b)])
    assert len(r) > 20_000 and np.percentile(r, 90) < 5e-4


def test_sweep_seam_closes_only_when_deskewed(noise_free07):
    """Behind the car the first (tau=-0.05) and last (tau=+0.05) columns meet, 0.1 s apart."""
    traj = noise_free07.trajectory
    scan = noise_free07.scan(105)
    az = np.degrees(np.arctan2(scan.xyz[:, 1], scan.xyz[:, 0]))
    keep = _static(scan, 30.0)
    early = keep & (az > 165.0)
    late = keep & (az < -165.0)
    for deskew, lo, hi in ((True, 0.0, 1e-4), (False, 5e-3, 10.0)):
        W = _world(scan, traj, deskew)
        r = _point_to_plane(W[early], W[late], k=8, radius=1.5)
        assert len(r) > 200
        assert lo <= np.median(r) < hi, (deskew, np.median(r))


# ----------------------------------------------------------------------------- dynamics
def _box_distance(points_local: np.ndarray, centre: np.ndarray, half: np.ndarray) -> np.ndarray:
    q = np.abs(points_local - centre) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=1)


@pytest.mark.slow
def test_moving_vehicles_move():
    sensor = dataclasses.replace(NOISE_FREE, glass_behind=0.0)  # every return on a vehicle surface
    drive = SimulatedDrive(DriveConfig(trajectory="kitti:07", frames=(100, 140), seed=3, scene=SceneConfig(traffic=8.0), sensor=sensor))
    scene, traj = drive.scene, drive.trajectory
    v = scene.vehicles
    assert len(v["d0"]) > 10 and np.all(np.abs(v["velocity"]) > 5.0)
    # the vehicles' own paths: along the road, both directions
    assert np.any(v["velocity"] < 0) and np.any(v["velocity"] > 0) or drive.scene.layout.lanes == 1
    P0, P1 = scene.vehicle_poses(10.0), scene.vehicle_poses(11.0)
    moved = np.linalg.norm(P1[:, :3, 3] - P0[:, :3, 3], axis=1)
    wrapped = moved > 2 * np.abs(v["velocity"])
    assert np.allclose(moved[~wrapped], np.abs(v["velocity"])[~wrapped], rtol=0.05)
    found = 0
    for f in range(100, 140, 3):
        scan = drive.scan(f)
        dyn = scan.dynamic
        assert np.array_equal(dyn, scan.label == Label.VEHICLE)
        if dyn.sum() < 300:
            continue
        found += 1
        t = scan.stamp + scan.point_time[dyn].astype(np.float64)
        W = _world(scan, traj, True)[dyn]
        box = scene._veh_box

        def box_distances(times):
            out = np.full((len(v["d0"]), len(W)), np.inf)
            for i in range(len(v["d0"])):
                T = scene.vehicle_poses(times, index=np.full(len(times), i))
                local = np.einsum("nji,nj->ni", T[:, :3, :3], W - T[:, :3, 3])
                for b in np.flatnonzero(box["owner"] == i):
                    out[i] = np.minimum(out[i], _box_distance(local, box["centre"][b], box["half"][b]))
            return out

        now = box_distances(t)
        assert np.percentile(now.min(axis=0), 95) < 0.005  # on a vehicle box at the point's own time
        owner = now.argmin(axis=0)
        later = box_distances(t + 1.5)[owner, np.arange(len(W))]
        assert np.mean(later > 0.2) > 0.9  # 1.5 s later that vehicle has moved on (by >10 m)
        if found == 3:
            break  # three scans with vehicles on them are enough: the rest only cost time
    assert found == 3


# ----------------------------------------------------------------------------- scene kinds
@pytest.mark.parametrize("kind", SCENE_KINDS)
def test_each_scene_kind_builds_and_casts(kind):
    traj = preset("corridor" if kind == "corridor" else "turns", 300, seed=1)
    scene = Scene.along(traj, SceneConfig(kind=kind, seed=2))
    assert scene.n_triangles > 1000 and scene.build_seconds < 10.0
    # a horizontal fan and a vertical fan from the pose at frame 150
    T = traj.poses[150]
    a = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    d_loc = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], -1)
    up = np.stack([np.zeros(90), np.cos(np.linspace(0.2, np.pi - 0.2, 90)), np.sin(np.linspace(0.2, np.pi - 0.2, 90))], -1)
    e = np.radians(-7.0)  # down to barriers and guard rails
    low = np.stack([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.full_like(a, np.sin(e))], -1)
    d = np.concatenate([d_loc, up, low]) @ T[:3, :3].T
    o = np.broadcast_to(T[:3, 3], d.shape)
    hits = scene.cast(o, d, traj.stamps[150])
    assert hits.distance.dtype == np.float32 and hits.normal.shape == (1530, 3)
    finite = np.isfinite(hits.distance)
    assert np.allclose(np.linalg.norm(hits.normal[finite], axis=1), 1.0, atol=1e-4)
    assert np.all(np.einsum("ij,ij->i", hits.normal[finite], d[finite]) <= 1e-6)  # facing the ray
    assert np.all((hits.reflectivity[finite] > 0) & (hits.reflectivity[finite] <= 1))
    # looking down: the road, mount_height below
    down = scene.cast(T[:3, 3][None], (T[:3, :3] @ np.array([0.0, 0.0, -1.0]))[None], traj.stamps[150])
    assert down.distance[0] == pytest.approx(1.73, abs=0.01) and down.label[0] == Label.ROAD
    labels = set(hits.label[finite].tolist())
    if kind == "corridor":
        assert finite[720:810].all()  # walls and ceiling all round
        assert finite[:720].mean() > 0.9  # (only along the axis does a ray leave the tunnel)
        assert np.all(np.isin(hits.label[720:810], [int(Label.TUNNEL), int(Label.POLE), int(Label.SIGN), int(Label.VEHICLE)]))
    elif kind == "highway":
        assert Label.BARRIER in labels
    else:
        assert Label.BUILDING in labels
        assert finite[:720].mean() > 0.3


def test_scene_config_validation():
    with pytest.raises(ValueError):
        SceneConfig(kind="moon")
    with pytest.raises(ValueError):
        SceneConfig(traffic=-1.0)
    cfg = dataclasses.replace(SceneConfig(), traffic=0.0)
    scene = Scene.along(preset("straight", 50, seed=1), cfg)
    assert len(scene.vehicles["d0"]) == 0


def test_standing_trajectory_gets_a_world():
    poses = np.repeat(np.eye(4)[None], 5, 0)
    traj = Trajectory(0.1 * np.arange(5), poses, "standing")
    drive_scene = Scene.along(traj, SceneConfig())
    hits = drive_scene.cast(np.zeros((1, 3)), np.array([[0.0, 0.0, -1.0]]), 0.2)
    assert hits.distance[0] == pytest.approx(1.73, abs=0.01)
    assert math.isfinite(float(hits.distance[0]))
