"""The KITTI odometry benchmark metric, as the devkit's ``evaluate_odometry.cpp`` computes it.

For every 10th frame (``step_size``) and every length in 100, 200, ..., 800 m, the segment runs
from that first frame to the first frame whose ground-truth path distance exceeds it by more
than the length (strictly). Its error is ``E = inv(inv(est_f) est_l) @ (inv(gt_f) gt_l)``;
``t_err = |t(E)| / len`` and ``r_err = acos(clip((trace(R(E)) - 1) / 2)) / len``. The sequence
figures are plain means over ALL segments (so long lengths, having fewer segments, weigh
less), reported as percent and degrees per 100 m.

Deliberate, documented details of the port:

* The devkit keeps the path distances in ``float32`` (and ``r_err``/``t_err`` as ``float``);
  here everything is float64. On ordinary trajectories the segment boundaries coincide; they
  can differ only when a distance lands within float32 rounding of a boundary. The devkit's
  float32 ``rotationError`` also quantises angles below about 3e-4 rad; float64 does not.
* Poses are inverted with a general matrix inverse, as the devkit's ``Matrix::inv`` does,
  not the rigid ``[R^T, -R^T t]``: the published ground truth has 7 significant digits and is
  not orthonormal to better than ~1e-7, which would otherwise shift ``r_err`` noticeably.
* The devkit refuses an estimate whose length differs from the ground truth; so do we.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "KittiErrors",
    "LENGTHS",
    "STEP_SIZE",
    "SegmentErrors",
    "kitti_errors",
    "last_frames_from_segment_length",
    "segment_errors",
    "trajectory_distances",
]

LENGTHS: tuple[int, ...] = (100, 200, 300, 400, 500, 600, 700, 800)
STEP_SIZE = 10  # every 10th frame: one second at KITTI's 10 Hz
_RAD_TO_DEG = 180.0 / math.pi


@dataclass(frozen=True)
class SegmentErrors:
    """One entry per evaluated segment, in the devkit's order (first frame, then length).

    ``r_err`` in rad/m and ``t_err`` as a fraction (m/m), both divided by the nominal length;
    ``speed`` in m/s assuming 10 Hz, as the devkit computes it.
    """

    first_frame: NDArray[np.int64]
    last_frame: NDArray[np.int64]
    length: NDArray[np.float64]
    r_err: NDArray[np.float64]
    t_err: NDArray[np.float64]
    speed: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.first_frame)


@dataclass(frozen=True)
class KittiErrors:
    """Sequence averages over all segments, and per nominal length.

    ``per_length`` has every requested length as key, each a dict with ``t_err_pct``,
    ``r_err_deg_per_100m`` (NaN when there is no segment of that length) and ``segments``.
    With no segment at all (ground-truth path of at most 100 m) the averages are NaN.
    """

    t_err_pct: float
    r_err_deg_per_100m: float
    segments: int
    per_length: dict[int, dict[str, float | int]] = field(default_factory=dict)


def _check_poses(gt: ArrayLike, est: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    gt_a = np.asarray(gt, dtype=np.float64)
    est_a = np.asarray(est, dtype=np.float64)
    if gt_a.ndim != 3 or gt_a.shape[1:] != (4, 4) or len(gt_a) == 0:
        raise ValueError(f"ground truth must be (N, 4, 4) with N >= 1, got {gt_a.shape}")
    if est_a.shape != gt_a.shape:
        raise ValueError(f"estimate has shape {est_a.shape}, ground truth {gt_a.shape}: frame counts must match")
    return gt_a, est_a


def trajectory_distances(poses: ArrayLike) -> NDArray[np.float64]:
    """Cumulative path length ``(N,)`` along the positions, starting at 0 (devkit: float32)."""
    P = np.asarray(poses, dtype=np.float64)
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def last_frames_from_segment_length(
    dist: NDArray[np.float64], first_frames: ArrayLike, length: float | ArrayLike
) -> NDArray[np.int64]:
    """First ``i >= first`` with ``dist[i] > dist[first] + length``, or -1 when there is none.

    ``dist`` is non-decreasing, so the devkit's linear scan is a right-sided binary search
    (``side="right"`` gives exactly "strictly greater"); for positive lengths no index before
    ``first`` can qualify. Broadcasts ``first_frames`` against ``length``.
    """
    first = np.asarray(first_frames, dtype=np.int64)
    target = dist[first] + np.asarray(length, dtype=np.float64)
    last = np.searchsorted(dist, target, side="right").astype(np.int64)
    last = np.maximum(last, first)  # only matters for length <= 0: the scan starts at first
    return np.where(last < len(dist), last, -1)


def segment_errors(
    gt_poses: ArrayLike,
    est_poses: ArrayLike,
    lengths: tuple[int, ...] | tuple[float, ...] = LENGTHS,
    step_size: int = STEP_SIZE,
) -> SegmentErrors:
    """The devkit's ``calcSequenceErrors``, all segments computed at once."""
    gt, est = _check_poses(gt_poses, est_poses)
    dist = trajectory_distances(gt)
    firsts = np.arange(0, len(gt), step_size, dtype=np.int64)
    lens = np.asarray(lengths, dtype=np.float64)
    lasts = last_frames_from_segment_length(dist, firsts[:, None], lens[None, :])
    valid = lasts >= 0  # row-major nonzero keeps the devkit's (first frame, length) order
    rows, cols = np.nonzero(valid)
    f, l, seg_len = firsts[rows], lasts[rows, cols], lens[cols]

    inv_gt = np.linalg.inv(gt)
    inv_est = np.linalg.inv(est)
    delta_gt = inv_gt[f] @ gt[l]
    delta_est = inv_est[f] @ est[l]
    error = np.linalg.inv(delta_est) @ delta_gt

    d = 0.5 * (error[:, 0, 0] + error[:, 1, 1] + error[:, 2, 2] - 1.0)
    r = np.arccos(np.clip(d, -1.0, 1.0))
    t = np.linalg.norm(error[:, :3, 3], axis=1)
    return SegmentErrors(
        first_frame=f,
        last_frame=l,
        length=seg_len,
        r_err=r / seg_len,
        t_err=t / seg_len,
        speed=seg_len / (0.1 * (l - f + 1)),
    )


def _mean_or_nan(x: NDArray[np.float64]) -> float:
    return float(np.mean(x)) if x.size else math.nan


def kitti_errors(
    gt_poses: ArrayLike,
    est_poses: ArrayLike,
    lengths: tuple[int, ...] = LENGTHS,
    step_size: int = STEP_SIZE,
) -> KittiErrors:
    """Benchmark figures of one sequence: t_err in %, r_err in deg per 100 m, and per length.

    Never raises for a short path: with no segment the averages are NaN and ``segments`` 0.
    """
    seg = segment_errors(gt_poses, est_poses, lengths, step_size)
    per_length: dict[int, dict[str, float | int]] = {}
    for length in lengths:
        m = seg.length == float(length)
        per_length[int(length)] = {
            "t_err_pct": _mean_or_nan(seg.t_err[m]) * 100.0,
            "r_err_deg_per_100m": _mean_or_nan(seg.r_err[m]) * _RAD_TO_DEG * 100.0,
            "segments": int(np.count_nonzero(m)),
        }
    return KittiErrors(
        t_err_pct=_mean_or_nan(seg.t_err) * 100.0,
        r_err_deg_per_100m=_mean_or_nan(seg.r_err) * _RAD_TO_DEG * 100.0,
        segments=len(seg),
        per_length=per_length,
    )
