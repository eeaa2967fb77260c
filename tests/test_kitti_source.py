"""The KITTI reader on the real sample and on real files broken in the ways users break them."""

from __future__ import annotations

import numpy as np
import pytest

from inaf_batch.errors import InputError
from inaf_batch.sources.base import FrameSelection
from inaf_batch.sources.kitti import KittiSource, read_bin


def test_root_and_sequence_folder_read_the_same(kitti_copy):
    root = kitti_copy(4)
    by_root = KittiSource(root, "00")
    by_folder = KittiSource(root / "sequences" / "00")
    assert by_root.layout.poses_file == by_folder.layout.poses_file
    assert np.array_equal(by_root.stamps, by_folder.stamps)
    assert by_root.gt_poses.shape == (4, 4, 4)
    assert by_root.sensor_to_gt[2, 0] == pytest.approx(0.9999738645903)
    first = next(by_root.scans())
    assert first.points.dtype == np.float32 and first.points.shape[1] == 4 and len(first.points) > 100_000


def test_frame_selection_keeps_original_numbers(kitti_copy):
    source = KittiSource(kitti_copy(6), "00", FrameSelection.parse("2:5"))
    assert source.frame_ids.tolist() == [2, 3, 4]
    assert len(source.stamps) == 3 and len(source.gt_poses) == 3
    assert [s.frame for s in source.scans()] == [2, 3, 4]
    with pytest.raises(InputError, match="selects no scan"):
        KittiSource(kitti_copy(6), "00", FrameSelection.parse("8:9"))


def test_missing_calib_and_times_have_defaults(kitti_copy):
    root = kitti_copy(3)
    (root / "sequences/00/calib.txt").unlink()
    (root / "sequences/00/times.txt").unlink()
    source = KittiSource(root, "00")
    assert np.array_equal(source.sensor_to_gt, np.eye(4))
    assert np.allclose(source.stamps, [0.0, 0.1, 0.2])


def test_root_without_sequence_lists_the_choices(kitti_copy):
    root = kitti_copy(2)
    (root / "sequences" / "01" / "velodyne").mkdir(parents=True)
    with pytest.raises(InputError, match=r"--sequence \(found: 00, 01\)"):
        KittiSource(root)


@pytest.mark.parametrize(
    "breakage, message",
    [
        ("truncated_bin", r"000001\.bin: size 1991640 bytes is not a multiple of 16"),
        ("empty_bin", r"000001\.bin: empty scan"),
        ("pose_lines", r"00\.txt: has 2 poses for 3 scans"),
        ("pose_text", r"00\.txt:2: "),
        ("times_text", r"times\.txt:3: 'soon' is not a time"),
        ("calib_short", r"calib\.txt:5: Tr needs 12 finite numbers, found 11"),
        ("calib_missing_tr", r"calib\.txt: no 'Tr:' line"),
        ("no_scans", r"velodyne: no scans"),
    ],
)
def test_bad_files_name_the_file_and_problem(kitti_copy, breakage, message):
    root = kitti_copy(3)
    seq = root / "sequences" / "00"
    scan = seq / "velodyne" / "000001.bin"
    poses = root / "poses" / "00.txt"
    if breakage == "truncated_bin":
        scan.write_bytes(scan.read_bytes()[:-8])
    elif breakage == "empty_bin":
        scan.write_bytes(b"")
    elif breakage == "pose_lines":
        poses.write_text("\n".join(poses.read_text().splitlines()[:2]) + "\n")
    elif breakage == "pose_text":
        lines = poses.read_text().splitlines()
        lines[1] = lines[1].replace("e-01", "e-0x", 1)
        poses.write_text("\n".join(lines) + "\n")
    elif breakage == "times_text":
        lines = (seq / "times.txt").read_text().splitlines()
        lines[2] = "soon"
        (seq / "times.txt").write_text("\n".join(lines) + "\n")
    elif breakage == "calib_short":
        lines = (seq / "calib.txt").read_text().splitlines()
        lines[4] = lines[4].rsplit(" ", 1)[0]
        (seq / "calib.txt").write_text("\n".join(lines) + "\n")
    elif breakage == "calib_missing_tr":
        lines = (seq / "calib.txt").read_text().splitlines()
        (seq / "calib.txt").write_text("\n".join(lines[:4]) + "\n")
    elif breakage == "no_scans":
        for path in (seq / "velodyne").iterdir():
            path.unlink()
    with pytest.raises(InputError, match=message):
        source = KittiSource(root, "00")
        source.validate()
        for s in source.scans():
            pass


def test_read_bin_gives_the_points_as_written_and_refuses_a_partial_point(tmp_path):
    from tests.conftest import REAL_KITTI

    written = np.array([[1.5, -2.0, 0.25, 0.5], [10.0, 20.0, -1.0, 0.0]], dtype="<f4")
    path = tmp_path / "000000.bin"
    written.tofile(path)
    points = read_bin(path)
    assert points.dtype == np.float32 and points.shape == (2, 4)
    np.testing.assert_array_equal(points, written)
    path.write_bytes(path.read_bytes()[:-4])
    with pytest.raises(InputError, match="not a multiple of 16"):
        read_bin(path)
    real = read_bin(REAL_KITTI / "sequences/00/velodyne/000000.bin")  # a real HDL-64 scan: ~124k finite points
    assert np.isfinite(real).all() and 100_000 < len(real) < 150_000 and real[:, 3].max() <= 1.0
