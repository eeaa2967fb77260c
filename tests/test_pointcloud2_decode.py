"""PointCloud2 decoding: every datatype and byte order, odd field orders and padding, row padding,
organised clouds with NaN points, per-point time in every unit (relative and absolute), the
errors, and a fuzz test (random field tables and bytes: a cloud or a CloudError, nothing else).

Payloads are built here with numpy dtypes written out by hand (not the module's
``structured_dtype``), so the decoder is checked against an independent layout."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from inaf_batch.sources import pointcloud2 as pc2
from inaf_batch.sources.pointcloud2 import LAYOUTS, CloudError, PointField, check, decode, encode

from .conftest import REAL_KITTI

CODES = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
STAMP_NS = 1_317_384_506_123_456_789  # an absolute stamp (KITTI raw's era), ns since the epoch


@pytest.fixture(scope="module")
def real():
    points = np.fromfile(REAL_KITTI / "sequences/00/velodyne/000000.bin", dtype=np.float32).reshape(-1, 4)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    point_time = ((np.pi - azimuth) / (2 * np.pi) * 0.1).astype(np.float32)
    ring = (np.arange(len(points)) % 64).astype(np.uint16)
    return points, point_time, ring


def payload(columns: dict[str, tuple[str, int, np.ndarray]], point_step: int, big: bool = False) -> tuple[list[PointField], bytes]:
    """columns: name -> (numpy type code like 'f4', offset, values). Padding bytes are 0xAB (not
    zero) so reading them by mistake shows."""
    order = ">" if big else "<"
    dtype = np.dtype({"names": list(columns), "formats": [order + code for code, _, _ in columns.values()],
                      "offsets": [off for _, off, _ in columns.values()], "itemsize": point_step})
    n = len(next(iter(columns.values()))[2])
    raw = np.frombuffer(b"\xab" * (n * point_step), dtype=dtype).copy()
    for name, (_, _, values) in columns.items():
        raw[name] = values
    fields = [PointField(name, off, CODES[code]) for name, (code, off, _) in columns.items()]
    return fields, raw.tobytes()


def run(fields, data, n, point_step, big=False, stamp_ns=None, width=None, height=1, row_step=None):
    width = n if width is None else width
    return decode(fields, point_step, width * point_step if row_step is None else row_step, width, height, big, data, stamp_ns=stamp_ns)


# --- Layouts ------------------------------------------------------------------------------------


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_every_encoder_layout_decodes_back_exactly(real, layout):
    points, point_time, ring = real
    cloud = encode(points, point_time, ring, layout)
    got = decode(cloud.fields, cloud.point_step, cloud.row_step, cloud.width, cloud.height, cloud.is_bigendian, cloud.data)
    assert got.points.dtype == np.float32 and np.array_equal(got.points, points)
    if LAYOUTS[layout].needs_time:
        assert got.time_rule == ("relative ns" if layout == "ouster" else "relative s")
        assert np.abs(got.point_time - point_time).max() < 1e-9 + (1e-9 if layout == "ouster" else 0)
        assert np.array_equal(got.ring, ring) and got.ring.dtype == np.uint16
    else:
        assert got.point_time is None and got.ring is None and got.time_field is None


@pytest.mark.parametrize("code", sorted(CODES))
@pytest.mark.parametrize("big", [False, True])
def test_each_datatype_and_byte_order(code, big):
    rng = np.random.default_rng(CODES[code])
    n = 257
    if code[0] == "f":
        values = [rng.normal(0, 50, n).astype(code) for _ in range(4)]
    else:
        info = np.iinfo(code)
        values = [rng.integers(info.min, info.max, n, endpoint=True).astype(code) for _ in range(4)]
    size = np.dtype(code).itemsize
    # An odd order: intensity first, then z, x, y, each followed by 3 bytes of padding.
    step = 4 * (size + 3) + 5
    columns = {"intensity": (code, 0, values[3]), "z": (code, size + 3, values[2]),
               "x": (code, 2 * (size + 3), values[0]), "y": (code, 3 * (size + 3), values[1])}
    fields, data = payload(columns, step, big)
    got = run(fields, data, n, step, big)
    expected = np.stack([v.astype(np.float32) for v in values], axis=1)
    assert np.array_equal(got.points, expected)
    # And the same bytes read with the wrong byte order differ (the flag is honoured).
    if size > 1:
        assert not np.array_equal(run(fields, data, n, step, not big).points, expected)


def test_intensity_names_and_absence(real):
    points = real[0][:100]
    for name in ("intensity", "i", "reflectivity"):
        fields, data = payload({"x": ("f4", 0, points[:, 0]), "y": ("f4", 4, points[:, 1]), "z": ("f4", 8, points[:, 2]),
                                name: ("f4", 12, points[:, 3])}, 16)
        assert np.array_equal(run(fields, data, 100, 16).points, points)
    # intensity wins over reflectivity (Ouster has both); none -> 0.
    fields, data = payload({"x": ("f4", 0, points[:, 0]), "y": ("f4", 4, points[:, 1]), "z": ("f4", 8, points[:, 2]),
                            "reflectivity": ("u2", 12, np.full(100, 7)), "intensity": ("f4", 16, points[:, 3])}, 20)
    assert np.array_equal(run(fields, data, 100, 20).points, points)
    fields, data = payload({"x": ("f4", 0, points[:, 0]), "y": ("f4", 4, points[:, 1]), "z": ("f4", 8, points[:, 2])}, 12)
    got = run(fields, data, 100, 12)
    assert np.array_equal(got.points[:, :3], points[:, :3]) and not got.points[:, 3].any()


def test_unused_fields_may_be_arrays_or_empty_but_used_ones_must_be_single(real):
    points = real[0][:10]
    base = {"x": ("f4", 0, points[:, 0]), "y": ("f4", 4, points[:, 1]), "z": ("f4", 8, points[:, 2])}
    fields, data = payload(base, 28)
    fields = fields + [PointField("normal", 12, 7, 3)]  # count 3, unused
    fields.append(type("F", (), {"name": "_", "offset": 24, "datatype": 2, "count": 0})())  # count 0: no bytes
    assert np.array_equal(run(fields, data, 10, 28).points[:, :3], points[:, :3])
    bad = [PointField("x", 0, 7, 3), PointField("y", 12, 7), PointField("z", 16, 7)]
    with pytest.raises(CloudError, match="'x'.*count 3"):
        run(bad, b"\0" * 200, 10, 20)


def test_row_padding_and_organised_nan_points_are_skipped(real):
    points = real[0][:600]
    height, width = 4, 200  # 800 cells, 200 of them "no return"
    rng = np.random.default_rng(3)
    cells = np.full((height * width, 4), np.nan)
    where = np.sort(rng.choice(height * width, size=len(points), replace=False))
    cells[where] = points
    cells[rng.choice(where, 5)] = [np.inf, 0, 0, 1]  # an infinite coordinate is dropped too
    kept = np.isfinite(cells[:, :3]).all(axis=1)
    step, pad = 40, 24  # float64 intensity, z, y, x (odd order) + 8 bytes; 24 bytes of row padding
    columns = {"intensity": ("f8", 0, cells[:, 3]), "z": ("f8", 8, cells[:, 2]), "y": ("f8", 16, cells[:, 1]), "x": ("f8", 24, cells[:, 0])}
    fields, flat = payload(columns, step)
    rows = [flat[r * width * step : (r + 1) * width * step] + b"\xee" * pad for r in range(height)]
    data = b"".join(rows)
    got = decode(fields, step, width * step + pad, width, height, False, data)
    assert got.dropped == height * width - kept.sum()
    assert np.array_equal(got.points, cells[kept].astype(np.float32))
    # The last row may lack its padding; one byte less than that is short.
    decode(fields, step, width * step + pad, width, height, False, data[:-pad])
    with pytest.raises(CloudError, match="shorter"):
        decode(fields, step, width * step + pad, width, height, False, data[: -pad - 1])


# --- Per-point time -----------------------------------------------------------------------------


def timed(values: np.ndarray, code: str, name: str = "time"):
    n = len(values)
    xyz = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    size = np.dtype(code).itemsize
    return payload({"x": ("f4", 0, xyz[:, 0]), "y": ("f4", 4, xyz[:, 1]), "z": ("f4", 8, xyz[:, 2]), name: (code, 16, values)}, 16 + size), 16 + size


OFFSETS = np.linspace(0.0, 0.0999, 500)  # a 10 Hz sweep, s


@pytest.mark.parametrize(
    "name, code, values, rule",
    [
        ("time", "f4", OFFSETS, "relative s"),  # velodyne
        ("time", "f8", OFFSETS - 0.1, "relative s"),  # stamp at the end of the sweep
        ("t", "u4", np.round(OFFSETS * 1e9), "relative ns"),  # ouster
        ("offset_time", "u4", np.round(OFFSETS * 1e9), "relative ns"),  # livox
        ("t", "u4", np.round(OFFSETS * 1e6), "relative us"),
        ("time", "f4", OFFSETS * 1e6, "relative us"),
        ("time", "f8", OFFSETS * 1e9, "relative ns"),
        ("timestamp", "f8", STAMP_NS * 1e-9 + OFFSETS, "absolute s"),  # hesai, robosense
        ("timestamp", "f8", STAMP_NS + OFFSETS * 1e9, "absolute ns"),  # livox ros driver 2
        ("timestamp", "f8", STAMP_NS * 1e-3 + OFFSETS * 1e6, "absolute us"),
    ],
)
def test_time_units_and_bases(name, code, values, rule):
    (fields, data), step = timed(values.astype(code), code, name)
    got = run(fields, data, len(values), step, stamp_ns=STAMP_NS)
    assert got.time_field == name and got.time_rule == rule
    expected = OFFSETS - 0.1 if np.all(values < 0) else OFFSETS
    tolerance = 1e-6 if rule.startswith("absolute") else 1e-7 + (1e-6 if "us" in rule and code == "u4" else 0)
    assert got.point_time.dtype == np.float32 and np.abs(got.point_time - expected).max() < tolerance


def test_absolute_time_with_a_small_stamp_and_unusable_fields():
    # Simulated time: stamp 0.5 s, absolute times 0.5..0.6 s -> absolute (points nearest the stamp).
    (fields, data), step = timed(0.5 + OFFSETS, "f8")
    got = run(fields, data, len(OFFSETS), step, stamp_ns=500_000_000)
    assert got.time_rule == "absolute s" and np.abs(got.point_time - OFFSETS).max() < 1e-7
    # Epoch times far (an hour) from the stamp: ignored, not turned into hour-long offsets.
    (fields, data), step = timed(STAMP_NS * 1e-9 + 3600 + OFFSETS, "f8", "timestamp")
    got = run(fields, data, len(OFFSETS), step, stamp_ns=STAMP_NS)
    assert got.point_time is None and got.time_rule.startswith("ignored")
    # Absolute without a stamp to compare with: ignored.
    (fields, data), step = timed(STAMP_NS * 1e-9 + OFFSETS, "f8", "timestamp")
    assert run(fields, data, len(OFFSETS), step).point_time is None
    # A NaN time: ignored.
    values = OFFSETS.copy()
    values[3] = np.nan
    (fields, data), step = timed(values, "f4")
    assert run(fields, data, len(values), step).time_rule == "ignored: non-finite values"


def test_integer_time_is_never_whole_seconds():
    (fields, data), step = timed(np.array([0, 1, 1, 0], dtype=np.uint32), "u4", "t")  # 0..1: us, not s
    got = run(fields, data, 4, step)
    assert got.time_rule == "relative us" and np.allclose(got.point_time, [0, 1e-6, 1e-6, 0])


def test_time_of_dropped_points_is_dropped_with_them():
    values = OFFSETS.astype(np.float32)
    (fields, data), step = timed(values, "f4")
    raw = np.frombuffer(data, dtype=np.uint8).copy().reshape(len(values), step)
    raw[::2, 0:4] = np.frombuffer(np.float32(np.nan).tobytes(), np.uint8)  # x = NaN on every other point
    got = run(fields, raw.tobytes(), len(values), step)
    assert got.dropped == len(values) // 2 and np.array_equal(got.point_time, values[1::2])


# --- Errors -------------------------------------------------------------------------------------

XYZ = [PointField("x", 0, 7), PointField("y", 4, 7), PointField("z", 8, 7)]


class F:  # a ROS message's PointField, possibly with values PointField itself refuses
    def __init__(self, name, offset, datatype, count=1):
        self.name, self.offset, self.datatype, self.count = name, offset, datatype, count


@pytest.mark.parametrize(
    "fields, point_step, row_step, width, height, size, match",
    [
        (XYZ, 12, 120, 10, 1, 119, r"data is 119 bytes, shorter than the 120 declared \(10 points"),
        (XYZ, 12, 40, 3, 3, 12 * 3 + 40 * 2 - 1, r"shorter than the 116 declared \(3 rows of row_step 40"),
        (XYZ, 12, 30, 3, 3, 500, "row_step 30 is smaller than width 3 x point_step 12"),
        (XYZ + [F("intensity", 10, 7)], 12, 120, 10, 1, 120, r"'intensity' \(offset 10, 1 x FLOAT32\) overruns point_step 12"),
        (XYZ[:2], 12, 120, 10, 1, 120, "no z field"),
        ([F("a", 0, 7)], 12, 120, 10, 1, 120, "no x, y, z fields"),
        (XYZ + [F("intensity", 0, 9)], 12, 120, 10, 1, 120, "unknown datatype code 9"),
        (XYZ + [F("pad", 0, 0)], 12, 120, 10, 1, 120, "unknown datatype code 0"),
        (XYZ, 0, 0, 10, 1, 120, "point_step is 0"),
        (XYZ + [F("x", 0, 7)], 12, 120, 10, 1, 120, "'x' appears more than once"),
        ([F("x", -4, 7)] + XYZ[1:], 12, 120, 10, 1, 120, "offset is negative"),
    ],
)
def test_malformed_clouds_raise_cloud_error(fields, point_step, row_step, width, height, size, match):
    for call in (check, decode):
        with pytest.raises(CloudError, match=match):
            call(fields, point_step, row_step, width, height, False, b"\0" * size)


def test_unorganised_row_step_is_not_trusted(real):
    points = real[0][:50]
    cloud = encode(points, layout="xyzi")
    for row_step in (0, 16, 10**9):  # what some publishers put there
        assert np.array_equal(decode(cloud.fields, 16, row_step, 50, 1, False, cloud.data).points, points)


def test_empty_clouds_and_numpy_data(real):
    assert decode(XYZ, 12, 0, 0, 1, False, b"").points.shape == (0, 4)
    assert decode(XYZ, 12, 0, 5, 0, False, b"").points.shape == (0, 4)
    cloud = encode(real[0][:20], layout="xyzi")
    as_array = np.frombuffer(cloud.data, dtype=np.uint8)  # rosbags gives the data as a uint8 array
    assert np.array_equal(decode(cloud.fields, 16, 320, 20, 1, False, as_array).points, real[0][:20])


# --- Fuzz ---------------------------------------------------------------------------------------

NAMES = ["x", "y", "z", "intensity", "i", "reflectivity", "t", "time", "timestamp", "offset_time", "ring", "line", "_", "rgb"]
field_strategy = st.builds(F, st.sampled_from(NAMES), st.integers(-2, 48), st.integers(-1, 10), st.integers(-1, 3))


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fields=st.lists(field_strategy, max_size=9),
    point_step=st.integers(-1, 64),
    row_step=st.integers(-1, 400),
    width=st.integers(-1, 12),
    height=st.integers(-1, 4),
    big=st.booleans(),
    data=st.binary(max_size=600),
    stamp_ns=st.one_of(st.none(), st.integers(0, 2**63 - 1)),
)
def test_fuzz_decode_returns_or_raises_cloud_error(fields, point_step, row_step, width, height, big, data, stamp_ns):
    try:
        check(fields, point_step, row_step, width, height, big, data)
    except CloudError:
        with pytest.raises(CloudError):
            decode(fields, point_step, row_step, width, height, big, data, stamp_ns=stamp_ns)
        return
    got = decode(fields, point_step, row_step, width, height, big, data, stamp_ns=stamp_ns)
    assert got.points.dtype == np.float32 and got.points.ndim == 2 and got.points.shape[1] == 4
    assert got.points.shape[0] + got.dropped == max(width, 0) * max(height, 0)
    assert got.point_time is None or got.point_time.shape == (got.points.shape[0],)
    assert np.isfinite(got.points[:, :3]).all()


@settings(max_examples=300, deadline=None)
@given(data=st.binary(min_size=0, max_size=2000), width=st.integers(0, 200), step=st.sampled_from([16, 22, 32, 48]))
def test_fuzz_random_bytes_in_real_layouts(data, width, step):
    layout = next(lay for lay in LAYOUTS.values() if lay.point_step == step)
    try:
        got = decode(layout.fields, step, width * step, width, 1, False, data, stamp_ns=STAMP_NS)
    except CloudError as err:
        assert "shorter" in err.problem and len(data) < width * step
        return
    assert len(data) >= width * step and got.points.shape[0] + got.dropped == width


def test_every_pointfield_datatype_has_the_numpy_type_ros_defines():
    # sensor_msgs/PointField: INT8=1 UINT8=2 INT16=3 UINT16=4 INT32=5 UINT32=6 FLOAT32=7 FLOAT64=8
    ros = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
    assert {datatype: np.dtype(t).str[1:] for datatype, t in pc2.DATATYPES.items()} == ros
