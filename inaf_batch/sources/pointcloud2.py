"""``sensor_msgs/PointCloud2`` point layouts, shared by the ROS writers and the ROS readers.

A PointCloud2 carries its points as one byte blob, ``point_step`` bytes a point, described by a
list of ``PointField`` (name, byte offset, ROS datatype code, count). Everything here works on
whole clouds through numpy structured dtypes (names, formats, offsets, itemsize); there is no
per-point Python.

The module has three parts:

- the PointField model and the ROS datatype codes with their numpy dtypes, and
  ``structured_dtype`` (fields -> numpy dtype), which both directions use;
- ``LAYOUTS``: the layouts of the drivers users record, as data (see ``Layout``);
- ``encode``: (N, 4) x, y, z, intensity plus per-point time and ring -> ``EncodedCloud``, the
  payload of one PointCloud2 message;
- ``decode``: any PointCloud2 payload (any field order, datatype, padding, endianness, organised
  or not) -> ``DecodedCloud`` (x, y, z, intensity, per-point time relative to the stamp, ring),
  or ``CloudError``; its rules (field names, time units, NaN points) are at its section.

Layouts (offsets in bytes; all little endian):

``xyzi`` (point_step 16): x, y, z, intensity FLOAT32 at 0, 4, 8, 12 - the KITTI .bin point.

``velodyne`` (point_step 32): the PCL point type ``velodyne_pcl::PointXYZIRT`` (LIO-SAM and
    most deskewing SLAM code declare it; ``pcl::toROSMsg`` of such a cloud gives this message):
    ``PCL_ADD_POINT4D`` (x, y, z FLOAT32 at 0, 4, 8, then 4 bytes of padding), intensity FLOAT32
    at 16, ring UINT16 at 20 (2 bytes padding), time FLOAT32 at 24 (seconds relative to the
    header stamp), 4 bytes of padding (``EIGEN_ALIGN16`` rounds the struct to 32).

``velodyne_packed`` (point_step 22): what the ``velodyne_pointcloud`` driver itself publishes
    (ROS 1 >= 1.5 and ROS 2, ``PointcloudXYZIRT``): its ``DataContainerBase`` adds the fields
    with ``sensor_msgs``' ``addPointField``, which packs them without alignment: x, y, z,
    intensity FLOAT32 at 0, 4, 8, 12, ring UINT16 at 16, time FLOAT32 at 18.

``ouster`` (point_step 48): ``ouster_ros::Point`` (ouster-ros, through ``pcl::toROSMsg``):
    x, y, z FLOAT32 at 0, 4, 8 (+4 padding), intensity FLOAT32 at 16, t UINT32 at 20
    (nanoseconds relative to the header stamp), reflectivity UINT16 at 24, ring UINT16 at 26,
    ambient UINT16 at 28, range UINT32 at 32 (millimetres), 12 bytes of padding (ouster-ros of
    2022 on; older drivers had a UINT8 ring). reflectivity and ambient have no source here and are
    written as 0.
"""

from __future__ import annotations

import operator
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from inaf_batch.errors import one_line

# --- ROS PointField datatype codes and their numpy dtypes ----------------------------------------

INT8 = 1
UINT8 = 2
INT16 = 3
UINT16 = 4
INT32 = 5
UINT32 = 6
FLOAT32 = 7
FLOAT64 = 8

DATATYPES: Mapping[int, np.dtype] = {
    INT8: np.dtype(np.int8),
    UINT8: np.dtype(np.uint8),
    INT16: np.dtype(np.int16),
    UINT16: np.dtype(np.uint16),
    INT32: np.dtype(np.int32),
    UINT32: np.dtype(np.uint32),
    FLOAT32: np.dtype(np.float32),
    FLOAT64: np.dtype(np.float64),
}

DATATYPE_NAMES: Mapping[int, str] = {
    INT8: "INT8", UINT8: "UINT8", INT16: "INT16", UINT16: "UINT16",
    INT32: "INT32", UINT32: "UINT32", FLOAT32: "FLOAT32", FLOAT64: "FLOAT64",
}


@dataclass(frozen=True)
class PointField:
    """One ``sensor_msgs/PointField``: ``count`` values of ``datatype`` at byte ``offset``."""

    name: str
    offset: int
    datatype: int
    count: int = 1

    def __post_init__(self) -> None:
        if self.datatype not in DATATYPES:
            raise ValueError(f"field '{self.name}': unknown PointField datatype {self.datatype}")
        if self.offset < 0 or self.count < 1:
            raise ValueError(f"field '{self.name}': offset must be >= 0 and count >= 1")

    @property
    def dtype(self) -> np.dtype:
        return DATATYPES[self.datatype]

    @property
    def nbytes(self) -> int:
        return self.dtype.itemsize * self.count


def structured_dtype(fields: tuple[PointField, ...] | list[PointField], point_step: int, is_bigendian: bool = False) -> np.dtype:
    """The numpy structured dtype of one point: each field at its offset, ``point_step`` bytes in
    all (padding included). Fields with ``count > 1`` become sub-arrays."""
    if not fields:
        raise ValueError("a point cloud needs at least one field")
    names = [f.name for f in fields]
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate field names in {names}")
    order = ">" if is_bigendian else "<"
    formats = []
    for f in fields:
        if f.offset + f.nbytes > point_step:
            raise ValueError(f"field '{f.name}' (offset {f.offset}, {f.nbytes} bytes) does not fit in point_step {point_step}")
        base = f.dtype.newbyteorder(order) if f.dtype.itemsize > 1 else f.dtype
        formats.append(base if f.count == 1 else (base, (f.count,)))
    return np.dtype({"names": names, "formats": formats, "offsets": [f.offset for f in fields], "itemsize": point_step})


# --- Layouts ------------------------------------------------------------------------------------

# Where a field's values come from when encoding: a channel of the scan and a scale.
#   x, y, z, intensity: the columns of the (N, 4) points; time: point_time (s); ring: ring;
#   range: |(x, y, z)|; zero: nothing to write (the field is 0).
CHANNELS = ("x", "y", "z", "intensity", "time", "ring", "range", "zero")


@dataclass(frozen=True)
class Layout:
    """A point layout: the PointFields, the point size and, per field, (channel, scale)."""

    name: str
    fields: tuple[PointField, ...]
    point_step: int
    sources: Mapping[str, tuple[str, float]] = field(default_factory=dict)
    description: str = ""

    def __post_init__(self) -> None:
        structured_dtype(self.fields, self.point_step)  # validates offsets and names
        for f in self.fields:
            channel, _ = self.source(f.name)
            if channel not in CHANNELS:
                raise ValueError(f"layout '{self.name}': field '{f.name}' has unknown channel '{channel}'")

    def source(self, field_name: str) -> tuple[str, float]:
        return self.sources.get(field_name, (field_name, 1.0))

    @property
    def dtype(self) -> np.dtype:
        return structured_dtype(self.fields, self.point_step)

    @property
    def channels(self) -> frozenset[str]:
        return frozenset(self.source(f.name)[0] for f in self.fields)

    @property
    def needs_time(self) -> bool:
        return "time" in self.channels

    @property
    def needs_ring(self) -> bool:
        return "ring" in self.channels


def _f(name: str, offset: int, datatype: int) -> PointField:
    return PointField(name, offset, datatype, 1)


LAYOUTS: Mapping[str, Layout] = {
    layout.name: layout
    for layout in (
        Layout(
            "xyzi",
            (_f("x", 0, FLOAT32), _f("y", 4, FLOAT32), _f("z", 8, FLOAT32), _f("intensity", 12, FLOAT32)),
            16,
            description="x, y, z, intensity float32, packed (the KITTI .bin point)",
        ),
        Layout(
            "velodyne",
            (_f("x", 0, FLOAT32), _f("y", 4, FLOAT32), _f("z", 8, FLOAT32), _f("intensity", 16, FLOAT32),
             _f("ring", 20, UINT16), _f("time", 24, FLOAT32)),
            32,
            description="velodyne_pcl::PointXYZIRT through pcl::toROSMsg (16-byte aligned, padded)",
        ),
        Layout(
            "velodyne_packed",
            (_f("x", 0, FLOAT32), _f("y", 4, FLOAT32), _f("z", 8, FLOAT32), _f("intensity", 12, FLOAT32),
             _f("ring", 16, UINT16), _f("time", 18, FLOAT32)),
            22,
            description="velodyne_pointcloud driver's PointcloudXYZIRT (addPointField, packed)",
        ),
        Layout(
            "ouster",
            (_f("x", 0, FLOAT32), _f("y", 4, FLOAT32), _f("z", 8, FLOAT32), _f("intensity", 16, FLOAT32),
             _f("t", 20, UINT32), _f("reflectivity", 24, UINT16), _f("ring", 26, UINT16),
             _f("ambient", 28, UINT16), _f("range", 32, UINT32)),
            48,
            sources={"t": ("time", 1e9), "reflectivity": ("zero", 1.0), "ambient": ("zero", 1.0), "range": ("range", 1e3)},
            description="ouster_ros::Point through pcl::toROSMsg (t in ns, range in mm)",
        ),
    )
}


def get_layout(layout: str | Layout) -> Layout:
    if isinstance(layout, Layout):
        return layout
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"unknown point layout '{layout}' (known: {', '.join(LAYOUTS)})") from None


# --- Encoding -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class EncodedCloud:
    """The payload of one PointCloud2 message (header aside)."""

    fields: tuple[PointField, ...]
    point_step: int
    row_step: int
    width: int
    height: int
    is_bigendian: bool
    data: bytes
    is_dense: bool = True  # no non-finite coordinates

    @property
    def dtype(self) -> np.dtype:
        return structured_dtype(self.fields, self.point_step, self.is_bigendian)


_COLUMNS = {"x": 0, "y": 1, "z": 2, "intensity": 3}


def _cast(values: np.ndarray, dtype: np.dtype, what: str) -> np.ndarray:
    """Values into a field's dtype; integers are rounded and must fit (no silent wrap-around)."""
    if dtype.kind == "f":
        return values.astype(dtype, copy=False)
    values = np.asarray(values)
    if values.dtype.kind == "f":
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{what}: non-finite values cannot be stored as {dtype}")
        values = np.rint(values)
    if values.size:
        info = np.iinfo(dtype)
        low, high = values.min(), values.max()
        if low < info.min or high > info.max:
            raise ValueError(f"{what}: values {low}..{high} do not fit in {dtype}")
    return values.astype(dtype, copy=False)


def encode(
    points: np.ndarray,
    point_time: np.ndarray | None = None,
    ring: np.ndarray | None = None,
    layout: str | Layout = "velodyne",
) -> EncodedCloud:
    """(N, 4) x, y, z, intensity (+ per-point time in seconds relative to the stamp, + ring) ->
    one unorganised (height 1) little-endian PointCloud2 payload in ``layout``.

    A layout with a time or ring field needs ``point_time`` / ``ring``: they are never made up.
    Padding bytes are zero, so the same input always gives the same bytes."""
    lay = get_layout(layout)
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got shape {pts.shape}")
    n = len(pts)

    def per_point(values: np.ndarray | None, name: str) -> np.ndarray:
        if values is None:
            raise ValueError(f"layout '{lay.name}' has a {name} field but the scan has no {name}; "
                             f"use a layout without it (e.g. 'xyzi')")
        values = np.asarray(values)
        if values.shape != (n,):
            raise ValueError(f"{name} must have shape ({n},), got {values.shape}")
        return values

    def channel(name: str) -> np.ndarray:
        if name in _COLUMNS:
            return pts[:, _COLUMNS[name]]
        if name == "time":
            return per_point(point_time, "time")
        if name == "ring":
            return per_point(ring, "ring")
        if name == "range":
            return np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
        return np.zeros(n, dtype=np.uint8)  # "zero"

    out = np.zeros(n, dtype=lay.dtype)
    for f in lay.fields:
        name, scale = lay.source(f.name)
        values = channel(name)
        if scale != 1.0:
            values = values.astype(np.float64) * scale
        out[f.name] = _cast(values, f.dtype, f"field '{f.name}' ({name})")

    return EncodedCloud(
        fields=lay.fields,
        point_step=lay.point_step,
        row_step=lay.point_step * n,
        width=n,
        height=1,
        is_bigendian=False,
        data=out.tobytes(),
        is_dense=bool(np.all(np.isfinite(pts[:, :3]))),
    )


# --- Decoding -----------------------------------------------------------------------------------
#
# ``decode`` reads any PointCloud2 payload into x, y, z, intensity (+ per-point time, + ring),
# whole-cloud through a structured numpy view of the bytes (only the fields it uses are in the
# view, so unknown extra fields cost nothing). The rules:
#
# - Fields. Every field is checked (a datatype code outside 1..8, or bytes past ``point_step``,
#   is an error even on a field that is not used: the message is malformed). Fields of
#   ``count == 0`` take no bytes and are ignored. The fields used must have ``count == 1``:
#   ``x``, ``y``, ``z`` (required), the intensity (the first of ``intensity``, ``i``,
#   ``reflectivity``; 0 when none), the time (the first of ``offset_time``, ``time``, ``t``,
#   ``timestamp``) and ``ring`` (else ``line``). Any datatype is cast to float32 as is (no
#   scaling: a UINT8 intensity stays 0..255).
# - Size. 0 < ``point_step`` < 2**31. Unorganised (``height == 1``) clouds need ``width * point_step``
#   bytes; ``row_step`` is not used (publishers get it wrong and it means nothing there).
#   Organised clouds need ``row_step >= width * point_step`` and ``row_step * (height - 1) +
#   width * point_step`` bytes (the last row's padding may be missing); rows are read at
#   ``row_step``, so row padding is skipped. Bytes past the end are ignored.
# - Non-finite points: a point with a NaN or infinite x, y or z (an organised cloud's "no
#   return", or an unorganised cloud's) is dropped; ``DecodedCloud.dropped`` counts them.
# - Per-point time, as float32 seconds relative to the message stamp. Only finite values of the
#   kept points are judged; a non-finite one makes the field unusable (``point_time`` None).
#   Units are tried from the coarsest: s, us, ns for float fields, us, ns for integer fields
#   (whole seconds cannot time a sweep). In each unit the values are read as offsets from the
#   stamp ("relative") and, for float fields given ``stamp_ns``, as absolute times ("absolute":
#   value - stamp). A reading fits when every |offset| <= ``TIME_FIT_S`` (1 s: one sweep). The
#   first unit with a fitting reading wins; when both readings fit in it (only when the stamp
#   itself is under 1 s, e.g. simulated time) the one with the smaller largest |offset| wins,
#   relative on a tie. No fitting reading: the field is ignored (``point_time`` None) and
#   ``time_rule`` says why. Consequences: float 0..0.1 -> s; float 0..1e8 -> ns; integer
#   0..1e8 (Ouster ``t``) -> ns; integer 0..1e5 -> us; float64 1.7e9 (epoch s, Hesai,
#   Robosense) or 1.7e18 (epoch ns, Livox) -> absolute. An integer field whose offsets are all
#   under 1 ms when read as ns is read as us (integer offsets below 1e6 are taken as us).
# - Ring: ``ring`` (else ``line``) as uint16 when its values are whole numbers in 0..65535, else
#   None.

TIME_FIELDS = ("offset_time", "time", "t", "timestamp")
INTENSITY_FIELDS = ("intensity", "i", "reflectivity")
RING_FIELDS = ("ring", "line")
TIME_FIT_S = 1.0
MAX_POINT_STEP = 2**31 - 1  # a numpy structured dtype's itemsize is a C int
_UNITS = (("s", 1.0), ("us", 1e-6), ("ns", 1e-9))


class CloudError(ValueError):
    """A PointCloud2 payload that cannot be decoded; ``problem`` is one line without the file
    (the source adds the file, topic and message index)."""

    def __init__(self, problem: str) -> None:
        problem = one_line(problem)  # field names come from the log
        super().__init__(problem)
        self.problem = problem


@dataclass(frozen=True)
class DecodedCloud:
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity (0 when the cloud has none)
    point_time: np.ndarray | None  # (N,) float32 s relative to the message stamp
    ring: np.ndarray | None  # (N,) uint16
    dropped: int = 0  # points dropped for a non-finite x, y or z
    time_field: str | None = None  # the field point_time came from (or was ignored from)
    time_rule: str = ""  # how it was read: "relative s", "absolute ns", "ignored: ..."


def _int(value: object, what: str) -> int:
    if isinstance(value, (bool, np.bool_)):
        raise CloudError(f"{what} is a boolean, not an integer")
    try:
        number = operator.index(value)
    except TypeError:
        raise CloudError(f"{what} is not an integer ({type(value).__name__})") from None
    if number < 0:
        raise CloudError(f"{what} is negative ({number})")
    return number


def _field_table(fields: Iterable[object], point_step: int) -> dict[str, PointField]:
    """Checks every field; returns the usable ones (count >= 1) by name, first of a name kept."""
    table: dict[str, PointField] = {}
    duplicates: set[str] = set()
    for index, f in enumerate(fields):
        name = getattr(f, "name", None)
        if not isinstance(name, str):
            raise CloudError(f"field {index} has no name")
        label = f"field '{name}'"
        offset = _int(getattr(f, "offset", None), f"{label} offset")
        datatype = _int(getattr(f, "datatype", None), f"{label} datatype")
        count = _int(getattr(f, "count", None), f"{label} count")
        if datatype not in DATATYPES:
            raise CloudError(f"{label} has unknown datatype code {datatype} (known: 1..8, INT8..FLOAT64)")
        nbytes = DATATYPES[datatype].itemsize * count
        if offset + nbytes > point_step:
            raise CloudError(f"{label} (offset {offset}, {count} x {DATATYPE_NAMES[datatype]}) overruns point_step {point_step}")
        if count == 0:
            continue
        if name in table:
            duplicates.add(name)
            continue
        table[name] = PointField(name, offset, datatype, count)
    for name in ("x", "y", "z", *INTENSITY_FIELDS, *TIME_FIELDS, *RING_FIELDS):
        if name in duplicates:
            raise CloudError(f"field '{name}' appears more than once")
    return table


def _first(table: Mapping[str, PointField], names: tuple[str, ...]) -> PointField | None:
    return next((table[n] for n in names if n in table), None)


def _point_time(values: np.ndarray, stamp_ns: int | None) -> tuple[np.ndarray | None, str]:
    """A time field's values (of the kept points) -> float32 s relative to the stamp; see the rules above."""
    if values.size == 0:
        return np.zeros(0, np.float32), "relative s"
    is_float = values.dtype.kind == "f"
    if is_float:
        v = values.astype(np.float64)
        if not np.all(np.isfinite(v)):
            return None, "ignored: non-finite values"
    else:
        v = values.astype(np.int64)
    low, high = v.min(), v.max()
    units = _UNITS if is_float else _UNITS[1:]
    for unit, scale in units:
        readings: list[tuple[float, str]] = []
        relative = max(abs(float(low)), abs(float(high))) * scale
        if relative <= TIME_FIT_S:
            readings.append((relative, "relative"))
        if is_float and stamp_ns is not None:
            stamp = stamp_ns * 1e-9 / scale if scale != 1e-9 else float(stamp_ns)
            absolute = max(abs(float(low) - stamp), abs(float(high) - stamp)) * scale
            if absolute <= TIME_FIT_S:
                readings.append((absolute, "absolute"))
        if not readings:
            continue
        _, base = min(readings, key=lambda r: (r[0], r[1] != "relative"))
        if base == "relative":
            seconds = v * scale if is_float else v.astype(np.float64) * scale
        elif unit == "ns":
            seconds = (v - float(stamp_ns)) * 1e-9
        else:  # absolute s or us: the stamp's whole seconds first, to keep float64 precision
            sec = stamp_ns // 1_000_000_000
            seconds = (v * scale - sec) - (stamp_ns - sec * 1_000_000_000) * 1e-9
        return seconds.astype(np.float32), f"{base} {unit}"
    span = f"{low:g}..{high:g}"
    return None, (f"ignored: values {span} are neither offsets within {TIME_FIT_S:g} s of the stamp "
                  f"(in {', '.join(u for u, _ in units)}) nor absolute times within {TIME_FIT_S:g} s of it")


@dataclass(frozen=True)
class _Plan:
    used: dict[str, PointField]  # role (x, y, z, intensity, time, ring) -> field
    buffer: memoryview
    organised: bool
    packed: int  # width * point_step


def _layout(fields: Iterable[object], point_step: object, row_step: object, width: object, height: object,
            data_length: int) -> tuple[dict[str, PointField], int, int, int, int]:
    """The checks of a cloud's declared layout against its data length; the fields used by role."""
    point_step = _int(point_step, "point_step")
    width = _int(width, "width")
    height = _int(height, "height")
    row_step = _int(row_step, "row_step")
    if point_step == 0:
        raise CloudError("point_step is 0")
    if point_step > MAX_POINT_STEP:  # numpy cannot lay out such a point, even for an empty cloud
        raise CloudError(f"point_step {point_step} is larger than {MAX_POINT_STEP}")
    try:
        fields = list(fields)  # type: ignore[arg-type]
    except TypeError:
        raise CloudError("fields is not a list") from None
    table = _field_table(fields, point_step)
    missing = [axis for axis in ("x", "y", "z") if axis not in table]
    if missing:
        raise CloudError(f"no {', '.join(missing)} field{'s' if len(missing) > 1 else ''} "
                         f"(fields: {', '.join(table) or 'none'})")
    used = {"x": table["x"], "y": table["y"], "z": table["z"]}
    for role, names in (("intensity", INTENSITY_FIELDS), ("time", TIME_FIELDS), ("ring", RING_FIELDS)):
        f = _first(table, names)
        if f is not None:
            used[role] = f
    for role, f in used.items():
        if f.count != 1:
            raise CloudError(f"field '{f.name}' ({role}) has count {f.count}: it must be a single value")
    organised = height > 1
    packed = width * point_step
    if organised and row_step < packed:
        raise CloudError(f"row_step {row_step} is smaller than width {width} x point_step {point_step}")
    needed = 0 if width == 0 or height == 0 else (row_step * (height - 1) + packed if organised else packed)
    if data_length < needed:
        declared = f"{height} rows of row_step {row_step}" if organised else f"{width} points of point_step {point_step}"
        raise CloudError(f"data is {data_length} bytes, shorter than the {needed} declared ({declared})")
    return used, point_step, row_step, width, height


def _plan(fields: Iterable[object], point_step: object, row_step: object, width: object, height: object,
          data: object) -> tuple[_Plan, int, int, int, int]:
    try:
        buffer = memoryview(data).cast("B")  # type: ignore[arg-type]
    except (TypeError, ValueError):
        buffer = None
    if buffer is None:
        _layout(fields, point_step, row_step, width, height, sys.maxsize)  # a field error first, if there is one
        raise CloudError(f"data is not a contiguous byte buffer ({type(data).__name__})")
    used, point_step, row_step, width, height = _layout(fields, point_step, row_step, width, height, len(buffer))
    return _Plan(used, buffer, height > 1, width * point_step), point_step, row_step, width, height


def check(
    fields: Iterable[object],
    point_step: int,
    row_step: int,
    width: int,
    height: int,
    is_bigendian: bool,
    data: bytes | bytearray | memoryview | np.ndarray | int,
) -> None:
    """The checks of ``decode`` (fields, sizes) without reading a point: cheap, for an index pass.
    ``data`` may be the payload or only its length."""
    if isinstance(data, int):
        _layout(fields, point_step, row_step, width, height, data)
    else:
        _plan(fields, point_step, row_step, width, height, data)


def decode(
    fields: Iterable[object],
    point_step: int,
    row_step: int,
    width: int,
    height: int,
    is_bigendian: bool,
    data: bytes | bytearray | memoryview | np.ndarray,
    *,
    stamp_ns: int | None = None,
) -> DecodedCloud:
    """One PointCloud2 payload -> ``DecodedCloud`` (see the rules above). ``fields`` are
    ``PointField`` or anything with name, offset, datatype and count (a ROS message's fields);
    ``stamp_ns`` (the header stamp) lets absolute per-point times be made relative.

    Raises ``CloudError`` for anything malformed; never reads past ``data``."""
    plan, point_step, row_step, width, height = _plan(fields, point_step, row_step, width, height, data)
    used, buffer, organised, packed = plan.used, plan.buffer, plan.organised, plan.packed
    roles = list(used)
    try:
        dtype = structured_dtype([PointField(role, f.offset, f.datatype, 1) for role, f in used.items()], point_step, bool(is_bigendian))
    except (ValueError, OverflowError) as err:  # not reached after _plan's checks; kept so decode raises CloudError only
        raise CloudError(str(err)) from None
    n = width * height
    if n == 0:
        view = np.zeros(0, dtype=dtype)
    elif not organised or row_step == packed:
        view = np.frombuffer(buffer, dtype=dtype, count=n)
    else:
        view = np.ndarray((height, width), dtype=dtype, buffer=buffer, strides=(row_step, point_step))

    def column(role: str) -> np.ndarray:
        return view[role].reshape(-1)

    with np.errstate(over="ignore", invalid="ignore"):  # float64 beyond float32's range -> inf, then dropped
        xyz = [column(axis).astype(np.float32, copy=False) for axis in ("x", "y", "z")]
        intensity = column("intensity").astype(np.float32, copy=False) if "intensity" in roles else None
    keep = None
    if any(view.dtype[axis].kind == "f" for axis in ("x", "y", "z")):
        finite = np.isfinite(xyz[0]) & np.isfinite(xyz[1]) & np.isfinite(xyz[2])
        if not finite.all():
            keep = finite
    points = np.empty((n if keep is None else int(keep.sum()), 4), dtype=np.float32)
    for k, values in enumerate([*xyz, intensity]):
        if values is None:
            points[:, k] = 0.0
        else:
            points[:, k] = values if keep is None else values[keep]

    def kept(role: str) -> np.ndarray:
        values = column(role)
        return values if keep is None else values[keep]

    point_time, time_field, time_rule = None, None, ""
    if "time" in roles:
        time_field = used["time"].name
        point_time, time_rule = _point_time(kept("time"), stamp_ns)

    ring = None
    if "ring" in roles:
        values = kept("ring")
        if values.dtype.kind in "iu":
            if values.size == 0 or (values.min() >= 0 and values.max() <= 65535):
                ring = values.astype(np.uint16)
        elif values.dtype.kind == "f" and np.all(np.isfinite(values)):
            if values.size == 0 or (values.min() >= 0 and values.max() <= 65535 and np.all(values == np.round(values))):
                ring = values.astype(np.uint16)

    return DecodedCloud(
        points=points,
        point_time=point_time,
        ring=ring,
        dropped=0 if keep is None else int(n - points.shape[0]),
        time_field=time_field,
        time_rule=time_rule,
    )
