"""Tests of the scan-to-map point-to-plane ICP (inaf_batch.registration).

Exact ground truth comes from a synthetic street ray-cast with Open3D's
RaycastingScene from known poses by a 64-beam ring scanner; the real KITTI
frames are checked against KISS-ICP (their shipped poses are not trusted).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

o3d = pytest.importorskip("open3d")

from inaf_batch.registration.icp import (  # noqa: E402
    FrameRegistration,
    IcpConfig,
    RegistrationQuality,
    ScanToMapOdometry,
    kernel_weights,
)
from inaf_batch.registration.voxel_map import (  # noqa: E402
    NearestMemo,
    VoxelHashMap,
    smallest_eigenvectors,
    voxel_down_sample,
    voxel_first_indices,
)

KITTI_DIR = Path(__file__).parent / "data" / "kitti_real_00_f01-10" / "sequences" / "00" / "velodyne"


# ----------------------------------------------------------------------------- helpers
def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_deg(r: np.ndarray) -> float:
    """Rotation angle of ``r`` in degrees (robust near zero: from the axis part)."""
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    return math.degrees(math.atan2(np.linalg.norm(axis), (np.trace(r) - 1.0) / 2.0))


def motion_errors(estimated: list[np.ndarray], truth: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Per-pair |translation difference| (m) and rotation difference (deg)."""
    dt, dr = [], []
    for est, gt in zip(estimated, truth):
        d = np.linalg.inv(gt) @ est
        dt.append(float(np.linalg.norm(est[:3, 3] - gt[:3, 3])))
        dr.append(rotation_deg(d[:3, :3]))
    return np.array(dt), np.array(dr)


def _box(scene, size, center, yaw=0.0) -> None:
    mesh = o3d.geometry.TriangleMesh.create_box(*size)
    mesh.translate(-np.asarray(size, dtype=float) / 2.0)
    mesh.rotate(_rz(yaw), center=(0.0, 0.0, 0.0))
    mesh.translate(center)
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))


def make_scene(kind: str):
    """'street' (ground, two rows of buildings with gaps, poles, parked cars,
    free blocks), 'corridor' (ground + two long parallel walls) or 'ground'."""
    scene = o3d.t.geometry.RaycastingScene()
    _box(scene, (400.0, 80.0, 0.2), (0.0, 0.0, -0.1))  # ground, top at z = 0
    if kind == "corridor":
        for y in (-6.0, 6.0):
            _box(scene, (400.0, 0.5, 8.0), (0.0, y, 4.0))
    elif kind == "street":
        rng = np.random.default_rng(7)
        for side in (-1, 1):
            x = -60.0
            while x < 120.0:  # building fronts with 2-6 m gaps
                length, height, depth = rng.uniform(8, 20), rng.uniform(6, 15), rng.uniform(6, 12)
                y = side * (11.0 + depth / 2 + rng.uniform(0, 2))
                center = (x + length / 2, y, height / 2)
                _box(scene, (length, depth, height), center, rng.uniform(-0.05, 0.05))
                x += length + rng.uniform(2, 6)
            for x in np.arange(-40.0, 100.0, 9.0):  # poles
                _box(scene, (0.3, 0.3, 6.0), (x + rng.uniform(-1, 1), side * 8.5, 3.0))
            for x in np.arange(-30.0, 90.0, 14.0):  # parked cars
                center = (x + rng.uniform(-2, 2), side * 6.5, 0.75)
                _box(scene, (4.5, 1.8, 1.5), center, rng.uniform(-0.2, 0.2))
        for i in range(6):  # blocks behind the gaps
            center = (rng.uniform(-50, 100), 25.0 if i % 2 else -25.0, 1.5)
            _box(scene, (3.0, 3.0, 3.0), center, rng.uniform(0, 1.5))
    elif kind != "ground":
        raise ValueError(kind)
    return scene


def trajectory(n: int = 20) -> list[np.ndarray]:
    """Curved path, speed 0.3-2.2 m/frame, yaw rate -5..4 deg/frame, with
    small roll/pitch/height oscillations: not a constant-velocity motion."""
    steps = [1.0, 1.0, 1.6, 2.2, 2.2, 1.2, 0.5, 0.3, 0.8, 1.5]
    steps += [1.5, 1.5, 1.0, 1.0, 2.0, 2.0, 1.0, 1.0, 1.0, 1.0]
    yaws = [0, 0, 2, 4, 4, 2, 0, -3, -5, -3, 0, 1, 1, 0, 0, -2, -2, 0, 0, 0]
    poses, yaw, p = [], 0.0, np.array([0.0, 0.0, 1.73])
    for i in range(n):
        t = np.eye(4)
        roll, pitch = math.radians(0.5 * math.sin(0.9 * i)), math.radians(0.5 * math.cos(0.7 * i))
        t[:3, :3] = _rz(yaw) @ _ry(pitch) @ _rx(roll)
        t[:3, 3] = p + np.array([0.0, 0.0, 0.05 * math.sin(0.7 * i)])
        poses.append(t)
        yaw += math.radians(yaws[i])
        p = p + steps[i] * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    return poses


def ring_scan(scene, pose: np.ndarray, rng: np.random.Generator, noise: float = 0.01) -> np.ndarray:
    """HDL-64-like scan (64 beams +2..-24.9 deg, 1000 azimuths), sensor frame, float32."""
    el = np.radians(np.linspace(2.0, -24.9, 64))
    az = np.linspace(0.0, 2.0 * np.pi, 1000, endpoint=False)
    e, a = np.meshgrid(el, az, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    rays = np.concatenate([np.broadcast_to(pose[:3, 3], dirs.shape), dirs @ pose[:3, :3].T], 1)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t_hit) & (t_hit < 120.0)
    ranges = t_hit[hit] + rng.normal(0.0, noise, int(hit.sum()))
    return (dirs[hit] * ranges[:, None]).astype(np.float32)


def run(scans, config: IcpConfig = IcpConfig()) -> list[FrameRegistration]:
    odo = ScanToMapOdometry(config)
    return [odo.register_frame(s) for s in scans]


@pytest.fixture(scope="module")
def street():
    poses = trajectory()
    scene = make_scene("street")
    rng = np.random.default_rng(0)
    scans = [ring_scan(scene, p, rng) for p in poses]
    return poses, scans, run(scans)


@pytest.fixture(scope="module")
def kitti_scans():
    files = sorted(KITTI_DIR.glob("*.bin"))
    if len(files) != 10:
        pytest.skip("KITTI test frames not present")
    return [np.fromfile(f, dtype=np.float32).reshape(-1, 4) for f in files]


# ------------------------------------------------------------------------- synthetic
def test_synthetic_street_recovers_relative_motion(street):
    poses, _, regs = street
    truth = [np.linalg.inv(a) @ b for a, b in zip(poses[:-1], poses[1:])]
    dt, dr = motion_errors([r.relative for r in regs[1:]], truth)
    assert dt.max() < 0.02, f"translation errors (cm): {np.round(dt * 100, 2)}"
    assert dr.max() < 0.1, f"rotation errors (deg): {np.round(dr, 4)}"
    # the world poses too (drift over ~27 m stays small)
    end = np.linalg.inv(poses[0]) @ poses[-1]
    assert np.linalg.norm(regs[-1].pose[:3, 3] - end[:3, 3]) < 0.1


def test_pose_bookkeeping(street):
    _, _, regs = street
    assert np.array_equal(regs[0].relative, np.eye(4))
    assert np.array_equal(regs[0].pose, np.eye(4))
    assert regs[0].quality == RegistrationQuality.none()
    for prev, cur in zip(regs[:-1], regs[1:]):
        assert cur.pose.dtype == np.float64 and cur.pose.shape == (4, 4)
        np.testing.assert_allclose(prev.pose @ cur.relative, cur.pose, atol=1e-12)
        r = cur.pose[:3, :3]
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) > 0
        np.testing.assert_array_equal(cur.pose[3], [0.0, 0.0, 0.0, 1.0])


def test_deterministic_bit_identical(street):
    _, scans, regs = street
    again = run(scans)
    assert len(again) == len(regs) == len(scans) and not np.array_equal(regs[-1].pose, np.eye(4))
    for a, b in zip(regs, again, strict=True):
        assert a.pose.tobytes() == b.pose.tobytes()
        assert a.relative.tobytes() == b.relative.tobytes()
        assert a.quality == b.quality


def test_thread_count_does_not_change_results(street):
    _, scans, regs = street
    two = dataclasses.replace(IcpConfig(), num_threads=2)
    assert ScanToMapOdometry(two).local_map.workers == 2  # the setting reaches the map's KD-tree queries
    other = run(scans[:6], two)
    assert len(other) == 6
    for a, b in zip(regs[:6], other, strict=True):
        assert a.pose.tobytes() == b.pose.tobytes()


def test_quality_features_sane(street):
    _, _, regs = street
    for reg in regs[1:]:
        q = reg.quality
        assert 0.0 < q.fitness <= 1.0
        assert q.correspondences > 0
        assert q.iterations >= 1
        assert 0.0 < q.inlier_rmse < 0.05
        eig = np.array(q.eigenvalues)
        assert eig.shape == (6,)
        assert np.all(eig >= 0.0)
        assert np.all(np.diff(eig) >= 0.0)
        assert eig[0] > 0.0  # the street constrains all six directions
    # a well-matched scene: most source points find a plane
    assert np.median([r.quality.fitness for r in regs[1:]]) > 0.7


def _degenerate_eigs(kind: str) -> np.ndarray:
    scene = make_scene(kind)
    rng = np.random.default_rng(1)
    poses = trajectory(6)
    regs = run([ring_scan(scene, p, rng) for p in poses])
    return np.array(regs[-1].quality.eigenvalues)


def test_degenerate_scenes_have_small_eigenvalues(street):
    well = np.array(street[2][-1].quality.eigenvalues)
    corridor = _degenerate_eigs("corridor")  # translation along the walls is free
    assert corridor[0] < 0.1 * well[0], (corridor, well)
    assert corridor[1] > 10.0 * corridor[0]  # ... and only that one direction
    ground = _degenerate_eigs("ground")  # x, y (and yaw) are free
    assert ground[1] < 0.1 * well[0], (ground, well)
    assert ground[3] > 10.0 * ground[1]


# ------------------------------------------------------------------------- real KITTI
def test_kitti_matches_kiss_icp(kitti_scans):
    pytest.importorskip("kiss_icp")
    from inaf_batch.evaluation.peers import kiss_icp_poses

    kiss_poses = kiss_icp_poses(kitti_scans)
    kiss_rel = [np.linalg.inv(a) @ b for a, b in zip(kiss_poses[:-1], kiss_poses[1:])]

    regs = run([s[:, :3] for s in kitti_scans])
    dt, dr = motion_errors([r.relative for r in regs[1:]], kiss_rel)
    assert dt.max() < 0.05, f"|dt| vs KISS-ICP (cm): {np.round(dt * 100, 2)}"
    assert dr.max() < 0.2, f"rotation vs KISS-ICP (deg): {np.round(dr, 4)}"
    steps = np.array([np.linalg.norm(r.relative[:3, 3]) for r in regs[1:]])
    assert np.all((steps > 0.6) & (steps < 0.9))  # the car drives ~0.7-0.8 m/frame
    for reg in regs[1:]:
        assert reg.quality.fitness > 0.5 and reg.quality.eigenvalues[0] > 0.0


def test_kitti_accepts_xyzi_float32_and_is_deterministic(kitti_scans):
    a = run([s[:, :3] for s in kitti_scans[:4]])
    b = run([np.ascontiguousarray(s) for s in kitti_scans[:4]])  # (N,4) with intensity
    c = run([s[:, :3].astype(np.float64) for s in kitti_scans[:4]])
    for x, y, z in zip(a, b, c):
        assert x.pose.tobytes() == y.pose.tobytes()
        np.testing.assert_allclose(x.pose, z.pose, atol=1e-9)  # float32 vs float64 input


# ------------------------------------------------------------------------- components
def test_voxel_down_sample_keeps_first_point_per_voxel():
    pts = np.array(
        [[0.1, 0.1, 0.1], [0.4, 0.2, 0.3], [1.2, 0.0, 0.0], [-0.1, 0.0, 0.0], [1.9, 0.9, 0.1]]
    )
    out = voxel_down_sample(pts, 1.0)
    np.testing.assert_array_equal(out, pts[[0, 2, 3]])  # (1.9, 0.9) shares (1.2, 0)'s voxel
    assert voxel_down_sample(np.empty((0, 3)), 1.0).shape == (0, 3)
    rng = np.random.default_rng(3)
    cloud = rng.uniform(-50, 50, (20000, 3)).astype(np.float32)
    out = voxel_down_sample(cloud, 2.0)
    keys = np.floor(out / 2.0).astype(np.int64)
    assert len(np.unique(keys, axis=0)) == len(out) == len(np.unique(np.floor(cloud / 2.0), axis=0))
    assert out.dtype == np.float64


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("voxel", [0.35, 1.0])
def test_voxel_first_indices_match_a_lexicographic_unique(kitti_scans, dtype, voxel):
    # scan order (most neighbours share a voxel, the case the run filter shortens), reversed and
    # shuffled; the reference floors in the input's precision, as the function documents
    scan = kitti_scans[0][:, :3].astype(dtype)
    # also 30 km from the origin (a stretch of a long drive in world coordinates: the cells are
    # counted from their own lowest one) and spread over 10,000 km (the lexicographic fallback)
    far = scan + dtype(30_000.0)
    spread = scan * dtype(1e5)
    for pts in (scan, scan[::-1].copy(), np.random.default_rng(4).permutation(scan), far, spread):
        cells = np.floor(pts * pts.dtype.type(1.0 / voxel)).astype(np.int64)
        _, first = np.unique(cells, axis=0, return_index=True)
        np.testing.assert_array_equal(voxel_first_indices(pts, voxel), np.sort(first))


@pytest.mark.parametrize("offset", [0.0, 1e6])
def test_voxel_first_indices_tell_every_cell_of_a_full_block_apart(offset):
    # every cell of an 8 x 9 x 7 block occupied twice: a key span one short would merge a cell
    # at the upper edge of y with the next x's first. At 1e6 m the cells are counted from the
    # block's own corner (a count from minus the largest magnitude would not fit the key).
    grid = np.stack(np.meshgrid(np.arange(-4, 4), np.arange(-4, 5), np.arange(-4, 3), indexing="ij"), -1).reshape(-1, 3)
    pts = np.random.default_rng(7).permutation(np.concatenate([grid + 0.25, grid + 0.75])) + offset
    _, first = np.unique(np.floor(pts).astype(np.int64), axis=0, return_index=True)
    assert len(first) == len(grid)
    np.testing.assert_array_equal(voxel_first_indices(pts, 1.0), np.sort(first))


def test_voxel_map_caps_spacing_and_crops():
    vmap = VoxelHashMap(voxel_size=1.0, max_distance=10.0, max_points_per_voxel=4)
    assert vmap.sub_cells == 2
    # 3x3x3 grid of points inside one voxel: only one per 0.5 m sub-cell, <= 4 per voxel
    g = np.stack(np.meshgrid(*[np.array([0.1, 0.3, 0.7])] * 3, indexing="ij"), -1).reshape(-1, 3)
    assert vmap.update(g, origin=np.zeros(3)) == 4
    assert vmap.update(g + 0.01, origin=np.zeros(3)) == 0  # full
    # far points are dropped when the sensor moves
    vmap.update(np.array([[15.0, 0.0, 0.0]]), origin=np.array([12.0, 0.0, 0.0]))
    assert len(vmap) == 1
    np.testing.assert_array_equal(vmap.points, [[15.0, 0.0, 0.0]])


def test_voxel_map_normals_of_a_plane():
    rng = np.random.default_rng(5)
    xy = rng.uniform(-5, 5, (3000, 2))
    plane = np.c_[xy, 0.2 * xy[:, 0] + 1.0]  # tilted plane
    vmap = VoxelHashMap(voxel_size=1.0, max_distance=50.0, max_points_per_voxel=20)
    vmap.update(plane, origin=np.zeros(3))
    idx, targets, normals = vmap.correspondences(plane[:200] + [0.0, 0.0, 0.05], 1.0)
    assert len(idx) > 150
    expected = np.array([-0.2, 0.0, 1.0]) / np.linalg.norm([-0.2, 0.0, 1.0])
    np.testing.assert_allclose(np.abs(normals @ expected), 1.0, atol=1e-6)


def test_smallest_eigenvectors_matches_eigh():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(500, 3, 4))
    cov = a @ a.transpose(0, 2, 1)
    eig, vec = smallest_eigenvectors(cov)
    ref_w, ref_v = np.linalg.eigh(cov)
    np.testing.assert_allclose(eig, ref_w, rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(np.abs(np.einsum("pi,pi->p", vec, ref_v[:, :, 0])), 1.0, atol=1e-6)


def test_kernels_and_config_validation():
    r = np.array([0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(kernel_weights(r, "tukey", 1.0), [1.0, 0.5625, 0.0, 0.0])
    np.testing.assert_allclose(kernel_weights(r, "huber", 1.0), [1.0, 1.0, 1.0, 0.5])
    np.testing.assert_allclose(kernel_weights(r, "cauchy", 1.0), [1.0, 0.8, 0.5, 0.2])
    np.testing.assert_allclose(kernel_weights(r, "none", 1.0), 1.0)
    with pytest.raises(ValueError):
        IcpConfig(kernel="welsch")
    with pytest.raises(ValueError):
        IcpConfig(min_range=10.0, max_range=5.0)
    with pytest.raises(ValueError):
        IcpConfig(voxel_size=0.0)
    with pytest.raises(ValueError):
        ScanToMapOdometry().register_frame(np.zeros((10, 2)))


@pytest.mark.parametrize("kernel", ["huber", "cauchy"])
def test_other_kernels_register_the_street(street, kernel):
    poses, scans, _ = street
    regs = run(scans[:8], IcpConfig(kernel=kernel))
    truth = [np.linalg.inv(a) @ b for a, b in zip(poses[:7], poses[1:8])]
    dt, dr = motion_errors([r.relative for r in regs[1:]], truth)
    assert dt.max() < 0.05 and dr.max() < 0.2, (kernel, dt, dr)


def test_empty_and_tiny_scans_do_not_crash():
    odo = ScanToMapOdometry()
    first = odo.register_frame(np.empty((0, 3), dtype=np.float32))
    assert np.array_equal(first.pose, np.eye(4))
    reg = odo.register_frame(np.array([[1.0, 0.0, 0.0]]))  # inside min_range: nothing left
    assert reg.quality == RegistrationQuality.none()
    assert np.array_equal(reg.pose, np.eye(4))


# ---------------------------------------------------------------- simulated drive
def test_simulated_fast_turn_has_no_rotation_jumps():
    """Regression: the fast turn (~39 deg/s) of simulated KITTI 00, frames
    195-215.  With the old defaults (degeneracy 5e-3 freezing weakly
    constrained directions at the constant-velocity prediction, MAD kernel
    refinement) the full drive had 1.3-2.8 deg per-pair rotation jumps
    (KISS-ICP: < 0.4 deg); the per-pair rotation error must stay < 0.4 deg."""
    from inaf_batch.geometry import se3
    from inaf_batch.sim import DriveConfig, SceneConfig, SimulatedDrive

    drive = SimulatedDrive(
        DriveConfig(trajectory="kitti:00", frames=(195, 215), seed=1, scene=SceneConfig(kind="urban"))
    )
    scans = [s.xyz for s in drive.scans()]
    regs = run(scans)
    gt = drive.poses
    truth = [se3.inverse(a) @ b for a, b in zip(gt[:-1], gt[1:])]
    dt, dr = motion_errors([r.relative for r in regs[1:]], truth)
    dt, dr = dt[3:], dr[3:]  # start-up pairs: no velocity prior, tiny map
    assert dr.max() < 0.4, f"per-pair rotation errors (deg): {np.round(dr, 3)}"
    assert np.median(dt) < 0.05, f"per-pair translation errors (cm): {np.round(dt * 100, 2)}"


def _drive_maps(rebuild_fractions: tuple[float, ...]) -> tuple[list[VoxelHashMap], np.ndarray]:
    """Maps fed the same 12 scans of a sensor moving along x, one per rebuild policy, and the
    last sensor position."""
    rng = np.random.default_rng(11)
    maps = [VoxelHashMap(voxel_size=1.0, max_distance=12.0, max_points_per_voxel=9, rebuild_fraction=f) for f in rebuild_fractions]
    origin = np.zeros(3)
    for k in range(12):
        origin = np.array([1.5 * k, 0.0, 0.0])
        xy = rng.uniform(-14, 14, (1500, 2)) + origin[:2]
        ground = np.c_[xy, 0.02 * xy[:, 0]]  # a gently tilted floor...
        wall = np.c_[rng.uniform(-14, 14, 400) + origin[0], np.full(400, 6.0), rng.uniform(0, 3, 400)]  # ...and a wall
        scan = np.vstack([ground, wall])
        for vmap in maps:
            vmap.update(scan, origin=origin)
    return maps, origin


def test_voxel_map_parts_answer_as_one_map():
    # merged on every update (one part, as a single sorted map) against never merged (base + recent)
    (merged, split), origin = _drive_maps((1e-9, 1e9))
    assert split._n_base < split._n  # the second really keeps a recent part
    by_key = lambda vmap: vmap.points[np.lexsort(vmap.points.T)]  # noqa: E731
    np.testing.assert_array_equal(by_key(merged), by_key(split))
    query = merged.points[::7] + np.random.default_rng(2).normal(0, 0.05, (len(merged.points[::7]), 3))
    ia, pa_, na = merged.correspondences(query, 0.5)
    ib, pb, nb = split.correspondences(query, 0.5)
    np.testing.assert_array_equal(ia, ib)
    np.testing.assert_array_equal(pa_, pb)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", na, nb)), 1.0, atol=1e-9)


def test_voxel_map_crops_and_caps_between_merges():
    (vmap,), origin = _drive_maps((1e9,))
    points = vmap.points
    assert len(points) == len(vmap) and len(vmap) < vmap._n  # the crop removed some, none merged away
    assert np.linalg.norm(points - origin, axis=1).max() <= 12.0
    _, counts = np.unique(np.floor(points), axis=0, return_counts=True)
    assert counts.max() <= 9
    # a removed point is never an answer, even where it is the nearest stored point
    removed = vmap._pts[1 : vmap._n + 1][vmap._state[1 : vmap._n + 1] == 3]
    _, targets, _ = vmap.correspondences(removed[:50], 0.3)
    assert np.linalg.norm(targets - origin, axis=1).max(initial=0.0) <= 12.0


def _moved(points: np.ndarray, yaw: float, shift: float) -> np.ndarray:
    """``points`` turned by ``yaw`` about the origin and shifted along x: a pose update's effect."""
    return points @ _rz(yaw).T + [shift, 0.0, 0.0]


def test_nearest_memo_gives_the_answer_of_a_fresh_search():
    # two identical maps with a recent part and removed points; one answers through a memo, the
    # other from its trees, for the same points moved a little (later Gauss-Newton steps), a lot
    # (a re-search everywhere) and back, then once more after an update (the memo is stale)
    (with_memo, fresh), origin = _drive_maps((1e9, 1e9))
    assert with_memo._removed and with_memo._n_base < with_memo._n
    rng = np.random.default_rng(3)
    query = with_memo.points[::5] + rng.normal(0, 0.2, (len(with_memo.points[::5]), 3))
    memo = NearestMemo()
    steps = [(0.0, 0.0), (1e-4, 0.002), (3e-4, 0.01), (2e-3, 0.05), (0.05, 0.6), (1e-4, 0.002), (0.0, 0.0)]
    reused = 0
    for yaw, shift in steps:
        moved = _moved(query, yaw, shift)
        for got, want in zip(with_memo.correspondences(moved, 0.4, memo), fresh.correspondences(moved, 0.4)):
            np.testing.assert_array_equal(got, want)
        reused += int(np.count_nonzero((memo.at != moved).any(axis=1)))  # answered from the memo
    assert reused > len(query)  # the memo decided for many points, not only the trees
    # the sensor moves on: the crop removes remembered points, new ones fill free sub-cells
    scan = query[::3] + rng.normal(0, 0.05, (len(query[::3]), 3))
    for vmap in (with_memo, fresh):
        vmap.update(scan, origin=origin + [4.0, 0.0, 0.0])
    for got, want in zip(with_memo.correspondences(query, 0.4, memo), fresh.correspondences(query, 0.4)):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("points", [1, 2, 3, 4])
def test_nearest_memo_on_a_map_of_a_few_points(points):
    # fewer map points than the memo asks for: every one is remembered, and none is lost
    line = np.c_[np.arange(points) * 0.3, np.zeros(points), np.zeros(points)]
    with_memo, fresh = (VoxelHashMap(voxel_size=1.0, max_distance=50.0, max_points_per_voxel=20) for _ in range(2))
    for vmap in (with_memo, fresh):
        vmap.update(line, origin=np.zeros(3))
        vmap.prepare()
    query = np.array([[0.05, 0.1, 0.0], [0.4, -0.1, 0.0], [3.0, 0.0, 0.0]])
    memo = NearestMemo()
    for shift in (0.0, 0.01, 0.2, 0.0):
        moved = query + [shift, 0.0, 0.0]
        want = fresh._nearest_alive(moved, 1, 0.5)[:, 0]
        np.testing.assert_array_equal(with_memo._nearest_remembered(moved, 0.5, memo), want)
        assert want[0] > 0  # a neighbour to lose
