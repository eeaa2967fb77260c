"""PointCloud2 encoding: every layout on a real KITTI scan, decoded back with numpy from the
message's own fields (a dtype built here, not the module's) and with struct at the documented
byte offsets."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from inaf_batch.sources import pointcloud2 as pc2
from inaf_batch.sources.pointcloud2 import LAYOUTS, PointField, encode, structured_dtype

from .conftest import REAL_KITTI

# name -> (point_step, [(field, offset, ROS datatype code)]), as the module's docstring documents.
F32, U16, U32 = 7, 4, 6
EXPECTED = {
    "xyzi": (16, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32)]),
    "velodyne": (32, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("ring", 20, U16), ("time", 24, F32)]),
    "velodyne_packed": (22, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 12, F32), ("ring", 16, U16), ("time", 18, F32)]),
    "ouster": (48, [("x", 0, F32), ("y", 4, F32), ("z", 8, F32), ("intensity", 16, F32), ("t", 20, U32),
                    ("reflectivity", 24, U16), ("ring", 26, U16), ("ambient", 28, U16), ("range", 32, U32)]),
}
ROS_TO_NUMPY = {1: "i1", 2: "u1", 3: "<i2", 4: "<u2", 5: "<i4", 6: "<u4", 7: "<f4", 8: "<f8"}


def decode(cloud) -> np.ndarray:
    """What a reader does: a structured dtype from the message's fields and point_step."""
    dtype = np.dtype({
        "names": [f.name for f in cloud.fields],
        "formats": [ROS_TO_NUMPY[f.datatype] for f in cloud.fields],
        "offsets": [f.offset for f in cloud.fields],
        "itemsize": cloud.point_step,
    })
    return np.frombuffer(cloud.data, dtype=dtype, count=cloud.width * cloud.height)


@pytest.fixture(scope="module")
def scan():
    points = np.fromfile(REAL_KITTI / "sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    point_time = ((np.pi - azimuth) / (2 * np.pi) * 0.1).astype(np.float32)  # a 10 Hz sweep
    elevation = np.arctan2(points[:, 2], np.linalg.norm(points[:, :2], axis=1))
    ring = np.clip(np.round((elevation + 0.43) / 0.0077), 0, 63).astype(np.uint16)
    return points, point_time, ring


def test_datatype_codes_are_ros():
    assert (pc2.INT8, pc2.UINT8, pc2.INT16, pc2.UINT16, pc2.INT32, pc2.UINT32, pc2.FLOAT32, pc2.FLOAT64) == tuple(range(1, 9))
    for code, numpy_name in ROS_TO_NUMPY.items():
        assert pc2.DATATYPES[code] == np.dtype(numpy_name).newbyteorder("=")


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_layouts_are_as_documented(name):
    step, fields = EXPECTED[name]
    layout = LAYOUTS[name]
    assert layout.point_step == step
    assert [(f.name, f.offset, f.datatype, f.count) for f in layout.fields] == [(n, o, d, 1) for n, o, d in fields]
    assert set(LAYOUTS) == set(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_encode_decodes_back_to_the_same_values(scan, name):
    points, point_time, ring = scan
    cloud = encode(points, point_time, ring, layout=name)
    n = len(points)
    step = EXPECTED[name][0]
    assert (cloud.width, cloud.height, cloud.point_step, cloud.row_step) == (n, 1, step, step * n)
    assert len(cloud.data) == cloud.row_step * cloud.height and isinstance(cloud.data, bytes)
    assert cloud.is_bigendian is False and cloud.is_dense is True

    out = decode(cloud)
    for i, axis in enumerate(("x", "y", "z", "intensity")):
        assert np.array_equal(out[axis], points[:, i])
    if name in ("velodyne", "velodyne_packed"):
        assert np.array_equal(out["ring"], ring)
        assert np.array_equal(out["time"], point_time)
    if name == "ouster":
        assert np.array_equal(out["ring"], ring)
        assert np.array_equal(out["t"], np.rint(point_time.astype(np.float64) * 1e9).astype(np.uint32))
        ranges_mm = np.rint(np.linalg.norm(points[:, :3].astype(np.float64), axis=1) * 1e3)
        assert np.array_equal(out["range"], ranges_mm.astype(np.uint32))
        assert not out["reflectivity"].any() and not out["ambient"].any()
    assert np.array_equal(out, np.frombuffer(cloud.data, dtype=cloud.dtype))  # the module's dtype agrees


@pytest.mark.parametrize("name", ["velodyne", "velodyne_packed"])
def test_bytes_sit_at_the_documented_offsets(scan, name):
    points, point_time, ring = scan
    cloud = encode(points, point_time, ring, layout=name)
    step, fields = EXPECTED[name]
    offsets = {f: o for f, o, _ in fields}
    for k in (0, 1, 777, len(points) - 1):
        base = k * step
        assert struct.unpack_from("<3f", cloud.data, base) == tuple(points[k, :3].tolist())
        assert struct.unpack_from("<f", cloud.data, base + offsets["intensity"])[0] == points[k, 3]
        assert struct.unpack_from("<H", cloud.data, base + offsets["ring"])[0] == ring[k]
        assert struct.unpack_from("<f", cloud.data, base + offsets["time"])[0] == point_time[k]
    if name == "velodyne":  # padding: 12-15, 22-23, 28-31 of every point, all zero
        raw = np.frombuffer(cloud.data, dtype=np.uint8).reshape(-1, 32)
        assert not raw[:, 12:16].any() and not raw[:, 22:24].any() and not raw[:, 28:32].any()


def test_encoding_is_deterministic_and_xyzi_needs_no_time_or_ring(scan):
    points, point_time, ring = scan
    assert encode(points, point_time, ring).data == encode(points.copy(), point_time.copy(), ring.copy()).data
    cloud = encode(points, layout="xyzi")
    assert cloud.data == np.ascontiguousarray(points, dtype="<f4").tobytes()  # the KITTI .bin bytes


def test_missing_or_bad_inputs_are_refused(scan):
    points, point_time, ring = scan
    with pytest.raises(ValueError, match="ring"):
        encode(points, point_time, None, layout="velodyne")
    with pytest.raises(ValueError, match="time"):
        encode(points, None, ring, layout="velodyne_packed")
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        encode(points[:, :3], point_time, ring)
    with pytest.raises(ValueError, match="shape"):
        encode(points, point_time[:-1], ring)
    with pytest.raises(ValueError, match="do not fit"):
        encode(points, point_time, ring.astype(np.int64) + 70000)
    with pytest.raises(ValueError, match="do not fit"):  # ouster's t is unsigned ns
        encode(points, point_time - 0.05, ring, layout="ouster")
    with pytest.raises(ValueError, match="unknown point layout"):
        encode(points, point_time, ring, layout="livox")


def test_non_finite_points_clear_is_dense(scan):
    points, point_time, ring = scan
    broken = points[:100].copy()
    broken[5, 1] = np.nan
    cloud = encode(broken, point_time[:100], ring[:100])
    assert cloud.is_dense is False
    assert np.isnan(decode(cloud)["y"][5])


def test_structured_dtype_checks_the_fields():
    with pytest.raises(ValueError, match="does not fit"):
        structured_dtype([PointField("x", 0, 7), PointField("y", 4, 8)], 8)
    with pytest.raises(ValueError, match="duplicate"):
        structured_dtype([PointField("x", 0, 7), PointField("x", 4, 7)], 8)
    with pytest.raises(ValueError, match="datatype"):
        PointField("x", 0, 9)
    big = structured_dtype([PointField("x", 0, 7), PointField("n", 4, 4, 3)], 12, is_bigendian=True)
    assert big["x"] == np.dtype(">f4") and big["n"].shape == (3,) and big.itemsize == 12
