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
  payload of one PointCloud2 message. A decoder (bytes + fields -> arrays) belongs beside it.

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

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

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
