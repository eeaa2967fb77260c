"""Undoing the rolling sweep: exact against per-point SE(3) exponentials, and on a simulated MCAP
drive with per-point times, deskewing (the default) lowers the error in a fast turn."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inaf_batch
from inaf_batch.geometry import se3
from inaf_batch.registration.deskew import deskew
from inaf_batch.simulate import simulate


def test_deskew_is_the_interpolated_pose_of_each_point():
    rng = np.random.default_rng(0)
    points = rng.normal(scale=20.0, size=(500, 3))
    times = rng.uniform(-0.05, 0.05, size=500)
    motion = se3.se3_exp(np.array([0.02, -0.01, 0.08, 1.2, 0.1, -0.05]))
    out = deskew(points, times, motion)
    for i in range(0, 500, 25):
        pose = se3.se3_exp(times[i] / 0.1 * se3.se3_log(motion))
        assert np.allclose(out[i], pose[:3, :3] @ points[i] + pose[:3, 3], atol=1e-12)
    assert np.allclose(deskew(points, times, np.eye(4)), points)
    assert np.allclose(deskew(points, np.zeros(500), motion), points)


@pytest.fixture(scope="module")
def drive_from_standstill(tmp_path_factory):
    """KITTI 07's start (standstill, then up to about 8 m/s), simulated with per-point times."""
    out = tmp_path_factory.mktemp("drive")
    return simulate("kitti:07", out, frames="0:120", fmt="mcap", seed=0).path


def _ate(path, tmp, deskewed: bool) -> float:
    name = "on" if deskewed else "off"
    inaf_batch.run(path, pipeline="icp", out=tmp / name, cache_dir=tmp / "cache", overrides=[f"ingest.deskew={str(deskewed).lower()}"])
    return json.loads((tmp / name / "metrics.json").read_text())["ate_rmse_m"]


def test_deskewing_lowers_the_drift(drive_from_standstill, tmp_path):
    on = _ate(drive_from_standstill, tmp_path, True)
    off = _ate(drive_from_standstill, tmp_path, False)
    assert on < 0.6 * off, (on, off)
