"""KITTI odometry metric, ATE/RPE and the metrics report.

The KITTI metric is checked three ways: hand-computed cases, the strict-inequality rule of the
devkit, and agreement with a literal loop-by-loop transcription of ``evaluate_odometry.cpp``
(written here, sharing no code with the module) on real KITTI ground truth with injected drift.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from inaf_batch.evaluation import kitti_metric as km
from inaf_batch.evaluation.ate_rpe import ate_rmse, rmse, rpe, rpe_rmse, umeyama_alignment
from inaf_batch.evaluation.report import (
    SHORT_PATH_NOTE,
    compute_metrics,
    gate_departures,
    metrics_markdown,
    plot_fusion_weights,
    plot_segment_errors,
    plot_top_view,
)
from inaf_batch.geometry import se3

GT_DIR = Path(__file__).resolve().parents[1] / "inaf_batch" / "data" / "kitti_gt_poses"
DEG = 180.0 / math.pi


# --------------------------------------------------------------------------- devkit transcription
# A literal port of devkit_odometry/cpp/evaluate_odometry.cpp (calcSequenceErrors and friends),
# kept loop-by-loop on purpose. Matrix::inv there is a general inverse: np.linalg.inv.

DEVKIT_LENGTHS = [100, 200, 300, 400, 500, 600, 700, 800]
DEVKIT_NUM_LENGTHS = 8


def devkit_load_poses(file_name):
    poses = []
    with open(file_name) as fp:
        for line in fp:
            v = [float(x) for x in line.split()]
            if len(v) == 12:
                P = np.eye(4)
                for r in range(3):
                    for c in range(4):
                        P[r, c] = v[r * 4 + c]
                poses.append(P)
    return poses


def devkit_trajectory_distances(poses):
    dist = [0.0]
    for i in range(1, len(poses)):
        P1 = poses[i - 1]
        P2 = poses[i]
        dx = P1[0, 3] - P2[0, 3]
        dy = P1[1, 3] - P2[1, 3]
        dz = P1[2, 3] - P2[2, 3]
        dist.append(dist[i - 1] + math.sqrt(dx * dx + dy * dy + dz * dz))
    return dist


def devkit_last_frame_from_segment_length(dist, first_frame, length):
    for i in range(first_frame, len(dist)):
        if dist[i] > dist[first_frame] + length:
            return i
    return -1


def devkit_rotation_error(pose_error):
    a = pose_error[0, 0]
    b = pose_error[1, 1]
    c = pose_error[2, 2]
    d = 0.5 * (a + b + c - 1.0)
    return math.acos(max(min(d, 1.0), -1.0))


def devkit_translation_error(pose_error):
    dx = pose_error[0, 3]
    dy = pose_error[1, 3]
    dz = pose_error[2, 3]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def devkit_calc_sequence_errors(poses_gt, poses_result):
    err = []
    step_size = 10
    dist = devkit_trajectory_distances(poses_gt)
    for first_frame in range(0, len(poses_gt), step_size):
        for i in range(DEVKIT_NUM_LENGTHS):
            length = DEVKIT_LENGTHS[i]
            last_frame = devkit_last_frame_from_segment_length(dist, first_frame, length)
            if last_frame == -1:
                continue
            pose_delta_gt = np.linalg.inv(poses_gt[first_frame]) @ poses_gt[last_frame]
            pose_delta_result = np.linalg.inv(poses_result[first_frame]) @ poses_result[last_frame]
            pose_error = np.linalg.inv(pose_delta_result) @ pose_delta_gt
            r_err = devkit_rotation_error(pose_error)
            t_err = devkit_translation_error(pose_error)
            num_frames = float(last_frame - first_frame + 1)
            speed = length / (0.1 * num_frames)
            err.append((first_frame, r_err / length, t_err / length, length, speed, last_frame))
    return err


def devkit_save_stats(err):
    t_err = 0.0
    r_err = 0.0
    for e in err:
        t_err += e[2]
        r_err += e[1]
    num = len(err)
    return t_err / num, r_err / num


def devkit_error_per_length(err):
    """saveErrorPlots' length loop, without its 'at least 3 values' filter (we compare counts)."""
    out = {}
    for i in range(DEVKIT_NUM_LENGTHS):
        t_err = 0.0
        r_err = 0.0
        num = 0
        for e in err:
            if abs(e[3] - DEVKIT_LENGTHS[i]) < 1.0:
                t_err += e[2]
                r_err += e[1]
                num += 1
        if num > 0:
            out[DEVKIT_LENGTHS[i]] = (t_err / num, r_err / num, num)
    return out


# --------------------------------------------------------------------------- helpers


def straight_line(n_frames: int, step: float = 1.0) -> np.ndarray:
    """Camera-frame KITTI-style poses driving along +z, identity rotations."""
    P = np.tile(np.eye(4), (n_frames, 1, 1))
    P[:, 2, 3] = step * np.arange(n_frames)
    return P


def rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def inject_drift(gt: np.ndarray, yaw_per_frame: float, scale: float, seed: int) -> np.ndarray:
    """Estimate from GT motions: a constant yaw-rate bias, a scale error, seeded noise."""
    rng = np.random.default_rng(seed)
    rel = se3.relative_poses(gt)
    est_rel = rel.copy()
    noise_r = se3.so3_exp(rng.normal(scale=2e-4, size=(len(gt), 3)))
    noise_t = rng.normal(scale=0.01, size=(len(gt), 3))
    # The GT rotations are only orthonormal to ~1e-7 (det ~ 1 - 1e-7 on sequence 03); without
    # re-orthonormalising, that scale compounds over the product and makes the devkit's acos
    # rotation error clip to 0 on whole segments.
    est_rel[1:, :3, :3] = se3.orthonormalize(rot_y(yaw_per_frame) @ rel[1:, :3, :3] @ noise_r[1:])
    est_rel[1:, :3, 3] = (1.0 + scale) * rel[1:, :3, 3] + noise_t[1:]
    start = gt[0].copy()
    start[:3, :3] = se3.orthonormalize(start[:3, :3])
    return se3.integrate(est_rel, start=start)


def load_gt(seq: str, frames: int | None = None) -> np.ndarray:
    poses = np.array(devkit_load_poses(GT_DIR / f"{seq}.txt"))
    return poses if frames is None else poses[:frames]


# --------------------------------------------------------------------------- hand-computed cases


def test_trajectory_distances_start_at_zero_and_accumulate():
    P = straight_line(4, step=2.0)
    P[3, 0, 3] = 3.0  # last step: (3, 0, 2) -> length sqrt(13)
    np.testing.assert_allclose(km.trajectory_distances(P), [0.0, 2.0, 4.0, 4.0 + math.sqrt(13.0)])


def test_last_frame_is_strictly_greater_like_the_devkit():
    dist = np.arange(11, dtype=np.float64)  # dist[i] == i
    # dist[5] == 0 + 5 is not "greater": the devkit goes on to frame 6.
    np.testing.assert_array_equal(km.last_frames_from_segment_length(dist, [0, 2, 4, 5], 5.0), [6, 8, 10, -1])
    # Plateaus (standing still) and a jump: the first index past the target.
    dist = np.array([0.0, 0.0, 0.0, 1.0, 1.0, 7.0, 7.0, 9.0])
    np.testing.assert_array_equal(km.last_frames_from_segment_length(dist, [0, 1, 3, 4, 5], 1.0), [5, 5, 5, 5, 7])
    for first in range(len(dist)):
        for length in (0.5, 1.0, 6.0, 7.0, 8.0):
            expected = devkit_last_frame_from_segment_length(list(dist), first, length)
            assert km.last_frames_from_segment_length(dist, first, length) == expected


def test_straight_line_with_constant_scale_drift():
    # 1000 m along z in 1 m steps; the estimate is 1 % too long everywhere. Because a segment
    # ends at the first frame strictly beyond first + L, it spans L + 1 m here, so the error
    # of each segment is 0.01 * (L + 1) / L, not exactly 1 %.
    gt = straight_line(1001)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    errors = km.kitti_errors(gt, est)

    # Segments per length: first frames 0, 10, ... with first + L + 1 <= 1000.
    counts = {100: 90, 200: 80, 300: 70, 400: 60, 500: 50, 600: 40, 700: 30, 800: 20}
    assert errors.segments == sum(counts.values()) == 440
    expected_total = sum(c * (L + 1) / L for L, c in counts.items()) / 440  # in percent
    assert errors.t_err_pct == pytest.approx(expected_total, rel=1e-9, abs=0)
    assert abs(errors.t_err_pct - 1.0) > 1e-3  # the discretisation effect is real
    assert errors.r_err_deg_per_100m == 0.0
    for L, c in counts.items():
        assert errors.per_length[L]["segments"] == c
        assert errors.per_length[L]["t_err_pct"] == pytest.approx((L + 1) / L, rel=1e-9, abs=0)
        assert errors.per_length[L]["r_err_deg_per_100m"] == 0.0


def test_scale_drift_approaches_one_percent_with_fine_sampling():
    # 0.1 m steps: each segment spans L + 0.1 m, so t_err -> 1 % as the sampling gets finer.
    gt = straight_line(9001, step=0.1)
    est = gt.copy()
    est[:, :3, 3] *= 1.01
    errors = km.kitti_errors(gt, est)
    for L in km.LENGTHS:
        assert errors.per_length[L]["t_err_pct"] == pytest.approx((L + 0.1) / L, rel=1e-9)
    assert errors.per_length[800]["t_err_pct"] - 1.0 < 2e-4


def test_hand_built_150m_case():
    # Ground truth: 150 m along z, 1 m steps, no rotation. Only L = 100 fits, with first
    # frames 0, 10, 20, 30, 40 (last = first + 101 <= 150): 5 segments.
    # Estimate: drifts 0.01 m sideways (x) per frame, and from frame 60 on is yawed by phi.
    # Every segment starts before 60 and ends after it, so
    #   delta_gt  = [I, (0, 0, 101)],   delta_est = [R_y(phi), (1.01, 0, 101)]
    #   E = inv(delta_est) delta_gt = [R^T, R^T (-1.01, 0, 0)]
    # giving t_err = 1.01 / 100 and r_err = phi / 100 for each of the 5 segments.
    phi = 0.02
    gt = straight_line(151)
    est = gt.copy()
    est[:, 0, 3] = 0.01 * np.arange(151)
    est[60:, :3, :3] = rot_y(phi)
    errors = km.kitti_errors(gt, est)
    assert errors.segments == 5
    assert errors.t_err_pct == pytest.approx(1.01, rel=1e-12)
    assert errors.r_err_deg_per_100m == pytest.approx(phi / 100 * DEG * 100, rel=1e-9)
    assert errors.per_length[100]["segments"] == 5
    assert errors.per_length[100]["t_err_pct"] == pytest.approx(1.01, rel=1e-12)
    assert errors.per_length[200]["segments"] == 0
    assert math.isnan(errors.per_length[200]["t_err_pct"])

    seg = km.segment_errors(gt, est)
    np.testing.assert_array_equal(seg.first_frame, [0, 10, 20, 30, 40])
    np.testing.assert_array_equal(seg.last_frame, [101, 111, 121, 131, 141])
    np.testing.assert_allclose(seg.r_err, phi / 100, rtol=1e-9)
    np.testing.assert_allclose(seg.speed, 100 / (0.1 * 102))


def test_averages_are_over_all_segments_not_per_length():
    # Per-length means 1.01 % (5 segments at 100 m) and other values at 200 m would give a
    # different number if averaged per length first; check the segment-weighted mean.
    gt = straight_line(251)
    est = gt.copy()
    est[:, :3, 3] *= 1.02
    e = km.kitti_errors(gt, est)
    n100, n200 = e.per_length[100]["segments"], e.per_length[200]["segments"]
    assert (n100, n200) == (15, 5)
    weighted = (n100 * e.per_length[100]["t_err_pct"] + n200 * e.per_length[200]["t_err_pct"]) / 20
    assert e.t_err_pct == pytest.approx(weighted, rel=1e-12)
    unweighted = (e.per_length[100]["t_err_pct"] + e.per_length[200]["t_err_pct"]) / 2
    assert abs(e.t_err_pct - unweighted) > 1e-4


@pytest.mark.parametrize("n_frames", [1, 2, 50, 101])
def test_short_path_gives_nan_and_no_segments(n_frames):
    # 101 frames of 1 m is exactly 100 m: no frame lies strictly beyond 100 m.
    gt = straight_line(n_frames)
    e = km.kitti_errors(gt, gt)
    assert e.segments == 0
    assert math.isnan(e.t_err_pct) and math.isnan(e.r_err_deg_per_100m)
    assert all(v["segments"] == 0 for v in e.per_length.values())
    assert sorted(e.per_length) == list(km.LENGTHS)


def test_frame_count_mismatch_is_refused():
    with pytest.raises(ValueError, match="frame counts"):
        km.kitti_errors(straight_line(200), straight_line(199))


def test_identical_trajectories_have_zero_error():
    gt = load_gt("04")
    e = km.kitti_errors(gt, gt)
    assert e.segments > 0
    assert e.t_err_pct < 1e-10
    assert e.r_err_deg_per_100m < 1e-5  # acos of a trace within rounding of 3


# --------------------------------------------------------------------------- vs the devkit


@pytest.mark.parametrize(
    ("seq", "frames", "yaw", "scale", "seed"),
    [("04", None, 1e-4, 0.01, 4), ("03", None, -1.5e-4, -0.015, 3), ("00", 1500, 8e-5, 0.02, 0)],
)
def test_agrees_with_devkit_transcription_on_real_kitti_gt(seq, frames, yaw, scale, seed):
    gt = load_gt(seq, frames)
    assert len(gt) == {"04": 271, "03": 801, "00": 1500}[seq]
    est = inject_drift(gt, yaw, scale, seed)
    assert not np.allclose(est, gt)

    reference = devkit_calc_sequence_errors(list(gt), list(est))
    ref_t, ref_r = devkit_save_stats(reference)
    ref_per_length = devkit_error_per_length(reference)

    errors = km.kitti_errors(gt, est)
    assert errors.segments == len(reference)
    assert errors.t_err_pct == pytest.approx(ref_t * 100, rel=1e-6)
    assert errors.r_err_deg_per_100m == pytest.approx(ref_r * DEG * 100, rel=1e-6)
    for length, (t, r, num) in ref_per_length.items():
        assert errors.per_length[length]["segments"] == num
        assert errors.per_length[length]["t_err_pct"] == pytest.approx(t * 100, rel=1e-6)
        assert errors.per_length[length]["r_err_deg_per_100m"] == pytest.approx(r * DEG * 100, rel=1e-6)
    for length in set(km.LENGTHS) - set(ref_per_length):
        assert errors.per_length[length]["segments"] == 0

    seg = km.segment_errors(gt, est)
    np.testing.assert_array_equal(seg.first_frame, [e[0] for e in reference])
    np.testing.assert_array_equal(seg.last_frame, [e[5] for e in reference])
    np.testing.assert_allclose(seg.t_err, [e[2] for e in reference], rtol=1e-6)
    np.testing.assert_allclose(seg.r_err, [e[1] for e in reference], rtol=1e-6)
    np.testing.assert_allclose(seg.speed, [e[4] for e in reference], rtol=1e-12)
    # The injected drift is large enough to be measured, not lost in rounding.
    assert errors.t_err_pct > 0.5 and errors.r_err_deg_per_100m > 0.05


# --------------------------------------------------------------------------- ATE / RPE


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    return se3.so3_exp(rng.normal(size=3))


def test_umeyama_recovers_rigid_and_similarity_transforms():
    rng = np.random.default_rng(7)
    x = rng.normal(scale=20.0, size=(100, 3))
    R, t = random_rotation(rng), rng.normal(scale=5.0, size=3)
    R_hat, t_hat, s_hat = umeyama_alignment(x, x @ R.T + t)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)
    assert s_hat == 1.0
    R_hat, t_hat, s_hat = umeyama_alignment(x, 1.7 * x @ R.T + t, with_scale=True)
    assert s_hat == pytest.approx(1.7, rel=1e-12)
    np.testing.assert_allclose(R_hat, R, atol=1e-12)
    np.testing.assert_allclose(t_hat, t, atol=1e-10)


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(8)
    x = rng.normal(size=(50, 3))
    mirrored = x * np.array([1.0, 1.0, -1.0])  # best orthogonal fit is the mirror, det -1
    R, _, _ = umeyama_alignment(x, mirrored)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_ate_is_zero_for_a_rigidly_moved_trajectory():
    rng = np.random.default_rng(9)
    gt = load_gt("04")
    M = se3.make_pose(random_rotation(rng), rng.normal(scale=100.0, size=3))
    est = M @ gt
    assert np.max(np.abs(est[:, :3, 3] - gt[:, :3, 3])) > 10.0
    assert ate_rmse(gt, est) < 1e-9


def test_ate_of_known_noise():
    # Noise orthogonal to every rigid correction (zero mean, no cross-covariance with the
    # positions), so the optimal alignment is the identity and the ATE is the noise RMS.
    rng = np.random.default_rng(10)
    gt = load_gt("04")
    p = gt[:, :3, 3]
    Q = np.column_stack([np.ones(len(p)), p - p.mean(axis=0)])
    noise = rng.normal(scale=0.3, size=p.shape)
    noise -= Q @ np.linalg.lstsq(Q, noise, rcond=None)[0]
    est = gt.copy()
    est[:, :3, 3] += noise
    expected = math.sqrt(np.mean(np.sum(noise**2, axis=1)))
    assert expected > 0.4
    assert ate_rmse(gt, est) == pytest.approx(expected, rel=1e-9)


def test_rpe_identical_is_zero_and_known_offsets():
    gt = load_gt("04")
    trans, rot = rpe(gt, gt)
    assert trans.shape == rot.shape == (270,)
    assert np.max(trans) < 1e-12 and np.max(rot) < 1e-9

    # Per step the estimate moves 1.1 m instead of 1 m and turns an extra 0.01 rad about y.
    gt = straight_line(20)
    rel = se3.relative_poses(gt)
    est_rel = rel.copy()
    est_rel[1:, 2, 3] = 1.1
    est_rel[1:, :3, :3] = rot_y(0.01)
    est = se3.integrate(est_rel)
    trans, rot = rpe(gt, est)
    np.testing.assert_allclose(trans, 0.1, rtol=1e-9)
    np.testing.assert_allclose(rot, math.degrees(0.01), rtol=1e-9)
    t_rmse, r_rmse = rpe_rmse(gt, est)
    assert t_rmse == pytest.approx(0.1, rel=1e-9)
    assert r_rmse == pytest.approx(math.degrees(0.01), rel=1e-9)
    # delta = 2 pairs frames two apart: two steps of error each.
    trans2, rot2 = rpe(gt, est, delta=2)
    assert trans2.shape == (18,)
    np.testing.assert_allclose(rot2, math.degrees(0.02), rtol=1e-9)


def test_rmse_and_rpe_edge_cases():
    assert rmse([3.0, 4.0]) == pytest.approx(math.sqrt(12.5))
    assert math.isnan(rmse([]))
    trans, rot = rpe(straight_line(1), straight_line(1))
    assert trans.size == 0 and rot.size == 0
    with pytest.raises(ValueError):
        rpe(straight_line(5), straight_line(5), delta=0)


# --------------------------------------------------------------------------- report

REPORT_KEYS = {
    "t_err_pct",
    "r_err_deg_per_100m",
    "ate_rmse_m",
    "rpe_trans_m",
    "rpe_rot_deg",
    "frames",
    "path_length_m",
    "fps",
    "per_length",
    "segments",
}


def test_compute_metrics_on_a_long_path():
    gt = load_gt("04")
    est = inject_drift(gt, 2e-5, 0.01, 4)
    m = compute_metrics(gt, est, fps=12.5)
    assert set(m) == REPORT_KEYS
    assert list(m["per_length"]) == ["100", "200", "300", "400", "500", "600", "700", "800"]
    direct = km.kitti_errors(gt, est)
    assert m["t_err_pct"] == direct.t_err_pct and m["segments"] == direct.segments
    assert m["frames"] == 271 and m["fps"] == 12.5
    assert m["path_length_m"] == pytest.approx(km.trajectory_distances(gt)[-1])
    assert m["path_length_m"] > 390  # sequence 04 is ~394 m
    assert m["per_length"]["800"] == {"t_err_pct": None, "r_err_deg_per_100m": None, "segments": 0}
    assert m["per_length"]["100"]["segments"] > 0
    json.dumps(m, allow_nan=False)  # NaN would raise here

    md = metrics_markdown(m, "KITTI 04")
    assert md.startswith("## KITTI 04\n")
    assert f"| KITTI translational error (%) | {m['t_err_pct']:.4f} |" in md
    assert "| 300 |" in md and "| 800 | 0 | n/a | n/a |" in md
    assert "Note:" not in md


def test_compute_metrics_on_a_short_path_adds_the_note():
    gt = straight_line(60)
    m = compute_metrics(gt, gt, fps=None)
    assert set(m) == REPORT_KEYS | {"note"}
    assert m["note"] == SHORT_PATH_NOTE
    assert m["t_err_pct"] is None and m["r_err_deg_per_100m"] is None and m["segments"] == 0
    assert m["fps"] is None
    assert m["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)
    json.dumps(m, allow_nan=False)
    md = metrics_markdown(m, "short")
    assert "> Note: " + SHORT_PATH_NOTE in md
    assert "| KITTI translational error (%) | n/a |" in md


def test_plots_write_png_files(tmp_path):
    gt = load_gt("04")
    est = inject_drift(gt, 2e-5, 0.01, 4)
    top = tmp_path / "top.png"
    plot_top_view(gt, est, top, "KITTI 04")
    seg = tmp_path / "seg.png"
    plot_segment_errors(compute_metrics(gt, est, None)["per_length"], seg)
    empty = tmp_path / "empty.png"
    plot_segment_errors(km.kitti_errors(straight_line(10), straight_line(10)).per_length, empty)
    for f in (top, seg, empty):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError):
        plot_top_view(gt, est, tmp_path / "bad.png", "bad", plane=("x", "w"))


def test_gate_departures_are_the_spans_under_one_half_in_frame_numbers():
    frames = np.arange(100, 112)
    share = np.array([0.9, 0.4, 0.3, 0.6, 0.95, 0.1, 0.2, 0.2, 0.7, 0.9, 0.9, 0.3])
    assert gate_departures(frames, share) == [(101, 102), (105, 107), (111, 111)]
    assert gate_departures(frames, np.ones(12)) == []


@pytest.mark.parametrize("columns", [2, 8])
def test_the_fusion_weights_plot_takes_branch_weights_and_a_motion_gate(tmp_path, columns):
    """Two columns: the branches' mean gates; eight: INAF's motion gate after them, on a panel of its own."""
    n = 60
    weights = np.full((n, columns), 0.95)
    if columns == 8:
        weights[20:40, 2] = 0.05  # DL-PE's forward motion on a tunnel straight
    path = tmp_path / "w.png"
    plot_fusion_weights(np.arange(n), weights, np.full(n, 10.0), np.zeros(n), path, "run", {"leaves ICP": 20})
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
