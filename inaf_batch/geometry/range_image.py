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

Speed: about 15 ms for a 120k-point scan on one core (64 x 720, normals included; KITTI's
points in file order; about 25 ms when they come shuffled, as the stable sort has more to do).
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
    h, w = config.height, config.width
    image = np.zeros((len(CHANNELS), h * w), dtype=np.float32)
    points, ranges, pixels = _pixels(points, config)
    keep = _nearest_per_pixel(pixels, ranges)
    pixels = pixels[keep]
    image[:4, pixels] = points[keep].T
    image[RANGE, pixels] = ranges[keep]
    image = image.reshape(len(CHANNELS), h, w)
    image[NORMAL] = image_normals(image[:3], image[RANGE], max_range_jump=max_range_jump)
    return image


def _pixels(points: np.ndarray, config: RangeImageConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points that land in the image, their ranges and flat pixel indices (v * W + u)."""
    with np.errstate(over="ignore", invalid="ignore"):  # huge or NaN coordinates are dropped below
        ranges = np.sqrt(np.einsum("ij,ij->i", points[:, :3], points[:, :3]))
    # NaN and inf fail the band test; the extra r > 0 keeps asin defined when min_range is 0.
    inside = (ranges >= config.min_range) & (ranges <= config.max_range) & (ranges > 0) & np.isfinite(points[:, 3])
    points, ranges = points[inside], ranges[inside]
    up, down = math.radians(config.fov_up_deg), math.radians(config.fov_down_deg)
    pitch = np.arcsin(np.clip(points[:, 2] / ranges, -1.0, 1.0))
    rows = np.floor((up - pitch) * (config.height / (up - down))).astype(np.int64)
    yaw = np.arctan2(points[:, 1], points[:, 0])
    cols = np.floor((0.5 - yaw * (0.5 / math.pi)) * config.width).astype(np.int64)
    np.clip(cols, 0, config.width - 1, out=cols)  # yaw = -pi lands on W; it is the same ray as column W-1's edge
    in_fov = (rows >= 0) & (rows < config.height)
    return points[in_fov], ranges[in_fov], rows[in_fov] * config.width + cols[in_fov]


def _nearest_per_pixel(pixels: np.ndarray, ranges: np.ndarray) -> np.ndarray:
    """Index of the nearest point of every occupied pixel. One stable sort on a key of pixel
    (high bits) and range (low bits: a positive float32's bits order like its value) puts each
    pixel's nearest point first, ties going to the earlier point; this does not rely on the
    order in which fancy assignment writes repeated indices, which NumPy leaves unspecified."""
    if pixels.size == 0:
        return pixels
    key = (pixels.astype(np.uint64) << np.uint64(32)) | ranges.view(np.uint32).astype(np.uint64)
    order = np.argsort(key, kind="stable")
    sorted_pixels = pixels[order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = sorted_pixels[1:] != sorted_pixels[:-1]
    return order[first]


def image_normals(xyz: np.ndarray, ranges: np.ndarray, *, max_range_jump: float = 0.3) -> np.ndarray:
    """(3, H, W) unit normals facing the sensor (n . p <= 0) from (3, H, W) points and (H, W)
    ranges (0 = empty). A neighbour counts when it is valid and its range is within
    ``max_range_jump`` times the pixel's own range, so a surface is not bent across a depth
    edge. Each direction uses a central difference when both neighbours count and a one-sided
    one otherwise; azimuth wraps, elevation does not. No usable pair or a degenerate cross
    product gives a zero normal."""
    valid = ranges > 0
    tolerance = max_range_jump * ranges
    d_vertical, has_vertical = _difference(xyz, ranges, valid, tolerance, axis=0)
    d_horizontal, has_horizontal = _difference(xyz, ranges, valid, tolerance, axis=1)
    normals = np.cross(d_vertical, d_horizontal, axis=0)
    length = np.sqrt(np.einsum("ihw,ihw->hw", normals, normals))
    scale = np.sqrt(np.einsum("ihw,ihw->hw", d_vertical, d_vertical) * np.einsum("ihw,ihw->hw", d_horizontal, d_horizontal))
    # Collinear differences (sin of their angle below 1e-6) give no plane.
    good = valid & has_vertical & has_horizontal & (length > 1e-6 * scale)
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(good, normals / length, 0.0)
    facing_away = np.einsum("ihw,ihw->hw", normals, xyz) > 0
    normals[:, facing_away] *= -1.0
    return normals.astype(np.float32)


def _difference(xyz: np.ndarray, ranges: np.ndarray, valid: np.ndarray, tolerance: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Difference vector along rows (axis 0) or columns (axis 1, wrapping) and where one exists:
    next minus previous, with the pixel itself standing in for a neighbour that does not count."""
    ends = []
    for step in (1, -1):
        n_xyz, n_range, n_valid = (_shift(a, step, axis) for a in (xyz, ranges, valid))
        counts = n_valid & valid & (np.abs(n_range - ranges) <= tolerance)
        ends.append((np.where(counts, n_xyz, xyz), counts))
    (ahead, ahead_counts), (behind, behind_counts) = ends
    return ahead - behind, ahead_counts | behind_counts


def _shift(a: np.ndarray, step: int, axis: int) -> np.ndarray:
    """``out[..., v, u]`` = ``a[..., v + step, u]`` (axis 0, zero past the top and bottom rows) or
    ``a[..., v, (u + step) mod W]`` (axis 1: azimuth wraps)."""
    axis = a.ndim - 2 + axis
    if axis == a.ndim - 1:
        return np.roll(a, -step, axis=axis)
    out = np.zeros_like(a)
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    src[axis], dst[axis] = (slice(step, None), slice(None, -step)) if step > 0 else (slice(None, step), slice(-step, None))
    out[tuple(dst)] = a[tuple(src)]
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
