"""Hypothesis fuzz of the two readers user files reach first: the PointCloud2 decoder and the
KITTI folder reader. Whatever comes in, the result is valid or the error is the module's own
(CloudError, InputError with one line naming the file), never anything else.

test_pointcloud2_decode.py fuzzes the decoder on well-typed field tables; here the attributes
themselves are wild (huge, negative, floats, strings, None), the data buffer comes in every form,
and well-formed clouds of random layouts are checked against an independent numpy encoding."""

from __future__ import annotations

import shutil
import types
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, example, given, settings
from hypothesis import strategies as st

from inaf_batch.errors import InputError
from inaf_batch.sources.base import FrameSelection
from inaf_batch.sources.kitti import KittiSource
from inaf_batch.sources.pointcloud2 import CloudError, DecodedCloud, check, decode

def fuzz(examples: int) -> settings:
    return settings(max_examples=examples, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# --- PointCloud2: wild attributes -------------------------------------------------------------------

def mostly(usual: st.SearchStrategy, odd: st.SearchStrategy, tenths: int = 8) -> st.SearchStrategy:
    """`usual` about tenths/10 of the time, else `odd` (one_of would merge repeated branches)."""
    return st.integers(0, 9).flatmap(lambda k: usual if k < tenths else odd)


NAMES = ["x", "y", "z", "intensity", "i", "reflectivity", "t", "time", "timestamp", "offset_time", "ring", "line"]
small = st.integers(-2, 40)
wild_int = st.one_of(small, small, small, st.integers(-(2**70), 2**70), st.sampled_from([2**31 - 1, 2**31, 2**32 - 1, 2**63]))
wild_value = st.one_of(wild_int, wild_int, wild_int, st.floats(allow_nan=True), st.none(), st.booleans(), st.text(max_size=3),
                       st.just(np.int64(4)), st.just(np.uint8(7)))
wild_field = st.builds(types.SimpleNamespace, name=st.one_of(st.sampled_from(NAMES), st.text(max_size=4), st.none(), st.integers()),
                       offset=wild_value, datatype=st.one_of(st.integers(0, 9), wild_value), count=st.one_of(st.integers(0, 3), wild_value))
plain_field = st.builds(types.SimpleNamespace, name=st.sampled_from(NAMES), offset=st.integers(0, 24), datatype=st.integers(1, 8),
                        count=st.sampled_from([1, 1, 1, 0, 2]))
field = mostly(plain_field, wild_field, tenths=9)
with_xyz = st.tuples(*(st.builds(types.SimpleNamespace, name=st.just(a), offset=st.integers(0, 16), datatype=st.integers(1, 8), count=st.just(1))
                       for a in "xyz"), st.lists(field, max_size=4)).flatmap(lambda t: st.permutations([*t[:3], *t[3]]))
fields_tables = mostly(with_xyz, st.one_of(st.lists(field, max_size=7), st.sampled_from([None, "xyz", 3])))
size = mostly(st.integers(12, 48), st.one_of(st.integers(0, 11), wild_value), tenths=9)
buffers = mostly(st.binary(max_size=800), st.one_of(
    st.binary(max_size=400),
    st.binary(max_size=400).map(bytearray),
    st.binary(max_size=400).map(memoryview),
    st.binary(max_size=400).map(lambda b: np.frombuffer(b, np.uint8)),
    st.binary(max_size=400).map(lambda b: np.frombuffer(b[: len(b) // 8 * 8], np.float64)),
    st.binary(min_size=16, max_size=400).map(lambda b: np.frombuffer(b, np.uint8)[::2]),  # not contiguous
    st.sampled_from([None, "text", [1, 2, 3], 4.5]),  # (an int is a length to check(), not data)
), tenths=5)


def _valid(cloud: DecodedCloud, width: object, height: object) -> None:
    points = cloud.points
    assert points.dtype == np.float32 and points.ndim == 2 and points.shape[1] == 4
    assert np.isfinite(points[:, :3]).all()
    assert points.shape[0] + cloud.dropped == int(width) * int(height)
    for extra in (cloud.point_time, cloud.ring):
        assert extra is None or extra.shape == (points.shape[0],)
    assert cloud.point_time is None or (cloud.point_time.dtype == np.float32 and np.isfinite(cloud.point_time).all())


@fuzz(500)
@given(fields=fields_tables, point_step=size, row_step=mostly(st.integers(0, 200), wild_value, tenths=9),
       width=mostly(st.integers(0, 6), wild_value, tenths=9), height=mostly(st.integers(0, 3), wild_value, tenths=9),
       big=st.one_of(st.booleans(), st.integers(0, 1)), data=buffers,
       stamp_ns=st.one_of(st.none(), st.integers(-(2**63), 2**63 - 1)))
@example(fields=[types.SimpleNamespace(name=a, offset=0, datatype=7, count=1) for a in "xyz"], point_step=2**63, row_step=0,
         width=0, height=1, big=False, data=b"", stamp_ns=None)  # numpy's OverflowError escaped once
@example(fields=[types.SimpleNamespace(name="x\ny", offset=0, datatype=9, count=1)], point_step=4, row_step=0,
         width=0, height=1, big=False, data=b"", stamp_ns=None)  # a field name with a line break split the error once
def test_decode_wild_attributes(fields, point_step, row_step, width, height, big, data, stamp_ns):
    try:
        check(fields, point_step, row_step, width, height, big, data)
    except CloudError as err:
        event(f"refused: {err.problem[:25]}")
        assert "\n" not in err.problem
        with pytest.raises(CloudError):
            decode(fields, point_step, row_step, width, height, big, data, stamp_ns=stamp_ns)
        return
    event("decoded")
    _valid(decode(fields, point_step, row_step, width, height, big, data, stamp_ns=stamp_ns), width, height)  # check passed: so must decode


# --- PointCloud2: random well-formed layouts against numpy -------------------------------------------

CODES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


@st.composite
def layouts(draw):
    """Fields x, y, z (+ intensity, + junk) in a random order, with random datatypes and padding."""
    names = ["x", "y", "z"] + (["intensity"] if draw(st.booleans()) else []) + draw(st.lists(st.sampled_from(["pad", "normal", "rgb"]), max_size=2, unique=True))
    names = draw(st.permutations(names))
    offsets, codes, cursor = [], [], 0
    for _ in names:
        code = draw(st.sampled_from(sorted(CODES)))
        cursor += draw(st.integers(0, 3))
        offsets.append(cursor)
        codes.append(code)
        cursor += np.dtype(CODES[code]).itemsize
    point_step = cursor + draw(st.integers(0, 5))
    return names, offsets, codes, point_step


@fuzz(300)
@given(layout=layouts(), width=st.integers(0, 12), height=st.integers(1, 4), row_pad=st.integers(0, 9), big=st.booleans(),
       seed=st.integers(0, 2**32 - 1), cut_tail=st.booleans())
def test_decode_random_layouts_against_numpy(layout, width, height, row_pad, big, seed, cut_tail):
    names, offsets, codes, point_step = layout
    order = ">" if big else "<"
    dtype = np.dtype({"names": names, "formats": [order + CODES[c] for c in codes], "offsets": offsets, "itemsize": point_step})
    rng = np.random.default_rng(seed)
    raw = np.frombuffer(rng.bytes(width * height * point_step), dtype=dtype).reshape(height, width)  # any bit pattern: NaN, inf, huge
    row_step = width * point_step + (row_pad if height > 1 else 0)
    rows = [raw[r].tobytes() + rng.bytes(row_step - width * point_step) for r in range(height)]
    data = b"".join(rows)
    if cut_tail and height > 1:  # the last row's padding may be missing
        data = data[: len(data) - (row_step - width * point_step)]
    fields = [types.SimpleNamespace(name=n, offset=o, datatype=c, count=1) for n, o, c in zip(names, offsets, codes)]
    got = decode(fields, point_step, row_step, width, height, big, data)
    with np.errstate(over="ignore", invalid="ignore"):
        cols = [raw[n].reshape(-1).astype(np.float32) for n in ("x", "y", "z")]
        intensity = raw["intensity"].reshape(-1).astype(np.float32) if "intensity" in names else np.zeros(width * height, np.float32)
    keep = np.isfinite(cols[0]) & np.isfinite(cols[1]) & np.isfinite(cols[2])
    expected = np.stack([*cols, intensity], axis=1)[keep]
    assert got.dropped == int((~keep).sum())
    assert np.array_equal(got.points, expected, equal_nan=True)


# --- KITTI folders --------------------------------------------------------------------------------


def _numbers_text(draw, columns: tuple[int, int], lines: tuple[int, int]) -> bytes:
    """Lines of numbers, some of them wrong: the shape a real file has, with the faults users make."""
    token = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-5, 5).map(str),
                      st.sampled_from(["nan", "-inf", "1e999", "0x10", "1_0", "", "#", "Tr:", "abc", "\t", "１"]))
    rows = draw(st.lists(st.lists(token, min_size=columns[0], max_size=columns[1]), min_size=lines[0], max_size=lines[1]))
    return "\n".join(" ".join(r) for r in rows).encode()


def _text_file(draw, good_line: str, lines: int, columns: tuple[int, int], prefix: str = "") -> bytes | None:
    """Absent, random bytes, lines of mostly-numbers, or a good line once per scan (give or take one)."""
    kind = draw(st.sampled_from(["absent", "bytes", "numbers", "good", "good", "good", "good", "good"]))
    if kind == "absent":
        return None
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "good":
        return ((good_line + "\n") * max(0, lines + draw(st.sampled_from([0, 0, 0, 0, 0, -1, 1])))).encode()
    body = _numbers_text(draw, columns, (0, lines + 1))
    return prefix.encode() + body if draw(st.booleans()) else body


@st.composite
def kitti_folders(draw) -> dict[str, bytes | None]:
    """velodyne/NNNNNN.bin (0-3 of them), calib.txt, times.txt and poses.txt of one sequence."""
    bins = draw(st.lists(bin_file, min_size=draw(st.sampled_from([0, 1, 1, 1])), max_size=3))
    files: dict[str, bytes | None] = {f"velodyne/{i:06d}.bin": data for i, data in enumerate(bins)}
    files["calib.txt"] = _text_file(draw, f"Tr: {TR}", 1, (10, 13), prefix="Tr: ")
    files["times.txt"] = _text_file(draw, "0.1", len(bins), (1, 2))
    files["poses.txt"] = _text_file(draw, POSE, len(bins), (11, 13))
    return files


TR = "0 -1 0 0 0 0 -1 0 1 0 0 0"  # KITTI's axes: x forward -> z forward
POSE = "1 0 0 0.5 0 1 0 0 0 0 1 2.5"
bin_file = mostly(st.binary(min_size=1, max_size=25).map(lambda b: b * 16), st.binary(max_size=100), tenths=7)  # mostly whole points

@pytest.fixture(scope="module")
def kitti_root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_kitti")  # module-scoped: one folder reused by every example


@fuzz(300)
@given(files=kitti_folders(), frames=st.sampled_from([None, None, "1:", ":1", "0:2", "5:9"]))
def test_kitti_reader_on_arbitrary_files(kitti_root, files, frames):
    seq = kitti_root / "07"
    shutil.rmtree(seq, ignore_errors=True)
    (seq / "velodyne").mkdir(parents=True)
    for name, data in files.items():
        if data is not None:
            (seq / name).write_bytes(data)
    try:
        source = KittiSource(seq, frames=FrameSelection.parse(frames))
        source.validate()
        scans = list(source.scans())
        source.fingerprint()
    except InputError as err:
        event(f"refused: {err.problem[:20]}")
        message = str(err)
        assert "\n" not in message and message.startswith(str(seq)), message
        return
    event("read")
    assert len(scans) == len(source.frame_ids) == len(source.stamps)
    assert np.isfinite(source.stamps).all() and np.isfinite(source.sensor_to_gt).all()
    assert source.gt_poses is None or (source.gt_poses.shape == (len(scans), 4, 4) and np.isfinite(source.gt_poses).all())
    for scan in scans:
        assert scan.points.dtype == np.float32 and scan.points.ndim == 2 and scan.points.shape[1] == 4
