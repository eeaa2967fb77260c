"""The vertical-angle correction: on arrays, and as the ingest option a user sets for real KITTI."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq

import inaf_batch
from inaf_batch.geometry.elevation import raise_elevation
from inaf_batch.sources.kitti import read_bin
from tests.conftest import REAL_KITTI
from tests.test_cli import cli


def _spherical(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rho = np.hypot(xyz[:, 0], xyz[:, 1])
    return np.linalg.norm(xyz, axis=1), np.arctan2(xyz[:, 1], xyz[:, 0]), np.degrees(np.arctan2(xyz[:, 2], rho))


def test_each_return_rises_by_the_offset_keeping_range_azimuth_and_intensity():
    scan = read_bin(REAL_KITTI / "sequences/00/velodyne/000000.bin")
    corrected = raise_elevation(scan, 0.205)
    r0, azimuth0, elevation0 = _spherical(scan[:, :3].astype(np.float64))
    r1, azimuth1, elevation1 = _spherical(corrected[:, :3].astype(np.float64))
    moving = r0 > 1.0
    assert np.allclose(elevation1[moving] - elevation0[moving], 0.205, atol=1e-3)
    assert np.allclose(r1[moving], r0[moving], rtol=1e-5) and np.allclose(azimuth1[moving], azimuth0[moving], atol=1e-5)
    assert np.array_equal(corrected[:, 3], scan[:, 3]) and corrected.dtype == scan.dtype
    assert raise_elevation(scan, 0.0) is scan
    on_axis = np.array([[0.0, 0.0, 2.0, 0.5]], dtype=np.float32)
    assert np.array_equal(raise_elevation(on_axis, 0.3), on_axis)


def test_the_ingest_option_corrects_the_cached_scans(kitti_copy, tmp_path):
    root = kitti_copy(2)
    tables = {}
    for offset in (0.0, 0.205):
        result = inaf_batch.run(root, sequence="00", pipeline="icp", until="ingest", out=tmp_path / f"out{offset}",
                                cache_dir=tmp_path / "cache", overrides={"ingest.vertical_offset_deg": offset})
        (record,) = result.records
        tables[offset] = pq.read_table(next((tmp_path / "cache" / "ingest" / record.key).glob("*.parquet")))
    raw, corrected = (np.c_[[t.column(c)[0].values.to_numpy() for c in "xyz"]].T for t in (tables[0.0], tables[0.205]))
    assert np.allclose(corrected, raise_elevation(raw, 0.205), atol=1e-5) and not np.allclose(corrected, raw)


def test_an_offset_beyond_a_calibration_error_is_refused(kitti_copy, tmp_path):
    done = cli("run", "--pipeline", "icp", "--input", kitti_copy(2), "--sequence", "00", "--out", tmp_path / "out",
               "--cache-dir", tmp_path / "cache", "--set", "ingest.vertical_offset_deg=5")
    assert done.returncode == 2 and "vertical_offset_deg" in done.stderr and len(done.stderr.strip().splitlines()) == 1
