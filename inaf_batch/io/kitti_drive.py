"""A drive written as a KITTI odometry folder: ``sequences/NN/{velodyne/*.bin, calib.txt,
times.txt}`` and ``poses/NN.txt`` (the ground truth in the left-camera frame through ``Tr``), and
where asked per-point labels as SemanticKITTI writes them (``labels/*.label``). The sequence is
written in a staging folder beside it and renamed into place at the end."""

from __future__ import annotations

import os
import re
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from inaf_batch.io.atomic import commit_staged, staging_folder
from inaf_batch.io.drive import PoseCoverage, ScanLike, WriteSummary, checked_points, checked_pose, checked_stamp

# The projection matrices of KITTI odometry sequence 00 (calib.txt), written as they are there.
KITTI_00_P = {
    "P0": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 0.000000000000e+00 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00",
    "P1": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.861448000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 0.000000000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 0.000000000000e+00",
    "P2": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03",
    "P3": "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 -3.372877000000e+02 0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 2.369057000000e+00 0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 4.915215000000e-03",
}

_SEQUENCE_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


def _tr_matrix(tr_velo_to_cam: Any) -> np.ndarray:
    tr = np.asarray(tr_velo_to_cam, dtype=np.float64)
    if tr.shape == (3, 4):
        tr = np.vstack([tr, [0.0, 0.0, 0.0, 1.0]])
    if tr.shape != (4, 4) or not np.all(np.isfinite(tr)):
        raise ValueError(f"tr_velo_to_cam must be a finite 3x4 or 4x4 matrix, got shape {tr.shape}")
    if not np.allclose(tr[3], [0.0, 0.0, 0.0, 1.0]) or abs(np.linalg.det(tr[:3, :3]) - 1.0) > 1e-3:
        raise ValueError("tr_velo_to_cam is not a rigid transform")
    return tr


def _kitti_time(stamp: float) -> str:
    """``%e`` like KITTI's times.txt, unless that loses more than a nanosecond (long or absolute
    stamps): then enough digits to give the stamp back."""
    text = f"{stamp:e}"
    if abs(float(text) - stamp) <= 1e-9:
        return text
    return f"{stamp:.15e}"


def _kitti_line(T: np.ndarray) -> str:
    return " ".join(f"{v:.12e}" for v in T[:3, :4].reshape(-1))


def _write_labels(values: np.ndarray, points: int, path: Path) -> None:
    values = np.asarray(values)
    if values.shape != (points,):
        raise ValueError(f"{path.name}: {values.shape[0] if values.ndim else 0} labels for {points} points")
    np.ascontiguousarray(values, dtype="<u4").tofile(path)


def write_kitti(
    scans: Iterable[ScanLike],
    root: Path | str,
    sequence: str | int,
    tr_velo_to_cam: Any,
    *,
    overwrite: bool = False,
    labels: Callable[[Any], np.ndarray] | None = None,
) -> WriteSummary:
    """Write ``root/sequences/NN/`` (``velodyne/000000.bin``..., frames renumbered from 0 in
    order; ``calib.txt`` with KITTI 00's P0-P3 and ``Tr``; ``times.txt``) and, when the scans have
    poses, ``root/poses/NN.txt`` with the camera-frame ground truth ``Tr @ L_i @ inv(Tr)``.
    ``labels``: a scan's SemanticKITTI class per point (``uint32``; the instance, in the upper 16
    bits, is 0), written as ``labels/000000.label``... beside ``velodyne/``.

    Other sequences in ``root`` are left alone; an existing sequence NN is an error unless
    ``overwrite`` (then it is replaced whole, and a stale ``poses/NN.txt`` is removed)."""
    root = Path(root)
    name = f"{sequence:02d}" if isinstance(sequence, int) else str(sequence)
    if not _SEQUENCE_NAME.match(name):
        raise ValueError(f"sequence '{name}' is not a folder name (letters, digits, '_' or '-')")
    tr = _tr_matrix(tr_velo_to_cam)
    tr_inv = np.linalg.inv(tr)
    seq_final = root / "sequences" / name
    poses_final = root / "poses" / f"{name}.txt"
    if (seq_final.exists() or poses_final.exists()) and not overwrite:
        existing = seq_final if seq_final.exists() else poses_final
        raise FileExistsError(f"{existing} exists (pass overwrite=True to replace sequence {name})")

    with staging_folder(root, f"kitti-{name}") as tmp:
        seq = tmp / "sequence"
        (seq / "velodyne").mkdir(parents=True)
        if labels is not None:
            (seq / "labels").mkdir()
        calib = [f"{key}: {values}" for key, values in KITTI_00_P.items()] + [f"Tr: {_kitti_line(tr)}"]
        (seq / "calib.txt").write_text("\n".join(calib) + "\n")
        poses_tmp = tmp / "poses.txt"
        coverage = PoseCoverage()
        count = 0
        with open(seq / "times.txt", "w") as times, open(poses_tmp, "w") as poses:
            for index, scan in enumerate(scans):
                pts = checked_points(scan, index)
                stamp = checked_stamp(scan, index)
                pose = checked_pose(scan, index)
                coverage.check(pose, index)
                np.ascontiguousarray(pts, dtype="<f4").tofile(seq / "velodyne" / f"{index:06d}.bin")
                if labels is not None:
                    _write_labels(labels(scan), len(pts), seq / "labels" / f"{index:06d}.label")
                times.write(_kitti_time(stamp) + "\n")
                if pose is not None:
                    poses.write(_kitti_line(tr @ pose @ tr_inv) + "\n")
                count += 1
        if count == 0:
            raise ValueError("no scans to write")

        (root / "sequences").mkdir(parents=True, exist_ok=True)
        commit_staged(seq, seq_final, overwrite, tmp)
        if coverage.count:
            (root / "poses").mkdir(parents=True, exist_ok=True)
            os.replace(poses_tmp, poses_final)
        elif poses_final.exists():
            poses_final.unlink()  # overwrite without ground truth: the old one no longer matches
    return WriteSummary(seq_final, "kitti", count, coverage.count)
