"""Scan Context on hand-made clouds, on real KITTI 00 scans and on synthetic scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from inaf_batch.backend.scan_context import (
    LoopCandidate,
    ScanContextConfig,
    ScanContextDatabase,
    descriptor,
    distance,
    ring_key,
    sector_key,
    yaw_from_shift,
)
from inaf_batch.sources.kitti import read_bin

from .conftest import REAL_KITTI

VELODYNE = REAL_KITTI / "sequences/00/velodyne"
SECTOR = 2 * math.pi / 60


@pytest.fixture(scope="module")
def scans() -> list[np.ndarray]:
    return [read_bin(VELODYNE / f"{i:06d}.bin") for i in range(10)]


def rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def moved(points: np.ndarray, yaw: float = 0.0, shift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """``points`` seen by a sensor yawed by ``yaw`` and displaced by ``shift`` (world = first
    sensor's frame): ``p_new = Rz(yaw)^T (p - shift)``."""
    c, s = math.cos(yaw), math.sin(yaw)
    x, y = points[:, 0] - np.float32(shift[0]), points[:, 1] - np.float32(shift[1])
    out = points.copy()
    out[:, 0], out[:, 1], out[:, 2] = c * x + s * y, c * y - s * x, points[:, 2] - np.float32(shift[2])
    return out


def angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def synthetic_scene(seed: int, n_boxes: int = 40) -> np.ndarray:
    """A sensor-frame cloud of an invented place: flat ground 1.73 m below the sensor and the
    walls of ``n_boxes`` buildings/poles of random size and height, sampled densely."""
    rng = np.random.default_rng(seed)
    r = 70 * np.sqrt(rng.uniform(0.005, 1, 40_000))
    a = rng.uniform(-np.pi, np.pi, r.size)
    parts = [np.c_[r * np.cos(a), r * np.sin(a), np.full(r.size, -1.73)]]
    for _ in range(n_boxes):
        cr, ca = rng.uniform(6, 70), rng.uniform(-np.pi, np.pi)
        cx, cy = cr * np.cos(ca), cr * np.sin(ca)
        hx, hy, top = rng.uniform(0.3, 8), rng.uniform(0.3, 8), rng.uniform(0.5, 12)
        m = 2_000
        u, v = rng.uniform(-1, 1, m), rng.uniform(0, 1, m)
        side = rng.integers(0, 4, m)
        x = np.where(side < 2, u * hx, np.where(side == 2, hx, -hx))
        y = np.where(side < 2, np.where(side == 0, hy, -hy), u * hy)
        parts.append(np.c_[cx + x, cy + y, -1.73 + v * top])
    pts = np.concatenate(parts)
    return np.c_[pts, np.zeros(len(pts))].astype(np.float32)


# --- descriptor ---------------------------------------------------------------------------------


def test_descriptor_is_max_height_per_polar_bin():
    cfg = ScanContextConfig(rings=4, sectors=8, max_radius=8.0, lidar_height=2.0)  # 2 m rings, 45 deg sectors
    pts = np.array(
        [
            [1.0, 0.1, 0.5, 0.0],  # ring 0, sector 0: height 2.5
            [1.5, 0.2, 1.0, 0.0],  # same bin, higher: 3.0 wins
            [1.2, 0.15, -0.5, 0.0],  # same bin, lower
            [0.0, 3.0, -1.0, 0.0],  # ring 1, azimuth 90 deg -> sector 2: height 1.0
            [1.0, -0.2, 0.0, 0.0],  # azimuth -11 deg -> sector 7 (not 0): height 2.0
            [-5.0, -0.01, 4.0, 0.0],  # azimuth -179.9 deg -> sector 4, ring 2: height 6.0
            [9.0, 0.0, 5.0, 0.0],  # beyond max_radius: dropped
            [8.0, 0.0, 5.0, 0.0],  # at max_radius: dropped
            [0.0, 7.0, -3.0, 0.0],  # below the ground (height -1): counts as nothing
            [np.nan, 1.0, 1.0, 0.0],  # not finite: dropped
        ],
        dtype=np.float32,
    )
    d = descriptor(pts, cfg)
    assert d.shape == (4, 8) and d.dtype == np.float32
    expected = np.zeros((4, 8), np.float32)
    expected[0, 0], expected[1, 2], expected[0, 7], expected[2, 4] = 3.0, 1.0, 2.0, 6.0
    np.testing.assert_array_equal(d, expected)
    # Extra columns (intensity) are ignored, (N, 3) works too, and no point gives all zeros.
    np.testing.assert_array_equal(descriptor(pts[:, :3], cfg), expected)
    assert not descriptor(np.zeros((0, 3), np.float32), cfg).any()
    with pytest.raises(ValueError):
        descriptor(np.zeros((5, 2)), cfg)


def test_keys_ring_is_yaw_invariant_sector_rolls(scans):
    d = descriptor(scans[0])
    assert d.shape == (20, 60) and d.max() > 2.0 and (d >= 0).all()
    rolled = np.roll(d, 7, axis=1)
    np.testing.assert_allclose(ring_key(rolled), ring_key(d))
    np.testing.assert_allclose(sector_key(rolled), np.roll(sector_key(d), 7))
    assert ring_key(d).shape == (20,) and sector_key(d).shape == (60,)


# --- distance and yaw ---------------------------------------------------------------------------


def test_rotated_real_scan_matches_at_the_shift_of_its_yaw(scans):
    query = scans[0]
    dq = descriptor(query)
    yaw = math.radians(36)  # six sectors exactly
    cand = moved(query, yaw)
    d, shift = distance(dq, descriptor(cand))
    assert d < 0.02
    assert shift == 54  # candidate column j + 54 == query column j, i.e. 6 columns back
    assert yaw_from_shift(shift, 60) == pytest.approx(yaw)
    # The convention: Rz(yaw) maps the candidate's points onto the query's.
    np.testing.assert_allclose(cand[:, :3] @ rz(yaw_from_shift(shift, 60)).T, query[:, :3], atol=1e-3)
    # Swapping the roles flips the yaw.
    d_back, shift_back = distance(descriptor(cand), dq)
    assert d_back < 0.02 and yaw_from_shift(shift_back, 60) == pytest.approx(-yaw)


@pytest.mark.parametrize("degrees", [-36.0, 100.0, 173.0, -150.5])
def test_yaw_is_recovered_within_one_sector(scans, degrees):
    dq = descriptor(scans[2])
    d, shift = distance(dq, descriptor(moved(scans[2], math.radians(degrees))))
    assert angle_diff(yaw_from_shift(shift, 60), math.radians(degrees)) <= SECTOR
    assert d < 0.2


def test_windowed_search_finds_the_same_shift(scans):
    dq = descriptor(scans[0])
    dc = descriptor(moved(scans[0], math.radians(-120)))
    assert distance(dq, dc, search_ratio=0.1) == distance(dq, dc)


def test_distance_separates_places(scans):
    d0 = descriptor(scans[0])
    near, _ = distance(d0, descriptor(scans[1]))
    five, _ = distance(d0, descriptor(scans[5]))
    translated, _ = distance(d0, descriptor(moved(scans[0], shift=(40.0, 0.0, 0.0))))
    elsewhere, _ = distance(d0, descriptor(synthetic_scene(1)))
    assert near < five < elsewhere
    assert five < 0.3
    assert translated > 0.45 and elsewhere > 0.35
    # The synthetic places are as far from one another as from the real one.
    assert distance(descriptor(synthetic_scene(1)), descriptor(synthetic_scene(2)))[0] > 0.35


def test_distance_ignores_columns_empty_in_both_only():
    q = np.zeros((4, 6), np.float32)
    q[:, 1] = [1, 2, 3, 4]
    assert distance(q, q) == (pytest.approx(0.0, abs=1e-12), 0)  # 5 columns empty in both: ignored
    c = q.copy()
    c[0, 4] = 1.0  # a column empty in the query only: cos 0 over 2 effective columns
    d, shift = distance(q, c)
    assert (d, shift) == (pytest.approx(0.5), 0)
    assert distance(np.roll(q, 2, axis=1), q) == (pytest.approx(0.0, abs=1e-12), 4)
    assert distance(np.zeros((4, 6)), np.zeros((4, 6)))[0] == 1.0
    with pytest.raises(ValueError):
        distance(q, q[:, :5])


def test_yaw_from_shift_range():
    assert yaw_from_shift(0, 60) == 0.0
    assert yaw_from_shift(54, 60) == pytest.approx(math.radians(36))
    assert yaw_from_shift(6, 60) == pytest.approx(math.radians(-36))
    assert yaw_from_shift(30, 60) == pytest.approx(-math.pi)
    assert yaw_from_shift(-6, 60) == yaw_from_shift(54, 60)


def test_config_is_checked():
    for bad in ({"rings": 0}, {"max_radius": 0.0}, {"candidates": 0}, {"tree_every": 0}, {"search_ratio": 0.0}):
        with pytest.raises(ValueError):
            ScanContextConfig(**bad)


# --- database -----------------------------------------------------------------------------------


def test_database_excludes_recent_frames_and_finds_an_old_revisit(scans):
    """Frames 0-59 drive 2 m per frame along x through the first real scan's street; frame 100
    comes back to frame 3's place with the sensor turned by 40 deg, 0.3 m off and half its
    points."""
    db = ScanContextDatabase(ScanContextConfig())
    answers = [db.add(f, moved(scans[0], shift=(2.0 * f, 0.0, 0.0))) for f in range(60)]
    assert answers[:51] == [None] * 51  # entries 0..50: nothing older than 50 entries back
    assert all(a is not None and a.match <= a.query - 51 for a in answers[51:])
    assert len(db) == 60 and db.frames.tolist() == list(range(60))

    yaw = math.radians(40)
    rng = np.random.default_rng(3)
    revisit = moved(scans[0], yaw, shift=(6.0 + 0.3, 0.1, 0.0))
    revisit = revisit[rng.random(len(revisit)) < 0.5]
    found = db.add(100, revisit)
    assert isinstance(found, LoopCandidate)
    assert (found.query, found.match) == (100, 3)
    assert found.distance < db.config.threshold
    # Frame 3's sensor is turned by -40 deg relative to frame 100's: Rz(-40 deg) p_3 ~= p_100.
    assert angle_diff(found.yaw, -yaw) <= SECTOR
    assert found.yaw == yaw_from_shift(found.shift, 60)


def test_database_agrees_with_brute_force(scans):
    """100 frames made of the 10 real scans under small random motions: the database's answers
    (tree + brute force over the entries newer than the tree) equal an exhaustive search when it
    re-ranks every eligible entry (its speed is benchmarks/bench_loops.py's)."""
    cfg = ScanContextConfig(exclude_recent=20, tree_every=7, candidates=10)
    rng = np.random.default_rng(7)
    clouds = [
        moved(scans[f % 10], rng.uniform(-np.pi, np.pi), (*rng.uniform(-1.0, 1.0, 2), 0.0)) for f in range(100)
    ]
    db = ScanContextDatabase(cfg)
    answers = [db.add(f, c) for f, c in enumerate(clouds)]
    assert answers[:21] == [None] * 21 and all(a is not None for a in answers[21:])
    # Each frame is matched with a motion of the same real scan or of a neighbour in the
    # sequence (the car moves about a metre per scan, the motions are up to 1.4 m).
    apart = np.array([abs(a.match % 10 - a.query % 10) for a in answers[21:]])
    assert apart.max() <= 3 and (apart <= 1).mean() >= 0.8
    assert max(a.distance for a in answers[21:]) < 0.25

    exhaustive = ScanContextDatabase(ScanContextConfig(exclude_recent=20, tree_every=7, candidates=1000))
    descs = [db.descriptor_of(i) for i in range(len(db))]
    for f, d in enumerate(descs):
        best = exhaustive.add_descriptor(f, d)
        if f <= 20:
            assert best is None
            continue
        brute = min((distance(d, descs[g]) + (g,) for g in range(f - 20)), key=lambda t: (t[0], t[2]))
        assert best.distance == pytest.approx(brute[0])
        assert best.shift == brute[1]
