"""Range images of the real KITTI sample and of synthetic surfaces with known normals."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from inaf_batch.geometry.range_image import CHANNELS, RangeImageConfig, project, project_columns, stack_pair, valid_mask
from inaf_batch.sources.kitti import read_bin

VELODYNE = Path(__file__).parent / "data" / "kitti_real_00_f01-10" / "sequences" / "00" / "velodyne"
CONFIG = RangeImageConfig()
H, W = CONFIG.height, CONFIG.width
NORMAL = slice(CHANNELS.index("nx"), CHANNELS.index("nz") + 1)


@pytest.fixture(scope="module")
def real_scans():
    files = sorted(VELODYNE.glob("*.bin"))
    assert len(files) == 10
    return [read_bin(f) for f in files[:2]]


def pixel_rays(rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Unit rays through the centres of the given pixels of CONFIG's image, shape (len(rows), len(cols), 3)."""
    up, down = math.radians(CONFIG.fov_up_deg), math.radians(CONFIG.fov_down_deg)
    pitch = up - (rows + 0.5) / H * (up - down)
    yaw = math.pi * (1.0 - 2.0 * (cols + 0.5) / W)
    pitch, yaw = np.meshgrid(pitch, yaw, indexing="ij")
    return np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=-1)


def surface(rays: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """(N, 4) points rays * distance with intensity 0.5, dropping rays that miss (distance <= 0)."""
    points = (rays * distance[..., None]).reshape(-1, 3)
    hit = (distance > 0).reshape(-1)
    return np.column_stack([points[hit], np.full(hit.sum(), 0.5)]).astype(np.float32)


def interior(mask: np.ndarray) -> np.ndarray:
    """Valid pixels whose four neighbours are valid too (azimuth wraps)."""
    inner = mask.copy()
    inner[1:] &= mask[:-1]
    inner[:-1] &= mask[1:]
    inner[0] = inner[-1] = False
    return inner & np.roll(mask, 1, axis=1) & np.roll(mask, -1, axis=1)


def test_real_scan_shape_fill_and_consistent_channels(real_scans):
    image = project(real_scans[0])
    assert image.shape == (8, H, W) and image.dtype == np.float32
    mask = valid_mask(image)
    assert mask.shape == (H, W) and mask.dtype == bool
    assert mask.mean() > 0.7  # about 0.79 on this scan: the top rows and the ego vehicle's shadow stay empty
    rng = image[CHANNELS.index("range")]
    assert np.allclose(rng[mask], np.linalg.norm(image[:3, mask], axis=0), rtol=1e-5)
    assert CONFIG.min_range <= rng[mask].min() and rng[mask].max() <= CONFIG.max_range
    assert np.all(image[:, ~mask] == 0)
    normals = image[NORMAL, mask]
    lengths = np.linalg.norm(normals, axis=0)
    assert np.all((np.abs(lengths - 1) < 1e-4) | (lengths == 0)) and np.mean(lengths > 0) > 0.9
    assert np.all(np.einsum("ij,ij->j", normals, image[:3, mask]) <= 1e-4)  # facing the sensor


def test_stack_pair_puts_previous_first(real_scans):
    previous, current = project(real_scans[0]), project(real_scans[1])
    pair = stack_pair(previous, current)
    assert pair.shape == (16, H, W) and pair.dtype == np.float32
    assert np.array_equal(pair[:8], previous) and np.array_equal(pair[8:], current)
    with pytest.raises(ValueError, match="one size"):
        stack_pair(previous, current[:, :10])


def reference_project(points: np.ndarray, config: RangeImageConfig, max_range_jump: float = 0.3) -> np.ndarray:
    """The projection written plainly, as it first shipped: a stable sort picks each pixel's
    nearest point, and np.roll, np.cross and einsum make the normals."""
    points = np.asarray(points, dtype=np.float32)
    h, w = config.height, config.width
    ranges = np.sqrt(np.einsum("ij,ij->i", points[:, :3], points[:, :3]))
    inside = (ranges >= config.min_range) & (ranges <= config.max_range) & (ranges > 0) & np.isfinite(points[:, 3])
    points, ranges = points[inside], ranges[inside]
    up, down = math.radians(config.fov_up_deg), math.radians(config.fov_down_deg)
    rows = np.floor((up - np.arcsin(np.clip(points[:, 2] / ranges, -1.0, 1.0))) * (h / (up - down))).astype(np.int64)
    cols = np.clip(np.floor((0.5 - np.arctan2(points[:, 1], points[:, 0]) * (0.5 / math.pi)) * w).astype(np.int64), 0, w - 1)
    in_fov = (rows >= 0) & (rows < h)
    points, ranges, pixels = points[in_fov], ranges[in_fov], rows[in_fov] * w + cols[in_fov]
    order = np.lexsort((ranges, pixels))  # by pixel, then range; stable, so a tie keeps the earlier point
    nearest = order[np.r_[True, pixels[order][1:] != pixels[order][:-1]]]
    image = np.zeros((len(CHANNELS), h * w), dtype=np.float32)
    image[:4, pixels[nearest]] = points[nearest].T
    image[-1, pixels[nearest]] = ranges[nearest]
    image = image.reshape(len(CHANNELS), h, w)
    image[NORMAL] = reference_normals(image[:3], image[-1], max_range_jump)
    return image


def reference_normals(xyz: np.ndarray, ranges: np.ndarray, max_range_jump: float) -> np.ndarray:
    valid = ranges > 0

    def neighbour(a: np.ndarray, step: int, axis: int) -> np.ndarray:
        """a at row v + step (zero past the first and last rows) or at column u + step mod W."""
        if axis == 1:
            return np.roll(a, -step, axis=-1)
        out = np.zeros_like(a)
        if step > 0:
            out[..., :-1, :] = a[..., 1:, :]
        else:
            out[..., 1:, :] = a[..., :-1, :]
        return out

    def difference(axis: int) -> tuple[np.ndarray, np.ndarray]:
        ends = []
        for step in (1, -1):
            n_range = neighbour(ranges, step, axis)
            counts = valid & (n_range > 0) & (np.abs(n_range - ranges) <= max_range_jump * ranges)
            ends.append((np.where(counts, neighbour(xyz, step, axis), xyz), counts))
        return ends[0][0] - ends[1][0], ends[0][1] | ends[1][1]

    (d_vertical, has_vertical), (d_horizontal, has_horizontal) = difference(0), difference(1)
    normals = np.cross(d_vertical, d_horizontal, axis=0)
    length = np.sqrt(np.einsum("ihw,ihw->hw", normals, normals))
    scale = np.sqrt(np.einsum("ihw,ihw->hw", d_vertical, d_vertical) * np.einsum("ihw,ihw->hw", d_horizontal, d_horizontal))
    with np.errstate(invalid="ignore", divide="ignore"):
        normals = np.where(valid & has_vertical & has_horizontal & (length > 1e-6 * scale), normals / length, 0.0)
    return np.where(np.einsum("ihw,ihw->hw", normals, xyz) > 0, -normals, normals)


@pytest.mark.parametrize("config", [CONFIG, RangeImageConfig(height=64, width=360)], ids=["64x720", "64x360 (shipped pipelines)"])
def test_fast_projection_has_the_reference_bits(real_scans, config):
    # Bit for bit, not approximately: cached images and the trained models depend on them.
    scan = real_scans[0]
    shuffled = scan[np.random.default_rng(0).permutation(len(scan))]  # another order: other ties, other sort work
    echoes = scan[::7].copy()
    echoes[:, 3] += 0.5
    duplicated = np.concatenate([scan, echoes])  # range ties: the earlier point, its own intensity, must win
    for points in (scan, shuffled, duplicated):
        expected = reference_project(points, config)
        image = project(points, config)
        assert image.dtype == np.float32 and image.tobytes() == expected.tobytes()
        columns = [np.ascontiguousarray(c) for c in points.T]
        assert project_columns(*columns, config).tobytes() == expected.tobytes()


def test_nearest_point_wins_a_shared_pixel():
    ray = pixel_rays(np.array([30]), np.array([200]))[0, 0]
    far, near, farther = (np.append(ray * d, i) for d, i in ((20.0, 0.2), (10.0, 0.7), (30.0, 0.9)))
    for order in ([far, near, farther], [near, farther, far], [farther, far, near]):
        image = project(np.array(order, dtype=np.float32))
        assert valid_mask(image).sum() == 1
        assert image[CHANNELS.index("range"), 30, 200] == pytest.approx(10.0)
        assert image[CHANNELS.index("intensity"), 30, 200] == pytest.approx(0.7)
        assert np.allclose(image[:3, 30, 200], ray * 10.0, atol=1e-5)


def test_ground_plane_normals_point_up():
    rays = pixel_rays(np.arange(H), np.arange(W))
    with np.errstate(divide="ignore"):
        distance = np.where(rays[..., 2] < 0, -1.7 / rays[..., 2], -1.0)
    image = project(surface(rays, distance))
    inner = interior(valid_mask(image))
    assert inner.sum() > 0.5 * H * W  # every row below the horizon, out to 80 m
    assert np.all(image[NORMAL][2, inner] > 0.99)


def test_wall_normals_face_the_sensor():
    rays = pixel_rays(np.arange(H), np.arange(W))
    distance = np.where(rays[..., 0] > 0.3, 10.0 / rays[..., 0], -1.0)  # x = 10, within 80 m
    image = project(surface(rays, distance))
    inner = interior(valid_mask(image))
    assert inner.sum() > 0.2 * H * W
    assert np.all(image[NORMAL][0, inner] < -0.99)


def test_wall_across_the_azimuth_seam():
    # Only columns W-1 and 0 hold points: each seam column's one horizontal neighbour is across the seam.
    cols = np.array([W - 1, 0])
    rays = pixel_rays(np.arange(H), cols)
    image = project(surface(rays, -10.0 / rays[..., 0]))  # wall x = -10, straight behind
    mask = valid_mask(image)
    assert np.array_equal(np.flatnonzero(mask.any(axis=0)), [0, W - 1])
    rows = np.flatnonzero(mask[:, 0])[1:-1]
    for col in (0, W - 1):
        assert np.all(image[NORMAL][0, rows, col] > 0.99)


def test_depth_edge_does_not_bend_normals():
    # A near wall (x = 10) in front of a far one (x = 20) over half the columns: the near wall's
    # border pixels must not take a difference across the 10 m step.
    rays = pixel_rays(np.arange(H), np.arange(W))
    front = rays[..., 0] > 0.3
    near = front & (rays[..., 1] > 0)
    distance = np.where(front, np.where(near, 10.0, 20.0) / rays[..., 0], -1.0)
    image = project(surface(rays, distance))
    mask = valid_mask(image)
    assert np.all(image[NORMAL][0, interior(mask)] < -0.99)
    # The near wall's first and last columns (their other horizontal neighbour is on the far wall).
    near_cols = np.flatnonzero(near.any(axis=0))
    edge = np.zeros_like(mask)
    edge[1:-1, [near_cols.min(), near_cols.max()]] = True
    assert np.all(image[NORMAL][0, edge & mask] < -0.99)


def test_out_of_band_out_of_view_and_nan_points_are_dropped():
    ray = pixel_rays(np.array([10]), np.array([100]))[0, 0]
    good = np.append(ray * 5.0, 0.3)
    bad = [
        np.append(ray * 0.5, 0.3),  # nearer than min_range
        np.append(ray * 90.0, 0.3),  # beyond max_range
        [5.0, 0.0, 1.0, 0.3],  # 11 degrees up, above the field of view
        [5.0, 0.0, -3.0, 0.3],  # 31 degrees down, below it
        [np.nan, 1.0, 1.0, 0.3],
        [5.0, np.inf, 0.0, 0.3],
        [5.0, 0.0, 0.0, np.nan],
        [0.0, 0.0, 0.0, 0.3],
    ]
    image = project(np.array([good, *bad], dtype=np.float32))
    assert np.isfinite(image).all()
    assert np.flatnonzero(valid_mask(image)).tolist() == [10 * W + 100]
    assert np.all(image[NORMAL] == 0)  # a lone point has no neighbours
    # With no lower range bound the origin point is still dropped rather than dividing by zero.
    image = project(np.array(bad, dtype=np.float32), RangeImageConfig(min_range=0.0))
    assert np.isfinite(image).all() and valid_mask(image).sum() == 1  # only the 0.5 m point
    assert project(np.zeros((0, 4), np.float32)).shape == (8, H, W)
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        project(np.zeros((5, 3), np.float32))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"height": 1}, "height"),
        ({"width": 0}, "width"),
        ({"width": 720.0}, "width"),
        ({"fov_up_deg": -25.0}, "field of view"),
        ({"fov_down_deg": -95.0}, "field of view"),
        ({"min_range": -1.0}, "range band"),
        ({"min_range": 80.0}, "range band"),
        ({"max_range": math.inf}, "range band"),
    ],
)
def test_config_validation(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RangeImageConfig(**kwargs)
