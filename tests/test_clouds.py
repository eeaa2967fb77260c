"""PLY and PCD maps written by numpy, read back by Open3D, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from inaf_batch.io import clouds


@pytest.mark.parametrize("write, suffix", [(clouds.write_ply, "ply"), (clouds.write_pcd, "pcd")])
def test_open3d_reads_back_every_point_and_intensity(tmp_path, monkeypatch, write, suffix) -> None:
    import open3d as o3d

    monkeypatch.setattr(clouds, "_CHUNK", 1000)  # several chunks, the last one partial
    rng = np.random.default_rng(0)
    points = (rng.normal(size=(2345, 3)) * 50).astype(np.float32)
    intensity = rng.random(2345).astype(np.float32)
    path = tmp_path / f"map.{suffix}"
    write(path, [points[:, 0], points[:, 1], points[:, 2], intensity])
    cloud = o3d.t.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(cloud.point.positions.numpy(), points)
    np.testing.assert_array_equal(cloud.point.intensity.numpy()[:, 0], intensity)
    last_header_line = b"end_header\n" if suffix == "ply" else b"DATA binary\n"
    assert len(path.read_bytes().split(last_header_line, 1)[1]) == 2345 * 16  # then exactly 16 bytes a point


def test_an_empty_map_is_a_valid_file(tmp_path) -> None:
    import open3d as o3d

    empty = np.zeros(0, dtype=np.float32)
    clouds.write_ply(tmp_path / "map.ply", [empty] * 4)
    assert o3d.t.io.read_point_cloud(str(tmp_path / "map.ply")).point.positions.shape[0] == 0


def test_columns_must_be_four_of_one_length(tmp_path) -> None:
    with pytest.raises(ValueError, match="4 columns"):
        clouds.write_pcd(tmp_path / "map.pcd", [np.zeros(3)] * 3)
    with pytest.raises(ValueError, match="different lengths"):
        clouds.write_pcd(tmp_path / "map.pcd", [np.zeros(3)] * 3 + [np.zeros(2)])
