"""Tests of the INAF alignment losses (inaf_batch.registration.alignment).

Exact values come from a hand-computed three-pair example and from synthetic
plane scenes where the target is the source moved by a known pose; the real
KITTI pair (frames 1 -> 0, ~0.86 m forward) checks the correspondence search.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from inaf_batch.registration.alignment import (
    AlignmentConfig,
    Correspondences,
    TooFewCorrespondences,
    alignment_energy,
    alignment_errors,
    estimate_normals,
    find_correspondences,
    index_cloud,
    subsample_indices,
)
from inaf_batch.nn.losses import alignment_energy_torch, alignment_errors_torch
from inaf_batch.sources.kitti import read_bin

KITTI_DIR = Path(__file__).parent / "data" / "kitti_real_00_f01-10" / "sequences" / "00" / "velodyne"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ----------------------------------------------------------------------------- helpers
def _pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _exp_torch(xi: torch.Tensor) -> torch.Tensor:
    """4x4 pose from (rotation vector, translation) by Rodrigues' formula (theta > 0)."""
    w, v = xi[:3], xi[3:]
    theta = torch.linalg.norm(w)
    zero = torch.zeros((), dtype=xi.dtype)
    K = torch.stack(
        [
            torch.stack([zero, -w[2], w[1]]),
            torch.stack([w[2], zero, -w[0]]),
            torch.stack([-w[1], w[0], zero]),
        ]
    )
    R = torch.eye(3, dtype=xi.dtype) + torch.sin(theta) / theta * K + (1 - torch.cos(theta)) / theta**2 * (K @ K)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype)
    return torch.cat([torch.cat([R, v[:, None]], dim=1), bottom], dim=0)


def _hand_example() -> tuple[np.ndarray, Correspondences]:
    """Three pairs under R = Rz(atan2(0.6, 0.8)) (cos 0.8, sin 0.6), t = (0.1, 0.2, 0.3)."""
    R = np.array([[0.8, -0.6, 0.0], [0.6, 0.8, 0.0], [0.0, 0.0, 1.0]])
    c = Correspondences(
        source=np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 2.0, 1.0]]),
        target=np.array([[1.0, 1.0, 0.0], [-0.5, 0.5, 0.3], [0.5, 3.0, 1.0]]),
        target_normals=np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.6, 0.8, 0.0]]),
        source_normals=np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
        overlap=1.0,
    )
    return _pose(R, [0.1, 0.2, 0.3]), c


def _plane_points(rng, n, origin, u, v, extent_u, extent_v) -> np.ndarray:
    """n random points origin + a u + b v (random, so k-NN has no ties to break differently)."""
    a = rng.uniform(*extent_u, size=n)
    b = rng.uniform(*extent_v, size=n)
    return np.asarray(origin) + a[:, None] * np.asarray(u) + b[:, None] * np.asarray(v)


def _ground_and_wall(rng) -> np.ndarray:
    ground = _plane_points(rng, 2500, [0, 0, -1.7], [1, 0, 0], [0, 1, 0], (-5, 5.9), (-5, 5))
    wall = _plane_points(rng, 1500, [6, 0, 0], [0, 1, 0], [0, 0, 1], (-5, 5), (-1.7, 2))
    return np.vstack([ground, wall])


def _moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


TRUE_POSE = _pose(_rz(math.radians(3.0)), [0.5, 0.1, 0.05])


# ----------------------------------------------------------------------------- the losses
def test_hand_computed_losses():
    pose, c = _hand_example()
    # residuals R p + t - q: (-0.1, -0.2, 0.3), (0, 0.5, 0), (0, 0, 0.3)
    # R n_p - n_q:           (0, 0, 0),        (0.8, -0.4, 0), (-1.2, 0, 0)
    expected = np.array([(0.14 + 0.25 + 0.09) / 3, (0.09 + 0.25 + 0.0) / 3, (0.0 + 0.8 + 1.44) / 3])
    np.testing.assert_allclose(alignment_errors(pose, c), expected, rtol=0, atol=1e-14)
    got = alignment_errors_torch(torch.tensor(pose, dtype=torch.float64), c)
    assert got.dtype == torch.float64 and got.shape == (3,)
    np.testing.assert_allclose(got.numpy(), alignment_errors(pose, c), rtol=0, atol=1e-10)
    assert alignment_energy(alignment_errors(pose, c)) == pytest.approx(expected.sum(), abs=1e-14)
    assert alignment_energy(expected, (1.0, 0.0, 2.0)) == pytest.approx(expected[0] + 2 * expected[2], abs=1e-14)
    assert float(alignment_energy_torch(got)) == pytest.approx(expected.sum(), abs=1e-12)


def test_torch_keeps_dtype_and_gradient_reaches_pose():
    pose, c = _hand_example()
    P = torch.tensor(pose, dtype=torch.float32, requires_grad=True)
    e = alignment_errors_torch(P, c)
    assert e.dtype == torch.float32
    np.testing.assert_allclose(e.detach().numpy(), alignment_errors(pose, c), atol=1e-6)
    alignment_energy_torch(e).backward()
    assert P.grad is not None and torch.isfinite(P.grad).all() and P.grad.abs().sum() > 0


def test_gradient_matches_finite_differences():
    _, c = _hand_example()
    xi = torch.tensor([0.05, -0.02, 0.6435, 0.1, 0.2, 0.3], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: alignment_errors_torch(_exp_torch(x), c), (xi,), eps=1e-6, atol=1e-7)


# ----------------------------------------------------------------------------- synthetic scenes
def test_zero_at_true_pose_and_larger_when_perturbed():
    src = _ground_and_wall(np.random.default_rng(1))
    tgt = _moved(src, TRUE_POSE)
    config = AlignmentConfig(points=1000)
    c = find_correspondences(src, tgt, TRUE_POSE, config)
    assert c.overlap == 1.0 and len(c) == 1000
    at_truth = alignment_errors(TRUE_POSE, c)
    np.testing.assert_allclose(at_truth, 0.0, atol=1e-12)
    off = _pose(_rz(math.radians(1.0)), [0.05, -0.03, 0.02]) @ TRUE_POSE
    perturbed = alignment_errors(off, c)
    assert (perturbed > 1e-5).all()
    torch_truth = alignment_errors_torch(torch.tensor(TRUE_POSE), c).numpy()
    np.testing.assert_allclose(torch_truth, at_truth, atol=1e-10)
    np.testing.assert_allclose(alignment_errors_torch(torch.tensor(off), c).numpy(), perturbed, rtol=0, atol=1e-10)


def test_point_to_plane_ignores_sliding_along_the_plane():
    src = _plane_points(np.random.default_rng(2), 2000, [0, 0, -1.7], [1, 0, 0], [0, 1, 0], (-6, 6), (-6, 6))
    tgt = _moved(src, TRUE_POSE)
    c = find_correspondences(src, tgt, TRUE_POSE, AlignmentConfig(points=500))
    np.testing.assert_allclose(np.abs(c.target_normals[:, 2]), 1.0, atol=1e-9)
    base = alignment_errors(TRUE_POSE, c)
    for slide in (_pose(np.eye(3), [0.4, -0.3, 0.0]), _pose(_rz(math.radians(5.0)), [0.0, 0.0, 0.0])):
        moved = alignment_errors(slide @ TRUE_POSE, c)  # in-plane motion in the target frame
        assert moved[0] > base[0] + 1e-3  # point-to-point sees it
        assert moved[1] == pytest.approx(base[1], abs=1e-12)
        assert moved[2] == pytest.approx(base[2], abs=1e-12)
    lifted = alignment_errors(_pose(np.eye(3), [0.0, 0.0, 0.1]) @ TRUE_POSE, c)
    assert lifted[1] == pytest.approx(0.01, abs=1e-9)


def test_estimate_normals_on_a_plane_face_the_sensor():
    pts = _plane_points(np.random.default_rng(3), 300, [0, 0, -1.7], [1, 0, 0], [0, 1, 0], (-5, 5), (-5, 5))
    n = estimate_normals(pts, 10)
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (300, 1)), atol=1e-9)


def test_indexed_clouds_give_the_same_correspondences_as_arrays():
    """The stage reuses each scan's tree for two pairs: that must not change a single bit."""
    src = _ground_and_wall(np.random.default_rng(4))
    tgt = _moved(src, TRUE_POSE)[::-1].copy()  # reversed: mixing up the two trees would show
    config = AlignmentConfig(points=700)
    a = find_correspondences(src, tgt, TRUE_POSE, config)
    b = find_correspondences(index_cloud(src), index_cloud(tgt), TRUE_POSE, config)
    for name in ("source", "target", "target_normals", "source_normals"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.overlap == b.overlap


def test_stage_clouds_are_the_subsample_of_iter_points(tmp_path):
    """The stage gathers its subsample from the value arrays, batch by batch: the same points, bit
    for bit, as the full scan from ``iter_points`` indexed by the seeded subsample."""
    from inaf_batch.engine.cache import CacheStore
    from inaf_batch.engine.schemas import load_schema
    from inaf_batch.sources.base import Scan
    from inaf_batch.stages.alignment import _indexed_clouds
    from inaf_batch.stages.ingest import scans_batch
    from inaf_batch.engine.tables import iter_points

    rng, count = np.random.default_rng(5), 300
    sizes = [1000, 120, 301, 2000, 300, 5, 999, 1500, 640, 2500, 450]  # above, at and below count
    with CacheStore(tmp_path).writer("ingest", "k1", load_schema("scans")) as writer:
        table = writer.table(row_group_rows=3)  # a batch of 8 rows spans row groups
        for frame, n in enumerate(sizes):
            points = rng.normal(scale=20.0, size=(n, 4)).astype(np.float32)
            table.write(scans_batch([Scan(frame, 0.1 * frame, points, None)], [None]))
        entry = writer.commit(seconds=0.0)
    got = list(_indexed_clouds(entry, count, seed=3))
    assert len(got) == len(sizes)
    for (frame, stamp, cloud), (frame0, stamp0, points, _) in zip(got, iter_points(entry)):
        expected = index_cloud(points[subsample_indices(len(points), count, 3), :3]).points
        assert (frame, stamp) == (frame0, stamp0)
        assert cloud.points.dtype == np.float64 and np.array_equal(cloud.points, expected)
        assert cloud.tree.n == len(expected)


# ----------------------------------------------------------------------------- real KITTI pair
@pytest.fixture(scope="module")
def kitti_pair() -> tuple[np.ndarray, np.ndarray]:
    """Source frame 1, target frame 0: frame 1 sits ~0.86 m ahead, so the guess is +x."""
    return read_bin(KITTI_DIR / "000001.bin"), read_bin(KITTI_DIR / "000000.bin")


def _shift(x: float = 0.0, y: float = 0.0) -> np.ndarray:
    return _pose(np.eye(3), [x, y, 0.0])


def test_kitti_forward_guess_overlaps_and_absurd_guess_does_not(kitti_pair):
    src, tgt = kitti_pair
    forward = find_correspondences(src, tgt, _shift(x=0.8))
    assert forward.overlap > 0.9 and len(forward) > 1800
    assert forward.source.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(forward.target_normals, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(forward.source_normals, axis=1), 1.0, atol=1e-12)
    e = alignment_errors(_shift(x=0.8), forward)
    assert np.isfinite(e).all()
    assert e[0] < 0.05 and e[1] < 0.01 and e[2] < 0.3  # m^2, m^2, unitless (PCA normals on 10-NN)
    np.testing.assert_allclose(alignment_errors_torch(torch.tensor(_shift(x=0.8)), forward).numpy(), e, atol=1e-10)

    sideways = find_correspondences(src, tgt, _shift(y=10.0))
    assert sideways.overlap < 0.6 * forward.overlap  # what is left is mostly ground matching ground
    assert (alignment_errors(_shift(y=10.0), sideways) > e).all()
    with pytest.raises(TooFewCorrespondences):
        find_correspondences(src, tgt, _shift(x=1000.0))


def test_kitti_correspondences_are_deterministic(kitti_pair):
    src, tgt = kitti_pair
    config = AlignmentConfig(points=1024)
    a = find_correspondences(src, tgt, _shift(x=0.8), config)
    b = find_correspondences(src.copy(), tgt.copy(), _shift(x=0.8), config)
    for name in ("source", "target", "target_normals", "source_normals"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert a.overlap == b.overlap
    other = find_correspondences(src, tgt, _shift(x=0.8), AlignmentConfig(points=1024, seed=1))
    assert not np.array_equal(other.source, a.source)
