"""Cylindrical range images of LiDAR scans, the input of the DL-PE branch (a CNN reads two
consecutive images stacked, see :func:`stack_pair`).

Layout, as in the authors' code: 64 x 720 pixels, vertical field of view +3 to -25 degrees,
depth 1-80 m, eight channels per pixel (:data:`CHANNELS`).

Pixel of a point (sensor frame: x forward, y left, z up):

* column ``u = floor(0.5 * (1 - yaw / pi) * W)`` with ``yaw = atan2(y, x)``: column 0 looks
  straight behind, u grows clockwise seen from above (behind, left at W/4, forward at W/2,
  right at 3W/4) and column W-1 neighbours column 0 again;
* row ``v = floor((fov_up - pitch) / (fov_up - fov_down) * H)`` with ``pitch = asin(z / r)``:
  row 0 is the top of the field of view.

Points outside the vertical field of view or the range band, and points with a non-finite
value (intensity included), are dropped; of the points that share a pixel the nearest is kept.

Channel scales (no normalisation here, the network does its own): x, y, z and range in metres
(|x|, |y|, |z| <= max_range, range in [min_range, max_range]); intensity as the scan gives it
(KITTI's remission is in [0, 1]); nx, ny, nz a unit normal facing the sensor, or zero where
none could be estimated. Empty pixels are zero in every channel.

Speed: about 3.5 ms of CPU for a 120k-point scan (64 x 360 as the shipped pipelines use,
normals included; 5 ms at 64 x 720), in any point order; 3 ms from contiguous columns
(:func:`project_columns`). The images are bit for bit those of the first, sort-based version
(11-14 ms, 20-25 ms when the points came shuffled): cached images and trained models depend on
every bit, so the float32 operations and their order are kept.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CHANNELS = ("x", "y", "z", "intensity", "nx", "ny", "nz", "range")
RANGE = CHANNELS.index("range")
NORMAL = slice(CHANNELS.index("nx"), CHANNELS.index("nz") + 1)


@dataclass(frozen=True)
class RangeImageConfig:
    """Image size, vertical field of view (degrees, up > down) and depth band (metres)."""

    height: int = 64
    width: int = 720
    fov_up_deg: float = 3.0
    fov_down_deg: float = -25.0
    min_range: float = 1.0
    max_range: float = 80.0

    def __post_init__(self) -> None:
        for name in ("height", "width"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 2:
                raise ValueError(f"range image {name} must be an integer >= 2, got {value!r}")
        if not -90.0 <= self.fov_down_deg < self.fov_up_deg <= 90.0:
            raise ValueError(
                f"vertical field of view needs -90 <= fov_down_deg < fov_up_deg <= 90, "
                f"got fov_up_deg={self.fov_up_deg!r}, fov_down_deg={self.fov_down_deg!r}"
            )
        if not 0.0 <= self.min_range < self.max_range < math.inf:
            raise ValueError(
                f"range band needs 0 <= min_range < max_range (finite), "
                f"got min_range={self.min_range!r}, max_range={self.max_range!r}"
            )


def project(points: np.ndarray, config: RangeImageConfig = RangeImageConfig(), *, max_range_jump: float = 0.3) -> np.ndarray:
    """(N, 4) x, y, z, intensity in the sensor frame -> (8, H, W) float32 image, channels in
    :data:`CHANNELS` order; normals as in :func:`image_normals` with ``max_range_jump``."""
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity, got shape {points.shape}")
    return project_columns(*points.T, config, max_range_jump=max_range_jump)


def project_columns(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, intensity: np.ndarray, config: RangeImageConfig = RangeImageConfig(), *, max_range_jump: float = 0.3
) -> np.ndarray:
    """:func:`project` of a scan given as four (N,) columns: a reader of columnar scans need not
    stack them into (N, 4) first, and contiguous columns are quicker to work on."""
    x, y, z, intensity = (np.asarray(c, dtype=np.float32) for c in (x, y, z, intensity))
    if x.ndim != 1 or not x.shape == y.shape == z.shape == intensity.shape:
        raise ValueError(f"need four (N,) columns x, y, z, intensity, got shapes {[c.shape for c in (x, y, z, intensity)]}")
    h, w = config.height, config.width
    ranges, pixels = _pixels(x, y, z, intensity, config)
    occupied, nearest = _nearest_per_pixel(pixels, ranges, h * w)
    image = np.zeros((len(CHANNELS), h * w), dtype=np.float32)
    for channel, values in zip((0, 1, 2, 3, RANGE), (x, y, z, intensity, ranges)):
        image[channel, occupied] = values[nearest]
    image = image.reshape(len(CHANNELS), h, w)
    image[NORMAL] = image_normals(image[:3], image[RANGE], max_range_jump=max_range_jump)
    return image


def _pixels(x: np.ndarray, y: np.ndarray, z: np.ndarray, intensity: np.ndarray, config: RangeImageConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every point's range and flat pixel index (v * W + u), H * W for a point that lands in
    none. All points go through the trigonometry, the dropped ones too: compacting the columns
    first cost more than the few wasted lanes."""
    h, w = config.height, config.width
    up, down = math.radians(config.fov_up_deg), math.radians(config.fov_down_deg)
    index = np.int32 if h * w < 2**31 else np.int64  # pixels and the H * W sentinel; half the memory traffic of int64
    # Huge, NaN or zero-range points give inf, NaN and garbage integers here; they are dropped below.
    # One scratch column serves each float step in turn: fewer fresh pages to fault in per scan.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        ranges = x * x
        scratch = y * y
        ranges += scratch
        ranges += np.multiply(z, z, out=scratch)  # the float32 sum (x^2 + y^2) + z^2, in einsum("ij,ij->i")'s order
        np.sqrt(ranges, out=ranges)
        pitch = np.divide(z, ranges, out=scratch)
        np.clip(pitch, -1.0, 1.0, out=pitch)
        np.arcsin(pitch, out=pitch)
        rows = np.subtract(up, pitch, out=pitch)  # Python floats stay float32 scalars (NEP 50)
        rows *= h / (up - down)
        rows = np.floor(rows, out=rows).astype(index)
        cols = np.arctan2(y, x, out=scratch)  # yaw
        cols *= 0.5 / math.pi
        np.subtract(0.5, cols, out=cols)
        cols *= w
        cols = np.floor(cols, out=cols).astype(index)
    np.clip(cols, 0, w - 1, out=cols)  # yaw = -pi lands on W; it is the same ray as column W-1's edge
    # NaN and inf fail the band test; the extra r > 0 keeps asin defined when min_range is 0.
    lands = (ranges >= config.min_range) & (ranges <= config.max_range) & (ranges > 0) & np.isfinite(intensity)
    lands &= (rows >= 0) & (rows < h)
    pixels = rows
    pixels *= w
    pixels += cols
    np.copyto(pixels, h * w, where=~lands)
    return ranges, pixels


_NO_POINT = np.uint64(np.iinfo(np.uint64).max)


def _nearest_per_pixel(pixels: np.ndarray, ranges: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The occupied pixels of ``size`` (ascending) and the index of each one's nearest point,
    ties going to the earlier point. A pixel keeps the minimum of a key holding the range in its
    high bits (a positive float32's bits order like its value) and the point's index in its low
    bits (so at most 2**32 points); one ``minimum.at`` pass finds them, without the sort of all
    points, and without relying on the order in which fancy assignment writes repeated indices,
    which NumPy leaves unspecified. Pixel ``size`` collects the points that land in none."""
    if len(ranges) >= 2**32:
        raise ValueError(f"at most 2**32 points per scan, got {len(ranges)}")
    key = ranges.view(np.uint32).astype(np.uint64)
    key <<= np.uint64(32)
    key |= _indices(len(ranges))
    best = np.full(size + 1, _NO_POINT)
    np.minimum.at(best, pixels, key)
    occupied = np.flatnonzero(best[:size] != _NO_POINT)
    return occupied, (best[occupied] & np.uint64(0xFFFFFFFF)).astype(np.intp)


_INDICES = np.arange(0, dtype=np.uint64)


def _indices(n: int) -> np.ndarray:
    """0, 1, ..., n - 1 as uint64, from a table kept across scans (read only, so threads may share it)."""
    global _INDICES
    table = _INDICES
    if len(table) < n:
        table = _INDICES = np.arange(max(n, 2 * len(table)), dtype=np.uint64)
        table.flags.writeable = False
    return table[:n]


# Windows into a _padded (..., H + 2, W + 2) array: the image itself, and for each pixel its
# next and previous row, its next and previous column.
_CENTRE = (..., slice(1, -1), slice(1, -1))
_BELOW, _ABOVE = (..., slice(2, None), slice(1, -1)), (..., slice(None, -2), slice(1, -1))
_RIGHT, _LEFT = (..., slice(1, -1), slice(2, None)), (..., slice(1, -1), slice(None, -2))


def image_normals(xyz: np.ndarray, ranges: np.ndarray, *, max_range_jump: float = 0.3) -> np.ndarray:
    """(3, H, W) unit normals facing the sensor (n . p <= 0) from (3, H, W) points and (H, W)
    ranges (0 = empty). A neighbour counts when it is valid and its range is within
    ``max_range_jump`` times the pixel's own range, so a surface is not bent across a depth
    edge. Each direction uses a central difference when both neighbours count and a one-sided
    one otherwise; azimuth wraps, elevation does not. No usable pair or a degenerate cross
    product gives a zero normal."""
    valid = ranges > 0
    tolerance = max_range_jump * ranges
    padded_xyz, padded_ranges = _padded(xyz), _padded(ranges)
    d_vertical, has_vertical = _difference(padded_xyz, padded_ranges, valid, tolerance, _BELOW, _ABOVE)
    d_horizontal, has_horizontal = _difference(padded_xyz, padded_ranges, valid, tolerance, _RIGHT, _LEFT)
    normals = _cross(d_vertical, d_horizontal)
    length = np.sqrt(_dot(normals, normals))
    scale = np.sqrt(_dot(d_vertical, d_vertical) * _dot(d_horizontal, d_horizontal))
    # Collinear differences (sin of their angle below 1e-6) give no plane; has_* imply valid.
    good = has_vertical & has_horizontal & (length > 1e-6 * scale)
    unit = np.zeros_like(normals)
    np.divide(normals, length, out=unit, where=good)
    np.negative(unit, out=unit, where=_dot(unit, xyz) > 0)  # facing away: flip
    return unit.astype(np.float32, copy=False)


def _padded(a: np.ndarray) -> np.ndarray:
    """(..., H, W) -> (..., H + 2, W + 2): a zero row above and below (elevation does not wrap,
    and zero is no point) and the opposite edge column either side (azimuth wraps), so that
    every neighbour of every pixel is a slice rather than a shifted copy."""
    out = np.zeros((*a.shape[:-2], a.shape[-2] + 2, a.shape[-1] + 2), dtype=a.dtype)
    out[..., 1:-1, 1:-1] = a
    out[..., 1:-1, 0] = a[..., -1]
    out[..., 1:-1, -1] = a[..., 0]
    return out


def _difference(
    padded_xyz: np.ndarray, padded_ranges: np.ndarray, valid: np.ndarray, tolerance: np.ndarray, ahead: tuple, behind: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """Difference vector between the ``ahead`` and ``behind`` neighbours and where one exists:
    next minus previous, with the pixel itself standing in for a neighbour that does not count."""
    xyz, ranges = padded_xyz[_CENTRE], padded_ranges[_CENTRE]
    ends = []
    for window in (ahead, behind):
        n_range = padded_ranges[window]
        counts = (n_range > 0) & valid & (np.abs(n_range - ranges) <= tolerance)
        ends.append((np.where(counts, padded_xyz[window], xyz), counts))
    (ahead_xyz, ahead_counts), (behind_xyz, behind_counts) = ends
    return np.subtract(ahead_xyz, behind_xyz, out=ahead_xyz), ahead_counts | behind_counts


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (3, ...) vectors, in np.cross's operations and order (the same bits)."""
    out = np.empty_like(a)
    np.multiply(a[1], b[2], out=out[0])
    out[0] -= a[2] * b[1]
    np.multiply(a[2], b[0], out=out[1])
    out[1] -= a[0] * b[2]
    np.multiply(a[0], b[1], out=out[2])
    out[2] -= a[1] * b[0]
    return out


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product of (3, ...) vectors, summed in einsum("i...,i...")'s order (the same bits)."""
    out = a[0] * b[0]
    out += a[1] * b[1]
    out += a[2] * b[2]
    return out


def valid_mask(image: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels that hold a point (range > 0)."""
    return image[RANGE] > 0


def stack_pair(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Two (8, H, W) images of consecutive scans -> (16, H, W) float32, previous channels first."""
    previous, current = np.asarray(previous), np.asarray(current)
    if previous.shape != current.shape or previous.ndim != 3 or previous.shape[0] != len(CHANNELS):
        raise ValueError(f"need two ({len(CHANNELS)}, H, W) images of one size, got {previous.shape} and {current.shape}")
    return np.concatenate([previous, current], axis=0).astype(np.float32, copy=False)
