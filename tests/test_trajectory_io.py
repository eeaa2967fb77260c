"""KITTI and TUM trajectory files: round trips and the errors users see."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from inaf_batch.errors import InputError
from inaf_batch.io import trajectories as tio
from inaf_batch.geometry import se3

GT_04 = Path(__file__).resolve().parents[1] / "inaf_batch" / "data" / "kitti_gt_poses" / "04.txt"


def random_poses(n: int, seed: int = 5) -> np.ndarray:
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, 3))
    return se3.make_pose(se3.so3_exp(w), rng.normal(scale=100.0, size=(n, 3)))


# --------------------------------------------------------------------------- KITTI


def test_read_real_kitti_gt():
    poses = tio.read_kitti(GT_04)
    assert poses.shape == (271, 4, 4)
    np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (271, 4)))
    first_line = [float(x) for x in GT_04.read_text().splitlines()[0].split()]
    np.testing.assert_array_equal(poses[0, :3].ravel(), first_line)  # row-major 3x4


def test_kitti_round_trip_is_bit_exact(tmp_path):
    poses = random_poses(50)
    poses[3, 0, 3] = 1e-300  # extreme magnitudes survive %.17g too
    poses[4, 1, 3] = -123456789.123456789
    path = tmp_path / "est.txt"
    tio.write_kitti(path, poses)
    lines = path.read_text().splitlines()
    assert len(lines) == 50 and all(len(line.split()) == 12 for line in lines)
    np.testing.assert_array_equal(tio.read_kitti(path), poses)


def test_read_trajectory_kitti_has_no_stamps():
    traj = tio.read_trajectory(GT_04, "kitti")
    assert isinstance(traj, tio.Trajectory)
    assert traj.stamps is None and len(traj) == 271


def test_blank_and_comment_lines_are_skipped_and_line_numbers_stay_true(tmp_path):
    path = tmp_path / "t.txt"
    row = " ".join(["1"] * 12)
    path.write_text(f"# header\n\n{row}\n   \n{row} 7\n")
    with pytest.raises(InputError) as info:
        tio.read_kitti(path)
    assert info.value.line == 5  # the physical line, counting blanks and comments


# --------------------------------------------------------------------------- TUM


def test_tum_rows_round_trip_is_bit_exact(tmp_path):
    rng = np.random.default_rng(6)
    rows = rng.normal(size=(40, 8))
    rows[:, 0] = 1.3e9 + np.cumsum(rng.uniform(0.05, 0.15, 40))  # realistic epoch stamps
    path = tmp_path / "t.tum"
    tio.write_tum_rows(path, rows)
    np.testing.assert_array_equal(tio.read_tum_rows(path), rows)
    assert path.read_text().splitlines()[0].split()[0] == "%.17g" % rows[0, 0]


def test_tum_pose_round_trip(tmp_path):
    poses = random_poses(60)
    stamps = 1.3e9 + 0.1 * np.arange(60) + 1e-7
    path = tmp_path / "t.tum"
    tio.write_tum(path, poses, stamps)
    traj = tio.read_trajectory(path, "tum")
    np.testing.assert_array_equal(traj.stamps, stamps)  # bit exact
    np.testing.assert_array_equal(traj.poses[:, :3, 3], poses[:, :3, 3])  # bit exact
    np.testing.assert_allclose(traj.poses, poses, atol=1e-14)
    # Writing what was read changes the quaternions by rounding only.
    again = tmp_path / "again.tum"
    tio.write_trajectory(again, traj, "tum")
    np.testing.assert_allclose(tio.read_tum_rows(again), tio.read_tum_rows(path), atol=1e-15)


def test_tum_quaternion_order_and_normalisation(tmp_path):
    c = s = float(np.sqrt(0.5))
    path = tmp_path / "q.tum"
    # 90 degrees about z as qx qy qz qw; the second row is the same quaternion scaled by 2.
    path.write_text(f"0.0 1 2 3 0 0 {s!r} {c!r}\n0.1 1 2 3 0 0 {2 * s!r} {2 * c!r}\n")
    traj = tio.read_tum(path)
    expected = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(traj.poses[0, :3, :3], expected, atol=1e-15)
    np.testing.assert_allclose(traj.poses[1, :3, :3], expected, atol=1e-15)
    np.testing.assert_array_equal(traj.poses[0, :3, 3], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(traj.stamps, [0.0, 0.1])


def test_write_tum_needs_matching_stamps(tmp_path):
    with pytest.raises(ValueError):
        tio.write_tum(tmp_path / "x.tum", random_poses(3), np.zeros(2))
    with pytest.raises(ValueError):
        tio.write_trajectory(tmp_path / "x.tum", tio.Trajectory(random_poses(3)), "tum")


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("fmt", "text", "line", "problem"),
    [
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 abc 0 0 1 0\n", 2, "not a number: 'abc'"),
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1\n", 1, "expected 12 numbers"),
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 0 0 1 0 0 0 0 1 nan\n", 3, "non-finite"),
        ("kitti", "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 -inf\n", 2, "non-finite"),
        ("tum", "0 1 2 3 0 0 0 1\n1 1 2 3 0 0 1\n", 2, "expected 8 numbers"),
        ("tum", "# stamp tx ty tz qx qy qz qw\n0 1 2 3 0 0 0 1\n1 1 2 3 0 0 0 0\n", 3, "zero quaternion"),
        ("tum", "0,1,2,3,0,0,0,1\n", 1, "expected 8 numbers"),
        ("tum", "inf 1 2 3 0 0 0 1\n", 1, "non-finite"),
    ],
)
def test_bad_lines_name_file_and_line(tmp_path, fmt, text, line, problem):
    path = tmp_path / f"bad.{fmt}"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        tio.read_trajectory(path, fmt)
    err = info.value
    assert err.line == line
    assert err.path == path
    assert problem in err.problem
    assert str(err).startswith(f"{path}:{line}: ")


@pytest.mark.parametrize("text", ["", "\n\n  \n", "# only a comment\n"])
@pytest.mark.parametrize("fmt", ["kitti", "tum"])
def test_empty_file_is_an_input_error(tmp_path, fmt, text):
    path = tmp_path / "empty.txt"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        tio.read_trajectory(path, fmt)
    assert info.value.line is None
    assert "no poses" in str(info.value)
    assert str(info.value).startswith(f"{path}: ")


def test_missing_file_and_unknown_format(tmp_path):
    missing = tmp_path / "nope.txt"
    with pytest.raises(InputError) as info:
        tio.read_trajectory(missing, "kitti")
    assert info.value.path == missing and "cannot read" in info.value.problem
    with pytest.raises(InputError) as info:
        tio.read_trajectory(GT_04, "euroc")
    assert "unknown trajectory format 'euroc'" in str(info.value)


def test_trajectory_validates_shapes():
    with pytest.raises(ValueError):
        tio.Trajectory(np.zeros((3, 3, 4)))
    with pytest.raises(ValueError):
        tio.Trajectory(np.zeros((3, 4, 4)), stamps=np.zeros(4))
