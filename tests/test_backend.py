"""The backend stages on a simulated drive that comes back to its start: Scan Context finds the
revisit, ICP verifies it, gtsam closes the loop without raising the ATE; a backend-only re-run with another threshold
recomputes only the backend and the metrics. And the yaw hand-off from Scan Context to the
verification ICP on a real scan turned in place."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inaf_batch
from inaf_batch.backend.scan_context import ScanContextConfig, descriptor, distance, yaw_from_shift
from inaf_batch.backend.verify import verify, verify_from_seeds, yaw_matrix
from inaf_batch.sim.sensor import Hdl64Config
from inaf_batch.simulate import simulate
from inaf_batch.sources.kitti import read_bin
from tests.conftest import REAL_KITTI


LOOP_FRAMES = 200


@pytest.fixture(scope="module")
def loop_drive(tmp_path_factory):
    """The demo's loop as MCAP with per-point times, so that every stage reading scans deskews them;
    200 frames and 360 columns a turn (not 300 and 2,000): the loop is still found, verified and
    closed, in half the time."""
    return simulate("loop", tmp_path_factory.mktemp("loop"), frames=f"0:{LOOP_FRAMES}", fmt="mcap", seed=4,
                    sensor=Hdl64Config(azimuth_steps=360)).input_path


def test_scan_context_yaw_seeds_the_verification(tmp_path):
    scan = read_bin(REAL_KITTI / "sequences/00/velodyne/000000.bin")
    turned = scan.copy()
    turned[:, :3] = scan[:, :3] @ yaw_matrix(np.radians(60))[:3, :3].T  # the sensor turned by -60 deg
    config = ScanContextConfig()
    _, shift = distance(descriptor(turned, config), descriptor(scan, config))
    yaw = yaw_from_shift(shift, config.sectors)
    result = verify(turned, scan, -yaw)
    assert result.accepted, result.reason
    recovered = np.degrees(np.arctan2(result.relative[1, 0], result.relative[0, 0]))
    assert abs(recovered - (-60.0)) < 0.5  # the turned scan's points sit rotated back by -60 deg in the original's frame


def test_a_loop_the_odometry_drifted_12_m_from_is_still_verified():
    scan = read_bin(REAL_KITTI / "sequences/00/velodyne/000000.bin")
    truth = yaw_matrix(np.radians(-30))
    truth[:3, 3] = [1.5, -0.5, 0.0]  # the revisiting sensor, in the first visit's frame
    query = scan.copy()
    query[:, :3] = (scan[:, :3] - truth[:3, 3]) @ truth[:3, :3]  # what it sees
    drifted = truth[:3, 3] + [12.0, 3.0, 0.0]  # where the odometry puts it
    from_guess = verify(query, scan, np.radians(-30), translation=drifted)
    assert not from_guess.accepted  # beyond the ICP's reach
    result = verify_from_seeds(query, scan, np.radians(-30), drifted)
    assert result.accepted, result.reason
    assert np.linalg.norm(result.relative[:3, 3] - truth[:3, 3]) < 0.05


@pytest.mark.slow
def test_loop_is_found_verified_and_closed_and_backend_reruns_alone(loop_drive, tmp_path):
    cache = tmp_path / "cache"
    first = inaf_batch.run(loop_drive, pipeline="icp_lc", out=tmp_path / "run", cache_dir=cache)
    metrics = first.metrics
    assert metrics["loops_accepted"] >= 1 and metrics["odometry_ate_rmse_m"] is not None
    # the loop must not spread an error of the odometry's start over the whole drive (it did: 2.4x on the demo)
    assert metrics["ate_rmse_m"] <= 1.1 * metrics["odometry_ate_rmse_m"], metrics
    from inaf_batch.engine.cache import CacheStore

    store = CacheStore(cache)
    keys = {r.name: r.key for r in first.records}
    loops = store.lookup("loops", keys["loops"]).read_table().to_pydict()
    verified = [(q, m) for q, m, ok in zip(loops["query"], loops["match"], loops["verified"]) if ok]
    assert any(q >= LOOP_FRAMES - 20 and m <= 10 for q, m in verified)  # the end revisits the start
    backend = store.lookup("backend", keys["backend"]).meta
    assert backend["final_error"] < backend["initial_error"]

    import open3d as o3d

    rows = store.lookup("map", keys["map"]).rows
    for name in ("map.ply", "map.pcd"):
        cloud = o3d.t.io.read_point_cloud(str(tmp_path / "run" / name))
        assert cloud.point.positions.shape[0] == rows > 10_000
        intensity = cloud.point.intensity.numpy()
        assert intensity.shape == (rows, 1) and 0 < intensity.mean() < 1

    from rosbags.highlevel import AnyReader

    with AnyReader([tmp_path / "run" / "result.mcap"]) as reader:
        counts = {name: info.msgcount for name, info in reader.topics.items()}
        assert counts["/inaf/optimized"] == counts["/inaf/odometry"] == counts["/tf"] == LOOP_FRAMES and counts["/inaf/map"] == 1
        connection = next(c for c in reader.connections if c.topic == "/inaf/map")
        _, _, raw = next(reader.messages(connections=[connection]))
        cloud = reader.deserialize(raw, connection.msgtype)
        assert cloud.width == rows and cloud.header.frame_id == "map"

    again = inaf_batch.run(loop_drive, pipeline="icp_lc", out=tmp_path / "rerun", cache_dir=cache,
                           only="backend", overrides={"backend.loop_threshold": 0.0})
    computed = [r.name for r in again.records if not r.cached]
    assert computed == ["backend", "map", "metrics"]
    assert again.metrics["loops_accepted"] == 0
    final = np.loadtxt(tmp_path / "rerun" / "trajectory_kitti.txt")
    assert json.loads((tmp_path / "rerun" / "metrics.json").read_text())["ate_rmse_m"] == pytest.approx(metrics["odometry_ate_rmse_m"], rel=1e-6)
    assert final.shape == (LOOP_FRAMES, 12)


def test_voxel_map_keeps_the_first_point_of_each_voxel_across_merges():
    from inaf_batch.backend.global_map import VoxelMap

    rng = np.random.default_rng(0)
    scans = [np.column_stack([rng.uniform(-5, 5, (500, 3)), np.full(500, float(k))]).astype(np.float32) for k in range(7)]
    reference = VoxelMap(1.0, merge_every=1)
    batched = VoxelMap(1.0, merge_every=3)
    for k, scan in enumerate(scans):
        pose = np.eye(4)
        pose[0, 3] = 0.5 * k
        reference.add(scan, pose)
        batched.add(scan, pose)
    a, b = reference.points(), batched.points()
    order = lambda p: p[np.lexsort(np.floor(p[:, :3]).T)]  # noqa: E731
    np.testing.assert_array_equal(order(a), order(b))
    keys = np.floor(a[:, :3]).astype(int)
    assert len(np.unique(keys, axis=0)) == len(a)  # one point per voxel
    assert a[:, 3].min() == 0.0  # the first scan's points kept where later scans revisit


def test_voxel_map_matches_a_brute_force_first_point_per_voxel():
    from inaf_batch.backend.global_map import VoxelMap

    rng = np.random.default_rng(1)
    voxels = VoxelMap(0.5, merge_every=4)
    seen: dict[tuple[int, int, int], np.ndarray] = {}
    for k in range(10):
        scan = np.column_stack([rng.uniform(-3, 3, (300, 3)), rng.uniform(0, 1, 300)]).astype(np.float32)
        pose = np.eye(4)
        pose[:3, 3] = rng.uniform(-1, 1, 3)
        voxels.add(scan, pose)
        world = scan[:, :3] @ pose[:3, :3].T.astype(np.float32) + pose[:3, 3].astype(np.float32)
        for point, intensity in zip(world, scan[:, 3]):
            seen.setdefault(tuple(np.floor(point / 0.5).astype(int)), np.append(point, intensity))
    built = voxels.points()
    assert len(built) == len(seen)
    for row in built:
        np.testing.assert_array_equal(row, seen[tuple(np.floor(row[:3] / 0.5).astype(int))])


def test_map_scans_thinning_cuts_range_and_keeps_the_first_point_per_voxel():
    from inaf_batch.stages.map_scans import MapScansConfig, thin

    points = np.array([[0.1, 0.1, 0.1, 1.0], [0.2, 0.2, 0.2, 2.0], [0.6, 0.1, 0.1, 3.0], [70.0, 0.0, 0.0, 4.0]], dtype=np.float32)
    kept = thin(points, MapScansConfig(voxel=0.5, max_range=60.0))
    np.testing.assert_array_equal(kept[:, 3], [1.0, 3.0])

